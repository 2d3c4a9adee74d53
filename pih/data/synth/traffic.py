"""Agents (vehicles, buses, cyclists, pedestrians) and the traffic spawned around the focal."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from pih.data.synth.constants import SIM_STEPS, _needed_length
from pih.data.synth.geometry import _headings, _offset
from pih.data.synth.routing import _blend, _finalize, _MapInfo, _Raw, _raw_route, _route_forward

if TYPE_CHECKING:
    from pih.data.synth.behaviours import _Plan


@dataclass(eq=False)
class _Agent:
    """One simulated agent before vectorisation."""

    object_type: str
    raw: _Raw
    s_init: float
    v_init: float
    vdes_t: np.ndarray  # [SIM_STEPS] desired speed schedule, m/s
    size_m: tuple[float, float]
    a_max: float = 1.8
    b_comf: float = 2.0
    headway_s: float = 1.4
    gap_m: float = 2.5
    a_lat: float = 2.5
    yaw_rate_max: float = 1.0
    yaw_acc_max: float = 2.5
    lateral_offset_m: float = 0.0
    stops: list[tuple[float, int, int, int]] = field(default_factory=list)  # (s, t_on, t_off, wait)
    follows_signals: bool = True
    role: str = "other"  # focal, leader, follower (these share the focal's lane route), parked, other


def _speed_schedule(
    rng: np.random.Generator, base: float, changes: int, lo: float = 3.0, hi: float = 22.0, pulses: int = 0
) -> np.ndarray:
    """[SIM_STEPS] desired speed: ``base`` with smooth ramps to new levels and braking pulses."""
    t = np.arange(SIM_STEPS, dtype=np.float64)
    knots_t, knots_v = [0.0], [base]
    for tc in np.sort(rng.uniform(0, SIM_STEPS, changes)):
        ramp = float(rng.uniform(15, 35))
        knots_t += [float(tc), float(tc) + ramp]
        knots_v += [knots_v[-1], float(np.clip(knots_v[-1] * rng.uniform(0.6, 1.35), lo, hi))]
    order = np.argsort(knots_t, kind="stable")
    v = np.interp(t, np.asarray(knots_t)[order], np.asarray(knots_v)[order])
    for _ in range(pulses):
        t0, dur = float(rng.uniform(10, SIM_STEPS - 20)), float(rng.uniform(15, 40))
        depth = float(rng.uniform(0.25, 0.7))
        w = np.clip(np.minimum((t - t0) / 10.0, (t0 + dur - t) / 10.0), 0.0, 1.0)
        v = v * (1 - (1 - depth) * w)
    return v


def _vehicle(
    rng: np.random.Generator,
    raw: _Raw,
    s_init: float,
    v_des: float,
    changes: int = 1,
    pulses: int = 0,
    bus: bool = False,
) -> _Agent:
    size = (12.0, 2.6) if bus else (float(rng.uniform(4.2, 5.2)), float(rng.uniform(1.8, 2.05)))
    return _Agent(
        object_type="bus" if bus else "vehicle",
        raw=raw,
        s_init=s_init,
        v_init=v_des * float(rng.uniform(0.75, 1.0)),
        vdes_t=_speed_schedule(rng, v_des, changes, pulses=pulses),
        size_m=size,
        a_max=float(rng.uniform(1.2, 2.6)),
        b_comf=float(rng.uniform(1.6, 3.0)),
        headway_s=float(rng.uniform(0.9, 1.8)),
        gap_m=float(rng.uniform(2.0, 3.5)),
        a_lat=float(rng.uniform(1.8, 3.0)),
    )


def _spawn_others(rng: np.random.Generator, info: _MapInfo, plan: _Plan, centre: np.ndarray) -> list[_Agent]:
    """Leader/follower of the focal, traffic on every lane near ``centre``, a few cyclists and pedestrians."""
    agents: list[_Agent] = []
    occupied = [plan.focal.raw.at(np.array([plan.focal.s_init]))[0][0]]
    f = plan.focal
    v_f = plan.v_focal

    def free_spot(p: np.ndarray, clearance: float = 10.0) -> bool:
        return all(float(np.linalg.norm(p - q)) > clearance for q in occupied)

    b = plan.behaviour
    want_leader = plan.leader_stop_s is not None or rng.random() < {"lane_keep": 0.75, "lane_change": 0.85}.get(b, 0.45)
    if plan.parked_s is not None:
        p = plan.lane_raw.at(np.array([plan.parked_s]))[0][0]
        park = _vehicle(rng, plan.lane_raw, plan.parked_s, 0.0, changes=0)
        park.v_init = 0.0
        park.vdes_t[:] = 0.0
        park.stops.append((plan.parked_s + park.size_m[0] / 2 + 0.3, 0, SIM_STEPS + 1, 10**6))
        park.follows_signals = False
        park.role = "parked"
        agents.append(park)
        occupied.append(p)
    if want_leader:
        gap = float(rng.uniform(12, 30)) + 0.8 * v_f
        s_l = f.s_init + gap
        if plan.leader_stop_s is not None:
            s_l = min(s_l, plan.leader_stop_s - 30.0)
        p = plan.lane_raw.at(np.array([s_l]))[0][0]
        if s_l > f.s_init + 10 and free_spot(p, 8.0):
            slow = float(rng.uniform(0.7, 0.9)) if b == "lane_change" else float(rng.uniform(0.8, 1.05))
            lead = _vehicle(
                rng, plan.lane_raw, s_l, v_f * slow, changes=int(rng.integers(0, 2)), pulses=int(rng.integers(1, 3))
            )
            if plan.leader_stop_s is not None:
                lead.stops.append(
                    (plan.leader_stop_s, 0, SIM_STEPS + 1, int(rng.integers(20, 60)) if rng.random() < 0.6 else 10**6)
                )
            lead.role = "leader"
            agents.append(lead)
            occupied.append(p)
    if rng.random() < 0.5 and f.s_init > 15:
        s_b = f.s_init - float(rng.uniform(10, 25)) - 0.5 * v_f
        if s_b > 0:
            p = plan.lane_raw.at(np.array([s_b]))[0][0]
            if free_spot(p, 8.0):
                follow = _vehicle(
                    rng, plan.lane_raw, s_b, v_f * float(rng.uniform(0.9, 1.15)), changes=int(rng.integers(0, 2))
                )
                follow.role = "follower"
                agents.append(follow)
                occupied.append(p)

    lanes = np.flatnonzero(info.drivable & (np.linalg.norm(info.mid - centre, axis=-1) < 130.0))
    if len(lanes) == 0:
        return agents
    weight = info.length[lanes] / info.length[lanes].sum()
    n_target = int(rng.integers(14, 30))
    for _ in range(n_target * 2):
        if len(agents) >= n_target:
            break
        lane = int(lanes[rng.choice(len(lanes), p=weight)])
        u = float(rng.uniform(0, info.length[lane]))
        p, _ = info.point_at(lane, u)
        if not free_spot(p):
            continue
        v_des = float(rng.uniform(6, 15))
        route = _route_forward(rng, info, lane, _needed_length(v_des) + u)
        raw = _raw_route(info, route)
        bus = rng.random() < 0.07
        ag = _vehicle(
            rng,
            raw,
            u,
            v_des * (0.8 if bus else 1.0),
            changes=int(rng.integers(0, 3)),
            pulses=int(rng.random() < 0.25),
            bus=bus,
        )
        if rng.random() < 0.22:  # a lane change somewhere ahead
            s_lc = u + float(rng.uniform(5, 90))
            _, l_arr, _ = raw.at(np.array([s_lc]))
            l_at = int(l_arr[0])
            if l_at >= 0 and not info.inter[l_at]:
                nbs = [x for x in (int(info.ln[l_at]), int(info.rn[l_at])) if x >= 0]
                if nbs:
                    nb = nbs[int(rng.integers(len(nbs)))]
                    nb_back = [q for q in info.pred[nb] if not info.inter[q]][:1]
                    nb_route = nb_back + _route_forward(rng, info, nb, _needed_length(v_des), seen=set(nb_back))
                    blended, lat = _blend(raw, _raw_route(info, nb_route), s_lc, v_des * float(rng.uniform(2.5, 4.0)))
                    if 2.5 <= lat <= 5.0:
                        ag.raw = blended
        if rng.random() < 0.07:  # an unexplained stop (parking, picking someone up), then on again
            ag.stops.append((u + float(rng.uniform(20, 90)), 0, SIM_STEPS + 1, int(rng.integers(15, 60))))
        agents.append(ag)
        occupied.append(p)

    right = lanes[(info.rn[lanes] < 0) & ~info.inter[lanes]]
    if len(right):
        for _ in range(int(rng.random() < 0.35) * int(rng.integers(1, 3))):
            lane = int(right[int(rng.integers(len(right)))])
            u = float(rng.uniform(0, info.length[lane]))
            p, _ = info.point_at(lane, u)
            if not free_spot(p, 6.0):
                continue
            v_des = float(rng.uniform(3.5, 6.5))
            raw = _raw_route(info, _route_forward(rng, info, lane, _needed_length(v_des) + u, "straight"))
            agents.append(
                _Agent(
                    "cyclist",
                    raw,
                    u,
                    v_des * 0.9,
                    _speed_schedule(rng, v_des, 1, 2.0, 8.0),
                    (1.8, 0.7),
                    a_max=1.0,
                    b_comf=2.0,
                    headway_s=1.0,
                    gap_m=2.0,
                    a_lat=2.0,
                    yaw_rate_max=1.2,
                    lateral_offset_m=-1.1,
                )
            )
            occupied.append(p)
        for _ in range(int(rng.random() < 0.5) * int(rng.integers(1, 4))):
            lane = int(right[int(rng.integers(len(right)))])
            route = _route_forward(rng, info, lane, 70.0, "straight")
            raw = _raw_route(info, route)
            v_des = float(rng.uniform(0.9, 1.6))
            pts, _, _ = _finalize(raw, int(raw.s[-1]) + 1)
            walk = _offset(pts, _headings(pts), -float(rng.uniform(4.0, 6.0)))
            if rng.random() < 0.5:
                walk = walk[::-1]
            u = float(rng.uniform(0, max(len(walk) - 30, 1)))
            agents.append(
                _Agent(
                    "pedestrian",
                    _Raw.free(walk),
                    u,
                    v_des,
                    _speed_schedule(rng, v_des, 1, 0.5, 2.0),
                    (0.6, 0.6),
                    a_max=0.6,
                    b_comf=1.0,
                    a_lat=1.0,
                    yaw_rate_max=1.5,
                    yaw_acc_max=3.0,
                    follows_signals=False,
                )
            )
    return agents
