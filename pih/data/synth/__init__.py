"""Synthetic traffic world: procedural road maps and a traffic simulator that runs on any lane graph.

Why: PiH is trained on this CPU, so it needs a large, diverse and cheap data set whose focal
behaviours are known. Maps and traffic are separate: :func:`generate_map` builds a lane graph
and :func:`simulate_scene` populates ANY :class:`~pih.scene.LaneGraph` with traffic, so the
same simulator also runs on real Argoverse 2 maps.

Each scene is simulated for ``SIM_STEPS`` steps and the 110-step window is chosen afterwards so
that the focal behaviour starts in the future part; the label is then checked on the focal's
noise-free trajectory (and the plan redrawn when it does not hold). Observation noise is added
to the written tracks only. Scene ``i`` of seed ``s`` uses only ``numpy.random.default_rng([s, i])``.

Modules, in pipeline order: ``constants``, ``geometry``, ``maps`` (procedural maps), ``routing``
(lane graph analysis, routes, reference paths), ``traffic`` (agents), ``behaviours`` (the focal's
plans, one planner per behaviour), ``simulation``, ``labels`` (event timing, label checks),
``writer`` (scenes, data sets, sample scenes) and ``stats`` (``pih synth --stats``). This module
re-exports the public API.
"""

from pih.data.synth.constants import (
    BEHAVIOUR_MAPS,
    BEHAVIOURS,
    DESCRIPTIONS,
    FREE_MOVES,
    MAP_KINDS,
    OFF_MAP_MIN_DIST_M,
    SynthError,
)
from pih.data.synth.maps import generate_map
from pih.data.synth.stats import dataset_stats, format_stats
from pih.data.synth.writer import SAMPLE_SCENES, generate_dataset, generate_scene, simulate_scene, write_sample_scenes

__all__ = [
    "BEHAVIOURS",
    "BEHAVIOUR_MAPS",
    "DESCRIPTIONS",
    "FREE_MOVES",
    "MAP_KINDS",
    "OFF_MAP_MIN_DIST_M",
    "SAMPLE_SCENES",
    "SynthError",
    "dataset_stats",
    "format_stats",
    "generate_dataset",
    "generate_map",
    "generate_scene",
    "simulate_scene",
    "write_sample_scenes",
]
