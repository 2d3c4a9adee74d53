"""Constants of the synthetic world: time base, behaviours, map kinds, event timing, errors.

Why: every stage (maps, planning, simulation, labels, writing) reads these; one module keeps
them in one place and free of import cycles.
"""

from __future__ import annotations

from pih.errors import PiHError

DT_S = 0.1
NUM_STEPS = 110
NUM_OBSERVED = 50
#: Steps simulated per scene: the written window of NUM_STEPS is chosen inside them.
SIM_STEPS = 160
WINDOW_SLACK = SIM_STEPS - NUM_STEPS
LANE_WIDTH_M = (3.3, 3.8)

BEHAVIOURS: tuple[str, ...] = (
    "lane_keep",
    "left_turn",
    "right_turn",
    "lane_change",
    "stop",
    "merge",
    "curved_road",
    "u_turn",
    "no_successor",
    "pull_off",
)
MAP_KINDS: tuple[str, ...] = ("straight", "curved", "four_way", "t_junction", "merge", "dead_end")
FREE_MOVES = ("u_turn", "no_successor", "pull_off")
#: Focal behaviour mix when none is asked for (fractions sum to 1).
DEFAULT_MIX: dict[str, float] = {
    "lane_keep": 0.13,
    "left_turn": 0.12,
    "right_turn": 0.11,
    "lane_change": 0.12,
    "stop": 0.12,
    "merge": 0.07,
    "curved_road": 0.08,
    "u_turn": 0.08,
    "no_successor": 0.08,
    "pull_off": 0.09,
}
#: Synthetic map kinds on which each behaviour can be staged.
BEHAVIOUR_MAPS: dict[str, tuple[str, ...]] = {
    "lane_keep": ("straight", "curved", "four_way", "t_junction", "merge"),
    "left_turn": ("four_way", "t_junction"),
    "right_turn": ("four_way", "t_junction"),
    "lane_change": ("straight", "curved", "merge", "four_way"),
    "stop": ("four_way", "t_junction", "straight", "curved", "merge"),
    "merge": ("merge",),
    "curved_road": ("curved",),
    "u_turn": ("straight", "curved", "four_way", "t_junction"),
    "no_successor": ("dead_end",),
    "pull_off": ("straight", "curved", "dead_end"),
}
#: Window step (0-based, within the written 110) at which each behaviour's key event happens.
EVENT_STEP_RANGE: dict[str, tuple[int, int]] = {
    "lane_keep": (50, 80),
    "left_turn": (48, 58),
    "right_turn": (48, 58),
    "lane_change": (50, 60),
    "stop": (63, 80),
    "merge": (56, 72),
    "curved_road": (48, 56),
    "u_turn": (45, 50),
    "no_successor": (52, 64),
    "pull_off": (50, 58),
}
#: Final focal position must be at least this far from every lane centreline for off-map moves.
OFF_MAP_MIN_DIST_M = 5.0

DESCRIPTIONS: dict[str, str] = {
    "lane_keep": "keeps its lane",
    "left_turn": "turns left at the intersection",
    "right_turn": "turns right at the intersection",
    "lane_change": "changes lanes",
    "stop": "comes to a stop",
    "merge": "merges from the ending lane into the through lane",
    "curved_road": "follows the curving road",
    "u_turn": "makes a U-turn across the road (no lane for it)",
    "no_successor": "drives on past the end of the mapped road",
    "pull_off": "pulls off the road into an unmapped driveway",
}


class SynthError(PiHError):
    """A requested synthetic behaviour cannot be staged on the given map."""


class _Retry(Exception):
    """A drawn plan did not realise its behaviour; the caller draws another."""


def _needed_length(v_max: float) -> float:
    """Metres of path an agent needs to drive SIM_STEPS steps at up to ``v_max`` (with margin)."""
    return v_max * SIM_STEPS * DT_S + 40.0
