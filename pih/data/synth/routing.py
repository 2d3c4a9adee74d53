"""Lane graph analysis, routes along successors, and the reference paths agents follow.

:class:`_MapInfo` reads any :class:`~pih.scene.LaneGraph` (synthetic or real AV2), so routing
and everything after it work on both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pih.data.synth.constants import SynthError
from pih.data.synth.geometry import _cum_length, _point_lane_distance, _smootherstep, _wrap
from pih.scene import LaneGraph


class _MapInfo:
    """Per-lane geometry and topology of any LaneGraph, in the form the planner needs."""

    def __init__(self, lanes: LaneGraph) -> None:
        n = lanes.num_lanes
        if n == 0:
            raise SynthError("the map has no lanes to put traffic on")
        self.lanes = lanes
        cl = lanes.centerline_m  # [N, C, 2]
        self.cl = cl
        seg = np.linalg.norm(np.diff(cl, axis=1), axis=-1)  # [N, C-1]
        self.cum = np.concatenate([np.zeros((n, 1)), np.cumsum(seg, 1)], 1)  # [N, C]
        self.length = self.cum[:, -1]
        d0, d1 = cl[:, 1] - cl[:, 0], cl[:, -1] - cl[:, -2]
        self.h_start = np.arctan2(d0[:, 1], d0[:, 0])
        self.h_end = np.arctan2(d1[:, 1], d1[:, 0])
        self.turn = _wrap(self.h_end - self.h_start)
        self.inter = np.asarray(lanes.is_intersection, dtype=bool)
        self.drivable = np.isin(lanes.lane_type, ("VEHICLE", "BUS")) & (self.length > 1.0)
        self.succ: list[list[int]] = [list(s) for s in lanes.successor_index]
        self.pred: list[list[int]] = [[] for _ in range(n)]
        for i, row in enumerate(self.succ):
            for j in row:
                self.pred[j].append(i)
        idx = lanes.index_by_id
        self.ln = np.array([idx.get(int(x), -1) for x in lanes.left_neighbor_id], dtype=np.int64)
        self.rn = np.array([idx.get(int(x), -1) for x in lanes.right_neighbor_id], dtype=np.int64)
        self.entry = np.array([(not self.inter[i]) and any(self.inter[j] for j in self.succ[i]) for i in range(n)])
        self.mid = cl[:, cl.shape[1] // 2]
        d = np.diff(cl, axis=1)
        # Largest heading deviation from the lane's final heading: high for a lane that bends in.
        self.wiggle = np.abs(_wrap(np.arctan2(d[..., 1], d[..., 0]) - self.h_end[:, None])).max(-1)
        # Lanes that share a successor outside intersections (a merge): agents see each other there.
        self.siblings: list[list[int]] = [[] for _ in range(n)]
        for j in range(n):
            ps = [p for p in self.pred[j] if not self.inter[p]]
            for p in ps:
                self.siblings[p] += [q for q in ps if q != p]

    def point_at(self, lane: int, s: float) -> tuple[np.ndarray, float]:
        """Centreline point and heading of ``lane`` at arc length ``s``."""
        cum, c = self.cum[lane], self.cl[lane]
        s = min(max(s, 0.0), cum[-1])
        p = np.array([np.interp(s, cum, c[:, 0]), np.interp(s, cum, c[:, 1])])
        k = min(int(np.searchsorted(cum, s, side="right")) - 1, len(cum) - 2)
        d = c[k + 1] - c[k]
        return p, math.atan2(d[1], d[0])

    def distance_to_lanes(self, points: np.ndarray) -> np.ndarray:
        return _point_lane_distance(np.asarray(points, dtype=np.float64).reshape(-1, 2), self.cl)


def _choose_successor(rng: np.random.Generator, info: _MapInfo, lane: int, mode: str, seen: set[int]) -> int:
    """Next lane of a route: ``straight`` prefers the least turning successor, ``random`` any."""
    options = [j for j in info.succ[lane] if j not in seen and info.drivable[j]]
    if not options:
        return -1
    if mode == "straight" and len(options) > 1:
        return min(options, key=lambda j: abs(float(info.turn[j])))
    return int(options[int(rng.integers(len(options)))])


def _route_forward(
    rng: np.random.Generator,
    info: _MapInfo,
    start: int,
    length_m: float,
    mode: str = "random",
    seen: set[int] | None = None,
) -> list[int]:
    """Lanes from ``start`` along successors until ``length_m`` is covered or the graph ends."""
    route, seen = [start], set(seen or ()) | {start}
    total = float(info.length[start])
    while total < length_m:
        nxt = _choose_successor(rng, info, route[-1], mode, seen)
        if nxt < 0:
            break
        route.append(nxt)
        seen.add(nxt)
        total += float(info.length[nxt])
    return route


def _route_backward(rng: np.random.Generator, info: _MapInfo, lane: int, length_m: float) -> list[int]:
    """Predecessor lanes leading into ``lane`` (excluded), oldest first, covering ``length_m``."""
    back: list[int] = []
    seen, cur, total = {lane}, lane, 0.0
    while total < length_m:
        options = [p for p in info.pred[cur] if p not in seen and info.drivable[p]]
        if not options:
            break
        straight = [p for p in options if not info.inter[p] or abs(float(info.turn[p])) < 0.5]
        pool = straight if straight and rng.random() < 0.8 else options
        cur = int(pool[int(rng.integers(len(pool)))])
        back.append(cur)
        seen.add(cur)
        total += float(info.length[cur])
    return back[::-1]


@dataclass
class _Raw:
    """A reference path before resampling: points [K, 2], lane index [K] (-1 = no lane) and arc
    length within that lane [K]. Lane attributes describe the segment ending at each point."""

    pts: np.ndarray
    lane: np.ndarray
    slane: np.ndarray

    @property
    def s(self) -> np.ndarray:
        return _cum_length(self.pts)

    def cut(self, s_max: float) -> _Raw:
        keep = self.s < s_max
        return _Raw(self.pts[keep], self.lane[keep], self.slane[keep])

    def after(self, s_min: float) -> _Raw:
        keep = self.s > s_min
        return _Raw(self.pts[keep], self.lane[keep], self.slane[keep])

    def at(self, s_query: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points [Q, 2], lanes [Q] and within-lane arc lengths [Q] at arc lengths ``s_query``."""
        s = self.s
        q = np.clip(np.asarray(s_query, dtype=np.float64), 0.0, s[-1])
        pts = np.stack([np.interp(q, s, self.pts[:, 0]), np.interp(q, s, self.pts[:, 1])], -1)
        idx = np.clip(np.searchsorted(s, q, side="left"), 0, len(s) - 1)
        start = np.concatenate([[True], self.lane[1:] != self.lane[:-1]])
        run_first = np.maximum.accumulate(np.where(start, np.arange(len(s)), 0))
        origin = s[run_first] - self.slane[run_first]
        return pts, self.lane[idx], q - origin[idx]

    @staticmethod
    def join(*parts: _Raw) -> _Raw:
        parts = tuple(p for p in parts if len(p.pts))
        return _Raw(
            np.concatenate([p.pts for p in parts]),
            np.concatenate([p.lane for p in parts]),
            np.concatenate([p.slane for p in parts]),
        )

    @staticmethod
    def free(pts: np.ndarray) -> _Raw:
        return _Raw(np.asarray(pts, dtype=np.float64), np.full(len(pts), -1, dtype=np.int64), np.zeros(len(pts)))


def _raw_route(info: _MapInfo, route: list[int]) -> _Raw:
    """The centrelines of ``route`` chained into one raw path."""
    pts: list[np.ndarray] = []
    lane: list[np.ndarray] = []
    slane: list[np.ndarray] = []
    for n, l in enumerate(route):
        c, cum = info.cl[l], info.cum[l]
        first = 1 if n and np.linalg.norm(c[0] - pts[-1][-1]) < 1.0 else 0
        pts.append(c[first:])
        lane.append(np.full(len(c) - first, l, dtype=np.int64))
        slane.append(cum[first:])
    return _Raw(np.concatenate(pts), np.concatenate(lane), np.concatenate(slane))


def _project(pts: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    """(arc length of the nearest point on polyline ``pts`` to ``q``, signed left offset)."""
    a, b = pts[:-1], pts[1:]
    ab = b - a
    t = np.clip(((q - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    foot = a + t[:, None] * ab
    d = np.linalg.norm(foot - q, axis=-1)
    k = int(d.argmin())
    s = _cum_length(pts)
    cross = ab[k, 0] * (q[1] - a[k, 1]) - ab[k, 1] * (q[0] - a[k, 0])
    return float(s[k] + t[k] * np.linalg.norm(ab[k])), float(math.copysign(d[k], cross))


def _blend(a: _Raw, b: _Raw, s0: float, length: float) -> tuple[_Raw, float]:
    """Path that follows ``a`` up to s0, slides onto ``b`` over ``length`` metres (minimum-jerk
    lateral profile) and follows ``b`` afterwards. Returns it and the lateral distance bridged."""
    s1 = s0 + length
    q1, _, _ = a.at(np.array([s1]))
    sb1, lat = _project(b.pts, q1[0])
    if sb1 < length - 1.0 or sb1 > b.s[-1] - 0.5:
        return a, math.inf  # ``b`` does not run alongside the whole blend: no sensible path
    n = max(int(math.ceil(length / 1.0)), 2)
    u = np.linspace(0.0, 1.0, n + 1)[1:]
    pa, la, sla = a.at(s0 + u * length)
    pb, lb, slb = b.at(sb1 - length + u * length)
    h = _smootherstep(u)[:, None]
    pts = (1 - h) * pa + h * pb
    second = u >= 0.5
    mid = _Raw(pts, np.where(second, lb, la), np.where(second, slb, sla))
    return _Raw.join(a.cut(s0), mid, b.after(sb1)), abs(lat)


def _finalize(raw: _Raw, n_points: int, ds: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resample to ``n_points`` every ``ds`` metres: points [S, 2], lane [S], slane [S]; a path
    shorter than that is extended straight along its last direction (no lane)."""
    s = raw.s
    need = (n_points - 1) * ds
    if s[-1] < need + ds:
        d = raw.pts[-1] - raw.pts[max(len(raw.pts) - 2, 0)]
        d = d / max(float(np.linalg.norm(d)), 1e-9) if np.linalg.norm(d) > 1e-9 else np.array([1.0, 0.0])
        ext = raw.pts[-1] + d * (need - s[-1] + 2 * ds)
        raw = _Raw.join(raw, _Raw.free(ext[None]))
    pts, lane, slane = raw.at(np.arange(n_points) * ds)
    return pts, lane, np.where(lane >= 0, slane, 0.0)


def _arc(p: np.ndarray, yaw: float, radius: float, angle: float, step: float = 0.7) -> np.ndarray:
    """Points of a circular arc starting at ``p`` heading ``yaw``, turning ``angle`` (left > 0)."""
    n = max(int(math.ceil(abs(angle) * radius / step)), 2)
    phi = np.linspace(0.0, angle, n + 1)[1:]
    sgn = math.copysign(1.0, angle)
    t = np.array([math.cos(yaw), math.sin(yaw)])
    nl = np.array([-math.sin(yaw), math.cos(yaw)])
    c = p + sgn * radius * nl
    return c + radius * (np.sin(np.abs(phi))[:, None] * t - sgn * np.cos(phi)[:, None] * nl)
