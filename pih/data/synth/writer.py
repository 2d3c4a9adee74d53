"""Scenes from simulations (window, visibility, noise) and writing them: one scene, data sets, samples.

Determinism: scene ``i`` of seed ``s`` uses only ``numpy.random.default_rng([s, i])``.
"""

from __future__ import annotations

import json
import multiprocessing as mp
from functools import lru_cache
from pathlib import Path

import numpy as np

from pih.data.av2 import MapData, read_map, write_scenario
from pih.data.synth.behaviours import _anchor_candidates, _Plan, _plan_focal
from pih.data.synth.constants import (
    BEHAVIOUR_MAPS,
    BEHAVIOURS,
    DEFAULT_MIX,
    DT_S,
    EVENT_STEP_RANGE,
    NUM_OBSERVED,
    NUM_STEPS,
    WINDOW_SLACK,
    SynthError,
    _Retry,
)
from pih.data.synth.geometry import _wrap
from pih.data.synth.labels import _check_label, _describe, _event_step, _timing_shift
from pih.data.synth.maps import _generate_map
from pih.data.synth.routing import _MapInfo
from pih.data.synth.simulation import _SimOut, _simulate
from pih.data.synth.traffic import _Agent, _spawn_others
from pih.scene import CATEGORY_FOCAL, CATEGORY_SCORED, AgentTracks, Scene


def _choose_behaviour(rng: np.random.Generator, allowed: list[str] | None = None) -> str:
    names = [b for b in BEHAVIOURS if allowed is None or b in allowed]
    p = np.array([DEFAULT_MIX[b] for b in names])
    return str(names[int(rng.choice(len(names), p=p / p.sum()))])


def _build_scene(
    rng: np.random.Generator,
    noise_rng: np.random.Generator,
    info: _MapInfo,
    map_data: MapData,
    scenario_id: str,
    plan: _Plan,
    agents: list[_Agent],
    sim: _SimOut,
    observation_noise: bool,
) -> Scene:
    event = _event_step(plan, sim)
    lo, hi = EVENT_STEP_RANGE[plan.behaviour]
    target = int(rng.integers(lo, hi + 1))
    w0 = int(np.clip(event - target, 0, WINDOW_SLACK)) if plan.window_start is None else plan.window_start
    win = slice(w0, w0 + NUM_STEPS)
    _check_label(plan, info, sim.pos[0, win], sim.yaw[0, win], sim.speed[0, win], sim.lane[0, win], event - w0)
    pos, yaw, speed = sim.pos[:, win], sim.yaw[:, win], sim.speed[:, win]
    # Visibility: agents within a sensor radius of the focal, as one contiguous span.
    radius = float(rng.uniform(60, 90))
    near = np.linalg.norm(pos - pos[:1], axis=-1) <= radius  # [A, T]
    first = np.where(near.any(1), near.argmax(1), NUM_STEPS)
    last = np.where(near.any(1), NUM_STEPS - 1 - near[:, ::-1].argmax(1), -1)
    steps = np.arange(NUM_STEPS)
    valid = (steps[None] >= first[:, None]) & (steps[None] <= last[:, None])
    valid[0] = True
    count = valid.sum(1)
    keep_rows = [0] + [i for i in np.argsort(-count[1:], kind="stable") + 1 if count[i] >= 10][:20]
    keep = np.array(sorted(keep_rows))
    if len(keep) < 6:
        raise _Retry(f"only {len(keep) - 1} other agents are visible")
    pos, yaw, speed, valid = pos[keep], yaw[keep], speed[keep], valid[keep]
    a = len(keep)
    vel = speed[..., None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    heading = _wrap(yaw)
    if observation_noise:
        sigma_p = float(noise_rng.uniform(0.05, 0.1))
        pos = pos + noise_rng.normal(0.0, sigma_p, pos.shape)
        heading = _wrap(heading + noise_rng.normal(0.0, 0.01, heading.shape))
        vel = vel + noise_rng.normal(0.0, 0.05, vel.shape)
    pos = np.where(valid[..., None], pos, 0.0)
    vel = np.where(valid[..., None], vel, 0.0)
    heading = np.where(valid, heading, 0.0)
    full = valid.all(1)
    category = np.where(valid.sum(1) < 20, 0, np.where(full, CATEGORY_SCORED, 1))
    category[0] = CATEGORY_FOCAL
    ids = 10_000 + np.cumsum(rng.integers(1, 5000, a))
    agents_kept = [agents[i] for i in keep]
    tracks = AgentTracks(
        track_id=np.array([str(x) for x in ids]),
        object_type=np.array([ag.object_type for ag in agents_kept]),
        object_category=category.astype(np.int64),
        position_m=pos,
        heading_rad=heading,
        velocity_mps=vel,
        valid=valid,
        size_m=np.array([ag.size_m for ag in agents_kept], dtype=np.float64),
    )
    focal_speed = float(speed[0, NUM_OBSERVED - 1])
    return Scene(
        scenario_id=scenario_id,
        city="synthetic",
        timestamps_ns=np.arange(NUM_STEPS, dtype=np.int64) * int(DT_S * 1e9),
        num_observed=NUM_OBSERVED,
        focal_index=0,
        agents=tracks,
        lanes=map_data.lanes,
        areas=map_data.areas,
        description=_describe(plan, focal_speed, a - 1),
        extras={"behaviour": plan.behaviour, "event_step": int(event - w0), "map_id": 0, "slice_id": ""},
    )


def _map_info(map_data: MapData) -> _MapInfo:
    cached = _INFO_CACHE.get(id(map_data.lanes))
    if cached is not None and cached.lanes is map_data.lanes:
        return cached
    info = _MapInfo(map_data.lanes)
    if len(_INFO_CACHE) > 8:
        _INFO_CACHE.clear()
    _INFO_CACHE[id(map_data.lanes)] = info
    return info


_INFO_CACHE: dict[int, _MapInfo] = {}
MAX_TRIES = 6


def _attempt(
    rng: np.random.Generator,
    info: _MapInfo,
    map_data: MapData,
    scenario_id: str,
    behaviour: str,
    observation_noise: bool,
    debug: dict | None = None,
) -> Scene:
    """One try at staging ``behaviour``: plan, populate, simulate (re-timed once), cut, check."""
    noise_rng = np.random.default_rng(int(rng.integers(2**63)))
    plan = _plan_focal(rng, info, behaviour)
    centre = plan.focal.raw.at(np.array([plan.s_event]))[0][0]
    agents = [plan.focal] + _spawn_others(rng, info, plan, centre)
    sim = _simulate(rng, info, plan, agents)
    if debug is not None:
        debug.update(plan=plan, agents=agents, sim=sim)
    shift = _timing_shift(plan, sim)
    if shift:
        tied = [ag for ag in agents if ag.role in ("focal", "leader", "follower")]
        for ag in tied:
            ag.s_init = max(ag.s_init + shift, 0.0)
        starts = np.array([ag.raw.at(np.array([ag.s_init]))[0][0] for ag in agents])
        is_tied = np.array([ag.role in ("focal", "leader", "follower") for ag in agents])
        gaps = np.linalg.norm(starts[is_tied][None] - starts[:, None], axis=-1).min(1)  # [A]
        clear = is_tied | (gaps > 10.0)
        agents = [ag for ag, ok in zip(agents, clear) if ok]
        sim = _simulate(rng, info, plan, agents)
        if debug is not None:
            debug.update(sim=sim, shift=shift)
    return _build_scene(rng, noise_rng, info, map_data, scenario_id, plan, agents, sim, observation_noise)


def simulate_scene(
    rng: np.random.Generator,
    map_data: MapData,
    scenario_id: str,
    behaviour: str | None = None,
    *,
    observation_noise: bool = True,
) -> Scene:
    """Populate ``map_data`` (synthetic or a real AV2 map) with traffic and return one Scene.

    The focal vehicle shows ``behaviour`` (one of :data:`BEHAVIOURS`; drawn from
    :data:`DEFAULT_MIX` among those the map allows when None) in the future part of the
    110-step window. Raises :class:`SynthError` if it cannot be realised after a few tries.
    ``observation_noise=False`` returns the noise-free tracks (for checks on the kinematics).
    """
    if behaviour is not None and behaviour not in BEHAVIOURS:
        raise SynthError(f"unknown behaviour {behaviour!r}; choose one of {', '.join(BEHAVIOURS)}")
    info = _map_info(map_data)
    possible = [b for b in BEHAVIOURS if len(_anchor_candidates(info, b))]
    if behaviour is not None and behaviour not in possible:
        raise SynthError(f"behaviour {behaviour!r} cannot be staged on this map: no lane suits it")
    if not possible:
        raise SynthError("no behaviour can be staged on this map")
    reasons: list[str] = []
    for _ in range(MAX_TRIES):
        b = behaviour or _choose_behaviour(rng, possible)
        try:
            return _attempt(rng, info, map_data, scenario_id, b, observation_noise)
        except _Retry as e:
            reasons.append(f"{b}: {e}")
    raise SynthError(
        f"could not realise behaviour {behaviour or 'any'!r} on this map after {MAX_TRIES} tries (last: {reasons[-1]})"
    )


def generate_scene(seed: int, index: int, map_path: Path | None = None, behaviour: str | None = None) -> Scene:
    """Scene ``index`` of data set ``seed``: depends only on (seed, index).

    Without ``map_path`` a synthetic map suited to the behaviour is generated (and redrawn if
    the behaviour does not fit it); with it, traffic is simulated on that AV2 map archive.
    """
    rng = np.random.default_rng([seed, index])
    scenario_id = f"synth_{seed}_{index:06d}"
    if map_path is not None:
        scene = simulate_scene(rng, _read_map_cached(str(map_path)), scenario_id, behaviour)
        return scene.replace(
            extras={**scene.extras, "seed": seed, "index": index, "map_kind": "av2"},
            description=f"AV2 map {Path(map_path).name}: {scene.description}",
        )
    b = behaviour or _choose_behaviour(rng)
    if b not in BEHAVIOURS:
        raise SynthError(f"unknown behaviour {b!r}; choose one of {', '.join(BEHAVIOURS)}")
    last: SynthError | None = None
    for _ in range(4):
        kind = str(BEHAVIOUR_MAPS[b][int(rng.integers(len(BEHAVIOUR_MAPS[b])))])
        map_data = _generate_map(rng, kind, min_lanes=2 if b == "lane_change" else 1)
        try:
            scene = simulate_scene(rng, map_data, scenario_id, b)
        except SynthError as e:
            last = e
            continue
        return scene.replace(
            extras={**scene.extras, "seed": seed, "index": index, "map_kind": kind},
            description=f"Synthetic {kind.replace('_', ' ')} map: {scene.description}",
        )
    raise SynthError(f"scene {scenario_id}: {last}")


@lru_cache(maxsize=4)
def _read_map_cached(path: str) -> MapData:
    return read_map(path)


def _write_one(job: tuple[int, int, str, str | None]) -> str:
    seed, index, out, map_path = job
    scene = generate_scene(seed, index, Path(map_path) if map_path else None)
    return str(write_scenario(scene, out))


def generate_dataset(
    n: int, seed: int, out: Path, map_path: Path | None = None, workers: int = 2, progress: bool = True
) -> list[Path]:
    """Generate scenes 0..n-1 of ``seed`` and write each as an AV2 scenario folder under ``out``.

    Scene i depends only on (seed, i), so the output is identical for any ``workers`` count.
    Returns the folders in index order.
    """
    from tqdm import tqdm

    if n < 0:
        raise SynthError(f"the number of scenes must be >= 0, got {n}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if map_path is not None:
        _read_map_cached(str(map_path))  # fail early, with the reader's one-line error
    jobs = [(int(seed), i, str(out), str(map_path) if map_path is not None else None) for i in range(n)]
    bar = tqdm(total=n, desc="synthesising scenes", unit="scene", disable=not progress)
    results: list[str] = []
    try:
        if workers <= 1 or n < 2:
            for job in jobs:
                results.append(_write_one(job))
                bar.update(1)
        else:
            ctx = mp.get_context("spawn")
            chunk = max(1, min(32, n // (workers * 8)))
            with ctx.Pool(processes=workers) as pool:
                for folder in pool.imap(_write_one, jobs, chunksize=chunk):
                    results.append(folder)
                    bar.update(1)
    finally:
        bar.close()
    return [Path(r) for r in results]


#: The bundled sample scenes: (behaviour, title, seed); each is ``generate_scene(seed, 0, behaviour=...)``
#: (the index adds the map kind to the title; the description says how the behaviour comes about).
SAMPLE_SCENES: list[tuple[str, str, int]] = [
    ("lane_keep", "Lane keeping", 101),
    ("left_turn", "Left turn", 102),
    ("left_turn", "Left turn", 204),
    ("right_turn", "Right turn", 103),
    ("right_turn", "Right turn", 113),
    ("lane_change", "Lane change", 104),
    ("lane_change", "Lane change", 300),
    ("stop", "Stop", 207),
    ("stop", "Stop", 105),
    ("merge", "Merge from an on-ramp", 106),
    ("curved_road", "Following a curving road", 107),
    ("u_turn", "U-turn", 108),
    ("u_turn", "U-turn", 118),
    ("no_successor", "Driving on past the end of the mapped road", 109),
    ("pull_off", "Pulling off into an unmapped driveway", 110),
    ("pull_off", "Pulling off into an unmapped driveway", 120),
]


def write_sample_scenes(out: Path) -> Path:
    """Write the :data:`SAMPLE_SCENES` to ``out/<scenario_id>/`` and ``out/index.json``; returns ``out``.

    Deterministic: the same files on every run (a test regenerates and compares them).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    index = []
    for behaviour, title, seed in SAMPLE_SCENES:
        scene = generate_scene(seed, 0, behaviour=behaviour)
        write_scenario(scene, out)
        kind = str(scene.extras["map_kind"]).replace("_", " ")
        index.append(
            {
                "scenario_id": scene.scenario_id,
                "behaviour": behaviour,
                "title": f"{title} ({kind} map)",
                "description": scene.description,
            }
        )
    with open(out / "index.json", "w") as f:
        json.dump(index, f, indent=2)
        f.write("\n")
    return out
