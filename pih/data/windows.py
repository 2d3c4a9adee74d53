"""Format-neutral forecasting windows: cut a long log of tracks into Scenes of observed + future.

Every reader of long logs (AV2 sensor logs, ScenarioNet files) hands its tracks, lanes and areas
to :func:`cut_track_windows`; only the log's own fields (id, city, extras) differ.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from pih.scene import CATEGORY_FOCAL, CATEGORY_SCORED, AgentTracks, LaneGraph, MapAreas, Scene, lanes_near_points


def safe_id(text: object, max_len: int = 120) -> str:
    """``text`` cut to ``max_len`` characters and made a safe folder name by the project's one
    rule, :func:`pih.paths.safe_name` (only [A-Za-z0-9_.-], no '..', no leading '.' or '-').

    Ids read from data end up as folder names (``write_scenario``); this keeps them inside the
    output folder whatever the file claims (``../../etc``, ``/abs``, NUL bytes, ...).
    """
    from pih.paths import MAX_NAME, safe_name

    return safe_name(str(text)[:max_len], max_len=max(max_len, MAX_NAME), empty="scenario")


def window_starts(
    num_timesteps: int, length: int, stride: int, num_observed: int, keyframe_period: int | None = None
) -> list[int]:
    """Start steps of the windows of ``length`` steps in a log of ``num_timesteps``.

    Without ``keyframe_period``: 0, stride, 2 * stride, ... With it (nuScenes: 5, annotations
    at 2 Hz interpolated to 10 Hz), only starts whose current step ``start + num_observed - 1``
    falls on a keyframe (``step % period == 0``, counted from step 0) are used, every
    ``max(1, stride // period)``-th of them: then the observed positions never come from an
    interpolation toward a keyframe after the current step (which would leak the future).
    """
    last = num_timesteps - length
    if last < 0:
        return []
    if not keyframe_period or keyframe_period <= 1:
        return list(range(0, last + 1, max(1, stride)))
    p = int(keyframe_period)
    aligned = [s for s in range(0, last + 1) if (s + num_observed - 1) % p == 0]
    return aligned[:: max(1, stride // p)]


def zero_velocity_at_run_starts(agents: AgentTracks, step: int) -> AgentTracks:
    """Agents whose track starts exactly at ``step`` get velocity 0 there (no later sample used)."""
    if step <= 0:
        starts = agents.valid[:, 0]
    else:
        starts = agents.valid[:, step] & ~agents.valid[:, step - 1]
    if not starts.any():
        return agents
    vel = agents.velocity_mps.copy()
    vel[starts, step] = 0.0
    return dataclasses.replace(agents, velocity_mps=vel)


def cut_track_windows(
    log_id: str,
    city: str,
    timestamps_ns: np.ndarray,
    agents: AgentTracks,
    lanes: LaneGraph,
    areas: MapAreas,
    cfg,
    description: str = "",
    *,
    extras: dict | None = None,
    keyframe_period: int | None = None,
    map_radius_m: float | None = None,
    step_word: str = "steps",
    vehicle_types: tuple[str, ...] = ("vehicle", "bus"),
) -> list[Scene]:
    """Forecasting windows of a log: every vehicle fully tracked over a window that travels at
    least ``cfg.min_travel_m`` becomes the focal agent of one Scene.

    ``cfg`` is a :class:`pih.data.av2.WindowConfig` (num_observed, num_future, stride,
    min_travel_m, max_agents_radius_m). Kept agents: those valid at the current step within
    ``max_agents_radius_m`` of the focal one. Categories: focal 3, others fully tracked over the
    window 2, the rest 1. Scene ids: ``<safe log id>_<start>_<focal id[:8]>``; ``description``
    gets ", <step_word> a..b, focal <id>" appended; ``extras`` is copied into every scene.

    ``map_radius_m``: keep only lanes passing within this of the focal agent's current position
    (None: the whole map). 150 m leaves every model input unchanged (road features look 100 m
    around the agent, road-following paths 60 m along lanes that start within 4.5 m of it) and
    keeps windows of large maps light; ``extras["lane_ids"]`` (if any) is cut to the kept lanes.
    """
    length = cfg.num_observed + cfg.num_future
    ag = agents
    scenes: list[Scene] = []
    vehicle = np.isin(ag.object_type, vehicle_types)
    cur_off = cfg.num_observed - 1
    for start in window_starts(len(timestamps_ns), length, cfg.stride, cfg.num_observed, keyframe_period):
        sl = slice(start, start + length)
        win_valid = ag.valid[:, sl]
        full = np.asarray(win_valid.all(-1))
        travel = np.linalg.norm(ag.position_m[:, start + length - 1] - ag.position_m[:, start], axis=-1)
        focal_candidates = np.flatnonzero(vehicle & full & (travel >= cfg.min_travel_m))
        present = win_valid[:, cur_off]
        for f in focal_candidates:
            here = ag.position_m[f, start + cur_off]
            near = present & (
                np.linalg.norm(ag.position_m[:, start + cur_off] - here, axis=-1) <= cfg.max_agents_radius_m
            )
            near |= np.arange(ag.num_agents) == f
            keep = np.flatnonzero(near & win_valid.any(-1))
            category = np.where(keep == f, CATEGORY_FOCAL, 1)
            category = np.where((keep != f) & full[keep], CATEGORY_SCORED, category)
            win = AgentTracks(
                track_id=ag.track_id[keep],
                object_type=ag.object_type[keep],
                object_category=category,
                position_m=ag.position_m[keep, sl].copy(),
                heading_rad=ag.heading_rad[keep, sl].copy(),
                velocity_mps=ag.velocity_mps[keep, sl].copy(),
                valid=ag.valid[keep, sl].copy(),
                size_m=ag.size_m[keep].copy(),
            )
            win = zero_velocity_at_run_starts(win, cur_off)
            win_lanes = lanes
            win_extras = dict(extras or {})
            if map_radius_m is not None and lanes.num_lanes:
                keep_l = lanes_near_points(lanes, here[None], map_radius_m)
                if not keep_l.all():
                    win_lanes = lanes.select(keep_l)
                    if isinstance(win_extras.get("lane_ids"), dict):
                        kept = set(win_lanes.lane_id.tolist())
                        win_extras["lane_ids"] = {k: v for k, v in win_extras["lane_ids"].items() if int(k) in kept}
            tid = str(ag.track_id[f])
            text = f"{description}, " if description else ""
            scenes.append(
                Scene(
                    scenario_id=f"{safe_id(log_id, 80)}_{start:03d}_{safe_id(tid, 8)}",
                    city=city,
                    timestamps_ns=np.asarray(timestamps_ns[sl]),
                    num_observed=cfg.num_observed,
                    focal_index=int(np.flatnonzero(keep == f)[0]),
                    agents=win,
                    lanes=win_lanes,
                    areas=areas,
                    description=f"{text}{step_word} {start}..{start + length - 1}, focal {tid}",
                    extras=win_extras,
                )
            )
    return scenes
