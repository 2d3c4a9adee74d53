"""The focal's behaviours: which lanes can stage each one and how its route and manoeuvre are drawn.

Each behaviour is one :class:`_Behaviour` in :data:`_BEHAVIOURS`: a lane filter (``anchors``),
a planner (``stage``) that places the key event on the focal's route, and a few flags.
:func:`_plan_focal` draws what all behaviours share (anchor lane, speed, route, the focal
vehicle and its timing) around the planner.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pih.data.synth.constants import (
    BEHAVIOURS,
    DT_S,
    EVENT_STEP_RANGE,
    NUM_OBSERVED,
    OFF_MAP_MIN_DIST_M,
    SIM_STEPS,
    WINDOW_SLACK,
    SynthError,
    _needed_length,
    _Retry,
)
from pih.data.synth.geometry import _cum_length, _headings, _hermite, _integrate, _resample, _wrap
from pih.data.synth.routing import (
    _arc,
    _blend,
    _finalize,
    _MapInfo,
    _project,
    _Raw,
    _raw_route,
    _route_backward,
    _route_forward,
)
from pih.data.synth.traffic import _Agent, _vehicle

#: trigger(s_now, v_now) -> (new focal path, extra stops, keep old stops) or None (no room there).
_Trigger = Callable[[float, float], "tuple[_Raw, list, bool] | None"]


@dataclass
class _Plan:
    """The focal's staged behaviour: its path, where the key event happens and when."""

    behaviour: str
    focal: _Agent
    lane_raw: _Raw  # the focal's lane route before any manoeuvre (leaders/followers use it)
    s_event: float  # arc length of the key event on the focal path (stops: < 0, timed by speed)
    entry_heading: float | None
    cause: str = ""
    side: str = ""
    leader_stop_s: float | None = None
    parked_s: float | None = None
    v_focal: float = 10.0
    #: For manoeuvres started at a fixed step (lane change, U-turn, pull-off, yield stop):
    #: trigger(s_now, v_now) -> (new focal path, extra stops, keep old stops) or None (cannot).
    trigger: _Trigger | None = None
    trigger_step: int | None = None
    window_start: int | None = None


@dataclass
class _Route:
    """What a planner starts from: the focal's lane route through the anchor lane, and its speed."""

    rng: np.random.Generator
    info: _MapInfo
    plan: _Plan  # the plan being drawn; triggers record ``plan.side`` on it
    anchor: int  # the lane the behaviour is staged around
    route: list[int]  # lanes of the focal's route, oldest first
    s_anchor: float  # arc length on the route where the anchor lane starts
    a_len: float  # length of the anchor lane
    entries: list[int]  # positions in ``route`` of lanes that enter an intersection
    v_f: float  # the focal's desired speed, m/s

    @property
    def lane_raw(self) -> _Raw:
        return self.plan.lane_raw


@dataclass
class _Stage:
    """A planner's result: where the key event is and what brings it about."""

    s_event: float
    raw: _Raw | None = None  # the focal's path when it is not the lane route from the start
    trigger: _Trigger | None = None
    cause: str = ""
    leader_stop_s: float | None = None
    parked_s: float | None = None


@dataclass(frozen=True)
class _Behaviour:
    """How one behaviour is staged."""

    anchors: Callable[[_MapInfo], np.ndarray]  # [N] bool: lanes it can be staged around
    stage: Callable[[_Route], _Stage]
    speed_mps: tuple[float, float]  # range of the focal's desired speed
    turns: bool = False  # the route takes random successors (else the straightest)
    ends_at_anchor: bool = False  # the lane route ends with the anchor lane
    braking: float = 0.0  # share of the braking distance the focal is placed closer to the event
    speed_pulses: bool = False  # the focal's speed schedule may get a braking pulse
    fades: bool = False  # the focal's desired speed fades to 60-100 % over the run
    any_window: bool = False  # nothing to time: the window is drawn up front


# --------------------------------------------------------------------------------- lane filters


def _plain(info: _MapInfo) -> np.ndarray:
    return info.drivable & ~info.inter


def _turning(sign: int) -> Callable[[_MapInfo], np.ndarray]:
    """Intersection connectors turning left (sign 1) or right (-1) by more than 45 degrees."""
    return lambda info: info.drivable & info.inter & (sign * info.turn > math.radians(45))


def _long_plain(info: _MapInfo) -> np.ndarray:
    return _plain(info) & (info.length > 5)


def _with_neighbour(info: _MapInfo) -> np.ndarray:
    return _plain(info) & ((info.ln >= 0) | (info.rn >= 0)) & (info.length > 8)


def _merging(info: _MapInfo) -> np.ndarray:
    """Lanes that bend into a lane shared with a sibling (the ending lane of a merge)."""
    ok = np.zeros(info.lanes.num_lanes, dtype=bool)
    for i in np.flatnonzero(_plain(info)):
        sib = info.siblings[i]
        if sib and info.wiggle[i] > max(info.wiggle[j] for j in sib) + 0.03:
            ok[i] = True
    return ok


def _dead_ends(info: _MapInfo) -> np.ndarray:
    return _plain(info) & np.array([len(s) == 0 for s in info.succ]) & (info.length > 5)


def _rightmost(info: _MapInfo) -> np.ndarray:
    return _plain(info) & (info.rn < 0) & (info.length > 8)


# ------------------------------------------------------------------------------------- planners


def _stage_lane_keep(r: _Route) -> _Stage:
    return _Stage(r.s_anchor + float(r.rng.uniform(0, r.a_len)))


def _stage_turn(r: _Route) -> _Stage:
    """The event is entering the turning connector."""
    return _Stage(r.s_anchor)


def _stage_merge(r: _Route) -> _Stage:
    """The event is the end of the ending lane."""
    return _Stage(r.s_anchor + r.a_len)


def _stage_no_successor(r: _Route) -> _Stage:
    """Past the end of the dead-end lane the focal drives on, straight or around a bend."""
    rng = r.rng
    end_p, end_yaw = r.info.point_at(r.anchor, r.a_len)
    if rng.random() < 0.35:
        ext_pts, _ = _integrate(end_p, end_yaw, [(250.0, 0.0, 0.0)], ds=2.0)
    else:
        k = float(rng.choice([-1, 1]) * rng.uniform(1 / 120, 1 / 45))
        ext_pts, _ = _integrate(
            end_p,
            end_yaw,
            [
                (float(rng.uniform(5, 20)), 0.0, 0.0),
                (20.0, 0.0, k),
                (float(rng.uniform(15, 40)), k, k),
                (20.0, k, 0.0),
                (220.0, 0.0, 0.0),
            ],
            ds=2.0,
        )
    return _Stage(r.s_anchor + r.a_len, raw=_Raw.join(r.lane_raw, _Raw.free(ext_pts[1:])))


def _stage_curved_road(r: _Route) -> _Stage:
    """The event is the start of the first curve ahead (outside intersections)."""
    lane_raw, info = r.lane_raw, r.info
    pts = _finalize(lane_raw, int(lane_raw.s[-1]) + 1)[0]
    h = np.unwrap(_headings(pts))
    ix = np.arange(len(h))
    ahead = np.abs(h[np.minimum(ix + 80, len(h) - 1)] - h)
    bend = np.abs(h[np.minimum(ix + 5, len(h) - 1)] - h[np.maximum(ix - 5, 0)]) > 10.0 / 150.0
    ok = np.flatnonzero((ahead > math.radians(32)) & bend & (ix > 60))
    ok = ok[~info.inter[np.clip(lane_raw.at(ok.astype(float))[1], 0, None)]] if len(ok) else ok
    if len(ok) == 0:
        raise _Retry("no curve ahead on this route")
    return _Stage(float(ok[0]))


def _stage_lane_change(r: _Route) -> _Stage:
    """At the trigger step the focal slides into a neighbour lane (the preferred side if it has one)."""
    rng, info, plan, lane_raw, v_f = r.rng, r.info, r.plan, r.lane_raw, r.v_f
    s_event = r.s_anchor + float(rng.uniform(0, 0.4)) * r.a_len
    prefer = str(rng.choice(["left", "right"]))
    dur_s = float(rng.uniform(2.5, 4.0))

    def trigger(s_now: float, v_now: float) -> tuple[_Raw, list, bool] | None:
        s0 = s_now + 1.0
        lane = int(lane_raw.at(np.array([s0 + 2.0]))[1][0])
        if lane < 0 or info.inter[lane]:
            return None
        sides = [("left", int(info.ln[lane])), ("right", int(info.rn[lane]))]
        sides = [x for x in sorted(sides, key=lambda x: x[0] != prefer) if x[1] >= 0]
        if not sides:
            return None
        plan.side, nb = sides[0]
        nb_back = [q for q in info.pred[nb] if not info.inter[q]][:1]
        nb_route = nb_back + _route_forward(rng, info, nb, _needed_length(v_f), "straight", seen=set(nb_back))
        raw_new, lat = _blend(lane_raw, _raw_route(info, nb_route), s0, max(v_now * dur_s, 15.0))
        return (raw_new, [], True) if 2.5 <= lat <= 5.0 else None

    return _Stage(s_event, trigger=trigger)


def _opposite_lane(info: _MapInfo, p: np.ndarray, yaw: float, lo: float, hi: float) -> tuple[int, float, float]:
    """A lane heading against ``yaw`` whose centreline passes ``lo``..``hi`` m to the left of ``p``:
    (lane, left offset, arc length of the foot point), or (-1, 0, 0)."""
    near = np.flatnonzero(info.drivable & ~info.inter & (np.linalg.norm(info.mid - p, axis=-1) < hi + 60))
    best = (-1, 0.0, 0.0)
    for l in near:
        s, lat = _project(info.cl[l], p)
        if not (0.5 < s < info.length[l] - 0.5):
            continue
        _, h = info.point_at(int(l), s)
        if abs(float(_wrap(h - yaw - np.pi))) > math.radians(30) or not (lo <= lat <= hi):
            continue
        if best[0] < 0 or lat < best[1]:
            best = (int(l), lat, s)
    return best


def _stage_u_turn(r: _Route) -> _Stage:
    """At the trigger step the focal brakes and turns round, into the opposite lane if there is one."""
    rng, info, plan, lane_raw, v_f = r.rng, r.info, r.plan, r.lane_raw, r.v_f
    s_event = r.s_anchor + float(rng.uniform(0.2, 0.8)) * r.a_len
    blend_m = float(rng.uniform(12, 22))
    r_free = float(rng.uniform(4.5, 7.0))

    def trigger(s_now: float, v_now: float) -> tuple[_Raw, list, bool] | None:
        # Brake comfortably to the turning speed, then start the arc.
        s_u = s_now + 1.0 + max(v_now * v_now - 2.5 * 5.5, 0.0) / (2 * 2.2)
        p_u = lane_raw.at(np.array([s_u]))[0][0]
        q = lane_raw.at(np.array([s_u + 2.0]))[0][0]
        y_u = math.atan2(q[1] - p_u[1], q[0] - p_u[0])
        opp, lat, _ = _opposite_lane(info, p_u, y_u, 3.0, 22.0)
        radius = float(np.clip(lat / 2 if opp >= 0 else r_free, 4.5, 8.0))
        arc = _arc(p_u, y_u, radius, math.pi)
        back_dir = -np.array([math.cos(y_u), math.sin(y_u)])
        tail = _Raw.free(arc[-1] + back_dir * np.arange(1.0, 260.0, 2.0)[:, None])
        if opp >= 0:
            q_back = [q for q in info.pred[opp] if not info.inter[q]][:1]
            q_route = q_back + _route_forward(rng, info, opp, _needed_length(v_f), "straight", seen=set(q_back))
            tail, _ = _blend(tail, _raw_route(info, q_route), 0.0, blend_m)
        plan.side = "into the opposite lane" if opp >= 0 else "onto the unmapped far side"
        return _Raw.join(lane_raw.cut(s_u), _Raw.free(arc), tail), [], False

    return _Stage(s_event, trigger=trigger)


def _stage_pull_off(r: _Route) -> _Stage:
    """At the trigger step the focal leaves the rightmost lane into an unmapped lot and parks there."""
    rng, info, plan, lane_raw = r.rng, r.info, r.plan, r.lane_raw
    s_event = r.s_anchor + float(rng.uniform(0.1, 0.9)) * r.a_len
    phi = math.radians(float(rng.uniform(50, 95)))
    ahead, lateral = float(rng.uniform(8, 15)), float(rng.uniform(9, 16))
    inside = float(rng.uniform(6, 14))

    def trigger(s_now: float, v_now: float) -> tuple[_Raw, list, bool] | None:
        s_p = s_now + 1.0 + max(v_now * v_now - 2.5 * 8.0, 0.0) / (2 * 2.2)
        p0 = lane_raw.at(np.array([s_p]))[0][0]
        q = lane_raw.at(np.array([s_p + 2.0]))[0][0]
        lane = int(lane_raw.at(np.array([s_p]))[1][0])
        if lane < 0 or info.rn[lane] >= 0 or info.inter[lane]:
            return None
        y0 = math.atan2(q[1] - p0[1], q[0] - p0[0])
        t = np.array([math.cos(y0), math.sin(y0)])
        nl = np.array([-math.sin(y0), math.cos(y0)])
        p1 = p0 + ahead * t - lateral * nl
        y1 = y0 - phi
        curve = _resample(_hermite(p0, y0, p1, y1, n=40), 0.7)[1:]
        d1 = np.array([math.cos(y1), math.sin(y1)])
        if info.distance_to_lanes(p1 + d1 * inside)[0] < OFF_MAP_MIN_DIST_M + 1.5:
            return None
        lot = p1 + d1 * np.arange(1.0, inside + 120.0, 1.0)[:, None]
        s_lot = s_p + float(_cum_length(np.concatenate([[p0], curve]))[-1]) + inside
        plan.side = f"{math.degrees(phi):.0f} deg"
        return (
            _Raw.join(lane_raw.cut(s_p), _Raw.free(curve), _Raw.free(lot)),
            [(s_lot, 0, SIM_STEPS + 1, 10**6)],
            False,
        )

    return _Stage(s_event, trigger=trigger)


def _stage_stop(r: _Route) -> _Stage:
    """A stop with a cause: a red light or stop sign at the intersection entry, yielding (a stop
    line triggered ahead of the focal), a stopping leader or a stationary vehicle."""
    rng = r.rng
    causes = ["yield", "leader", "parked"] + (["light", "light", "sign"] if r.entries else [])
    cause = str(causes[int(rng.integers(len(causes)))])
    if cause in ("light", "sign"):
        k = r.entries[0]
        s_event = float(sum(r.info.length[l] for l in r.route[: k + 1])) - 3.0
    else:
        s_event = r.s_anchor + float(rng.uniform(0, r.a_len))
    stage = _Stage(s_event, cause=cause)
    if cause == "yield":
        wait = int(rng.integers(15, 60)) if rng.random() < 0.7 else 10**6
        decel = float(rng.uniform(1.5, 3.0))
        lane_raw = r.lane_raw

        def trigger(s_now: float, v_now: float) -> tuple[_Raw, list, bool] | None:
            s_stop = s_now + v_now * v_now / (2 * decel) + 3.5
            return lane_raw, [(s_stop, 0, SIM_STEPS + 1, wait)], True

        stage.trigger = trigger
    elif cause == "leader":
        stage.leader_stop_s = s_event + float(rng.uniform(8, 14))
    elif cause == "parked":
        stage.parked_s = s_event + float(rng.uniform(8, 14))
    return stage


#: The registry: one entry per name in :data:`BEHAVIOURS`.
_BEHAVIOURS: dict[str, _Behaviour] = {
    "lane_keep": _Behaviour(_long_plain, _stage_lane_keep, (8, 16), speed_pulses=True, any_window=True),
    "left_turn": _Behaviour(_turning(1), _stage_turn, (8, 13), turns=True, braking=0.25),
    "right_turn": _Behaviour(_turning(-1), _stage_turn, (8, 13), turns=True, braking=0.25),
    "lane_change": _Behaviour(_with_neighbour, _stage_lane_change, (9, 16)),
    "stop": _Behaviour(_long_plain, _stage_stop, (7, 14), braking=1.0),
    "merge": _Behaviour(_merging, _stage_merge, (9, 15), speed_pulses=True),
    "curved_road": _Behaviour(_long_plain, _stage_curved_road, (9, 16), speed_pulses=True),
    "u_turn": _Behaviour(_long_plain, _stage_u_turn, (6, 10), braking=0.25),
    "no_successor": _Behaviour(_dead_ends, _stage_no_successor, (7, 13), ends_at_anchor=True, fades=True),
    "pull_off": _Behaviour(_rightmost, _stage_pull_off, (7, 12), braking=0.25),
}
assert tuple(_BEHAVIOURS) == BEHAVIOURS


def _behaviour(name: str) -> _Behaviour:
    spec = _BEHAVIOURS.get(name)
    if spec is None:
        raise SynthError(f"unknown behaviour {name!r}; choose one of {', '.join(BEHAVIOURS)}")
    return spec


def _anchor_candidates(info: _MapInfo, behaviour: str) -> np.ndarray:
    """Lanes around which ``behaviour`` can be staged."""
    return np.flatnonzero(_behaviour(behaviour).anchors(info))


def _plan_focal(rng: np.random.Generator, info: _MapInfo, behaviour: str) -> _Plan:
    """Draw a route and manoeuvre for the focal that stages ``behaviour`` around sim step ~20+t."""
    spec = _behaviour(behaviour)
    cands = _anchor_candidates(info, behaviour)
    if len(cands) == 0:
        raise SynthError(f"behaviour {behaviour!r} cannot be staged on this map: no lane suits it")
    anchor = int(cands[int(rng.integers(len(cands)))])
    v_f = float(rng.uniform(*spec.speed_mps))
    t_nominal_s = (WINDOW_SLACK / 2 + float(np.mean(EVENT_STEP_RANGE[behaviour]))) * DT_S
    lead_in = v_f * t_nominal_s + 40.0
    back = _route_backward(rng, info, anchor, lead_in)
    if spec.ends_at_anchor:
        route = back + [anchor]
    else:
        mode = "random" if spec.turns else "straight"
        route = back + _route_forward(rng, info, anchor, _needed_length(v_f), mode, seen=set(back))
    lane_raw = _raw_route(info, route)
    plan = _Plan(behaviour=behaviour, focal=None, lane_raw=lane_raw, s_event=0.0, entry_heading=None)  # type: ignore[arg-type]
    entries = [k for k, l in enumerate(route[:-1]) if info.entry[l] and info.inter[route[k + 1]]]
    s_anchor = float(sum(info.length[l] for l in back))
    stage = spec.stage(_Route(rng, info, plan, anchor, route, s_anchor, float(info.length[anchor]), entries, v_f))

    # Start the focal where, at its speed, it reaches the event at the nominal time.
    b_est = 2.0
    dist = v_f * t_nominal_s - spec.braking * v_f * v_f / (2 * b_est)
    s_init = max(0.0, stage.s_event - dist)
    pulses = 1 if spec.speed_pulses and rng.random() < 0.5 else 0
    raw = stage.raw if stage.raw is not None else lane_raw
    focal = _vehicle(rng, raw, s_init, v_f, changes=int(rng.integers(0, 3)), pulses=pulses)
    focal.role = "focal"
    focal.v_init = v_f * float(rng.uniform(0.85, 1.0))
    if spec.fades:
        focal.vdes_t = focal.vdes_t * np.interp(np.arange(SIM_STEPS), [0, SIM_STEPS], [1.0, rng.uniform(0.6, 1.0)])
    if stage.cause == "sign":
        focal.stops.append((stage.s_event, 0, SIM_STEPS + 1, int(rng.integers(10, 30))))
    plan.focal, plan.s_event, plan.cause = focal, stage.s_event, stage.cause
    plan.leader_stop_s, plan.parked_s, plan.v_focal = stage.leader_stop_s, stage.parked_s, v_f
    plan.entry_heading = float(info.h_end[route[entries[0]]]) if entries else None
    if stage.trigger is not None:
        # Manoeuvres start at a chosen step wherever the focal then is: the window is fixed first.
        plan.trigger = stage.trigger
        plan.window_start = int(rng.integers(0, WINDOW_SLACK + 1))
        lo, hi = EVENT_STEP_RANGE[behaviour] if stage.cause != "yield" else (50, 58)
        plan.trigger_step = plan.window_start + int(rng.integers(lo, hi + 1))
        focal.s_init = max(0.0, stage.s_event - 0.92 * v_f * plan.trigger_step * DT_S)
    elif spec.any_window:
        plan.window_start = int(rng.integers(0, WINDOW_SLACK + 1))
        focal.s_init = max(0.0, stage.s_event - 0.92 * v_f * (plan.window_start + NUM_OBSERVED) * DT_S)
    return plan
