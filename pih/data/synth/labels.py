"""When the focal's key event happens, how to re-time a run, and whether the window shows the label."""

from __future__ import annotations

import math

import numpy as np

from pih.data.synth.behaviours import _Plan
from pih.data.synth.constants import (
    DESCRIPTIONS,
    DT_S,
    EVENT_STEP_RANGE,
    NUM_OBSERVED,
    OFF_MAP_MIN_DIST_M,
    WINDOW_SLACK,
    _Retry,
)
from pih.data.synth.routing import _MapInfo, _project
from pih.data.synth.simulation import _SimOut


def _event_step(plan: _Plan, sim: _SimOut) -> int:
    """Sim step of the focal's key event: passing ``s_event`` or, for stops, coming to rest."""
    if plan.trigger_step is not None and plan.cause != "yield":
        return plan.trigger_step
    if plan.behaviour == "lane_keep" and plan.window_start is not None:
        return plan.window_start + NUM_OBSERVED
    if plan.behaviour == "stop":
        v = sim.speed[0]
        hits = np.flatnonzero((v < 0.5) & (np.maximum.accumulate(v) > 3.0))
    else:
        hits = np.flatnonzero(sim.s[0] >= plan.s_event)
    if len(hits) == 0:
        raise _Retry("the focal never reached its event")
    return int(hits[0])


def _timing_shift(plan: _Plan, sim: _SimOut) -> float:
    """Metres to move the focal (and its leader and follower) along its route so that its event
    falls in the middle of the window range; 0 when the first run already times it well."""
    if plan.trigger is not None or plan.window_start is not None:
        return 0.0
    lo, hi = EVENT_STEP_RANGE[plan.behaviour]
    mid = int((lo + hi) / 2 + WINDOW_SLACK / 2)
    try:
        ev = _event_step(plan, sim)
    except _Retry:
        ev = None
    if ev is not None and lo + 4 <= ev <= hi + WINDOW_SLACK - 4:
        return 0.0
    if plan.behaviour == "stop" and ev is not None:
        shift = (ev - mid) * DT_S * float(sim.speed[0, :ev].mean())
    else:
        shift = plan.s_event - float(sim.s[0, mid])
    return float(np.clip(shift, -120.0, 120.0))


def _check_label(
    plan: _Plan, info: _MapInfo, pos: np.ndarray, yaw: np.ndarray, speed: np.ndarray, lane: np.ndarray, event: int
) -> None:
    """Raise _Retry unless the noise-free focal window ([T, 2], [T], [T], [T]) shows ``plan.behaviour``
    in its future part (steps NUM_OBSERVED..NUM_STEPS-1)."""
    c = NUM_OBSERVED - 1
    b = plan.behaviour
    h = np.unwrap(yaw)
    d_fut = math.degrees(h[-1] - h[c])
    d_hist = math.degrees(h[c] - h[0])
    max_dev = math.degrees(np.abs(h[c:] - h[c]).max())
    if speed[c] < (1.5 if b == "stop" else 2.0):
        raise _Retry(f"focal is nearly standing at the current step ({speed[c]:.1f} m/s)")
    if info.distance_to_lanes(pos[:NUM_OBSERVED:3]).max() > 1.8:
        raise _Retry("focal is off the lanes in the observed part")
    end_off = float(info.distance_to_lanes(pos[-1:])[0])
    on_lanes = b not in ("no_successor", "pull_off")
    if on_lanes and b != "u_turn" and end_off > 2.0:
        raise _Retry("focal leaves the mapped lanes")
    lane_fut = lane[NUM_OBSERVED:]
    crosses_inter = bool(info.inter[lane_fut[lane_fut >= 0]].any())
    fails = {
        "lane_keep": abs(d_fut) > 20 or max_dev > 25 or speed[NUM_OBSERVED:].min() < 1.0,
        "left_turn": not (60 <= d_fut <= 140) or abs(d_hist) > 30,
        "right_turn": not (-140 <= d_fut <= -60) or abs(d_hist) > 30,
        "u_turn": not (150 <= d_fut <= 215) or abs(d_hist) > 30,
        "stop": speed[NUM_OBSERVED:].min() >= 0.5,
        "curved_road": abs(d_fut) < 25 or crosses_inter,
        "merge": not (NUM_OBSERVED <= event <= 100),
        "no_successor": not (NUM_OBSERVED <= event <= 85) or end_off < OFF_MAP_MIN_DIST_M,
        "pull_off": not (NUM_OBSERVED <= event <= 85) or end_off < OFF_MAP_MIN_DIST_M,
        "lane_change": False,
    }
    if b == "lane_change":
        d0 = abs(_project(plan.lane_raw.pts, pos[c])[1])
        d1 = abs(_project(plan.lane_raw.pts, pos[-1])[1])
        fails["lane_change"] = d0 > 0.8 or not (2.3 <= d1 <= 5.5) or end_off > 1.2 or event < NUM_OBSERVED - 2
    if b in ("lane_keep", "stop", "lane_change", "merge") and abs(d_fut) > 35:
        fails[b] = True
    if fails[b]:
        raise _Retry(f"the focal does not show {b} in the future (heading change {d_fut:.0f} deg)")


def _describe(plan: _Plan, speed_mps: float, n_others: int) -> str:
    what = DESCRIPTIONS[plan.behaviour]
    detail = {
        "light": " at a red light",
        "sign": " at a stop sign",
        "yield": " to yield",
        "leader": " behind a stopping vehicle",
        "parked": " behind a stationary vehicle",
    }.get(plan.cause, "")
    if plan.behaviour == "lane_change":
        detail = f" to the {plan.side}"
    elif plan.behaviour == "u_turn":
        detail = f" {plan.side}"
    return f"Focal vehicle at {speed_mps:.1f} m/s {what}{detail}; {n_others} other agents."
