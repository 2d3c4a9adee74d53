"""Procedural road maps (straight, curved, 4-way, T junction, merge, dead end) as :class:`MapData`."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pih.data.av2 import MapData
from pih.data.synth.constants import LANE_WIDTH_M, MAP_KINDS, SynthError
from pih.data.synth.geometry import _headings, _hermite, _integrate, _offset, _resample, _smootherstep, _wrap
from pih.scene import LaneGraph, MapAreas


class _MapBuilder:
    """Accumulates lanes, links and areas, then builds a rotated :class:`MapData`."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.next_id = int(rng.integers(10_000_000, 90_000_000))
        self.left: list[np.ndarray] = []
        self.right: list[np.ndarray] = []
        self.inter: list[bool] = []
        self.lmark: list[str] = []
        self.rmark: list[str] = []
        self.ids: list[int] = []
        self.succ: dict[int, list[int]] = {}
        self.pred: dict[int, list[int]] = {}
        self.ln: dict[int, int] = {}
        self.rn: dict[int, int] = {}
        self.areas: list[np.ndarray] = []
        self.crosswalks: list[tuple[np.ndarray, np.ndarray]] = []

    def lane(
        self,
        left: np.ndarray,
        right: np.ndarray,
        inter: bool = False,
        lmark: str = "DASHED_WHITE",
        rmark: str = "DASHED_WHITE",
    ) -> int:
        lid = self.next_id
        self.next_id += int(self.rng.integers(1, 40))
        self.ids.append(lid)
        self.left.append(left)
        self.right.append(right)
        self.inter.append(inter)
        self.lmark.append(lmark)
        self.rmark.append(rmark)
        self.succ[lid] = []
        self.pred[lid] = []
        return lid

    def link(self, a: int, b: int) -> None:
        if b not in self.succ[a]:
            self.succ[a].append(b)
            self.pred[b].append(a)

    def neighbours(self, left_lane: int, right_lane: int) -> None:
        self.rn[left_lane] = right_lane
        self.ln[right_lane] = left_lane

    def build(self) -> MapData:
        rot = float(self.rng.uniform(-np.pi, np.pi))
        c, s = math.cos(rot), math.sin(rot)
        r = np.array([[c, -s], [s, c]])

        def tf(x: np.ndarray) -> np.ndarray:
            return np.round(np.asarray(x)[:, :2] @ r.T, 3)

        lanes = LaneGraph.build(
            self.ids,
            [tf(b) for b in self.left],
            [tf(b) for b in self.right],
            self.inter,
            ["VEHICLE"] * len(self.ids),
            [self.succ[i] for i in self.ids],
            [self.pred[i] for i in self.ids],
            [self.ln.get(i) for i in self.ids],
            [self.rn.get(i) for i in self.ids],
            self.lmark,
            self.rmark,
        )
        base = self.next_id + 1000
        areas = MapAreas.build(
            {base + k: tf(a) for k, a in enumerate(self.areas)},
            {base + 500 + k: (tf(e1), tf(e2)) for k, (e1, e2) in enumerate(self.crosswalks)},
        )
        return MapData(lanes=lanes, areas=areas)


def _sub_idx(i0: int, i1: int, curvy: bool) -> np.ndarray:
    """Indices of reference points kept in a boundary between i0 and i1 (inclusive)."""
    step = 3 if curvy else 10
    return np.unique(np.concatenate([np.arange(i0, i1, step), [i1]]))


@dataclass
class _Road:
    """Lane ids of a two-way road: fwd[k][p] / bwd[k][p], k = 0 innermost, p in travel order."""

    pts: np.ndarray
    yaw: np.ndarray
    width: float
    n_fwd: int
    n_bwd: int
    fwd: list[list[int]]
    bwd: list[list[int]]


def _road_cuts(rng: np.random.Generator, length: int, must: tuple[int, ...] = (), max_piece: int = 57) -> list[int]:
    """Piece boundaries (reference indices, 1 m apart) of 20–``max_piece`` m; ``must`` cuts are kept.
    Curved roads use shorter pieces so that their outer lanes stay under 60 m."""
    cuts = sorted({0, length, *[m for m in must if 0 < m < length]})
    out = [0]
    for a, b in zip(cuts[:-1], cuts[1:]):
        pos = a
        while b - pos > max_piece:
            step = int(rng.integers(20, max_piece + 1))
            if b - (pos + step) < 12:
                step = (b - pos) // 2
            pos += step
            out.append(pos)
        out.append(b)
    return sorted(set(out))


def _add_road(
    mb: _MapBuilder,
    pts: np.ndarray,
    yaw: np.ndarray,
    n_fwd: int,
    n_bwd: int,
    width: float,
    cuts: list[int],
    area: bool = True,
) -> _Road:
    """Lanes of a road along a 1 m reference (``pts`` [K, 2], ``yaw`` [K]): n_fwd lanes to its
    right travelling along it, n_bwd lanes to its left travelling against it."""
    kappa = np.abs(np.gradient(np.unwrap(yaw)))
    fwd: list[list[int]] = []
    bwd: list[list[int]] = []
    for k in range(n_fwd):
        row = []
        for i0, i1 in zip(cuts[:-1], cuts[1:]):
            idx = _sub_idx(i0, i1, bool(kappa[i0 : i1 + 1].max() > 1e-3))
            lb = _offset(pts[idx], yaw[idx], -k * width)
            rb = _offset(pts[idx], yaw[idx], -(k + 1) * width)
            row.append(
                mb.lane(
                    lb,
                    rb,
                    lmark="DOUBLE_SOLID_YELLOW" if k == 0 and n_bwd else "DASHED_WHITE",
                    rmark="SOLID_WHITE" if k == n_fwd - 1 else "DASHED_WHITE",
                )
            )
        fwd.append(row)
    for k in range(n_bwd):
        row = []
        for i0, i1 in reversed(list(zip(cuts[:-1], cuts[1:]))):
            idx = _sub_idx(i0, i1, bool(kappa[i0 : i1 + 1].max() > 1e-3))[::-1]
            lb = _offset(pts[idx], yaw[idx], k * width)
            rb = _offset(pts[idx], yaw[idx], (k + 1) * width)
            row.append(
                mb.lane(
                    lb,
                    rb,
                    lmark="DOUBLE_SOLID_YELLOW" if k == 0 and n_fwd else "DASHED_WHITE",
                    rmark="SOLID_WHITE" if k == n_bwd - 1 else "DASHED_WHITE",
                )
            )
        bwd.append(row)
    for rows in (fwd, bwd):
        for k, row in enumerate(rows):
            for a, b in zip(row[:-1], row[1:]):
                mb.link(a, b)
            if k > 0:
                for a, b in zip(rows[k - 1], row):
                    mb.neighbours(a, b)
    if area:
        idx = _sub_idx(0, len(pts) - 1, True)
        left_edge = _offset(pts[idx], yaw[idx], n_bwd * width + 0.5)
        right_edge = _offset(pts[idx], yaw[idx], -n_fwd * width - 0.5)
        mb.areas.append(np.concatenate([left_edge, right_edge[::-1]]))
    return _Road(pts, yaw, width, n_fwd, n_bwd, fwd, bwd)


def _lane_counts(rng: np.random.Generator, min_lanes: int = 1) -> tuple[int, int]:
    p = np.array([0.3, 0.45, 0.25])[min_lanes - 1 :]
    choices = np.arange(min_lanes, 4)
    return int(rng.choice(choices, p=p / p.sum())), int(rng.choice(choices, p=p / p.sum()))


def _map_straight(mb: _MapBuilder, rng: np.random.Generator, min_lanes: int) -> None:
    length = float(rng.uniform(320, 440))
    kap = float(rng.uniform(-1, 1)) / 1500.0
    pts, yaw = _integrate(np.array([-length / 2, 0.0]), 0.0, [(length, kap, kap)])
    n_fwd, n_bwd = _lane_counts(rng, min_lanes)
    road = _add_road(mb, pts, yaw, n_fwd, n_bwd, float(rng.uniform(*LANE_WIDTH_M)), _road_cuts(rng, len(pts) - 1))
    _maybe_crosswalk(mb, rng, road)


def _map_curved(mb: _MapBuilder, rng: np.random.Generator, min_lanes: int) -> None:
    pieces = [(float(rng.uniform(110, 170)), 0.0, 0.0)]
    sign = rng.choice([-1.0, 1.0])
    for _c in range(int(rng.integers(1, 3))):
        radius = float(rng.uniform(30, 90))
        angle = math.radians(float(rng.uniform(55, 120)))
        trans = float(rng.uniform(12, 25))
        arc = max(radius * angle - trans, 10.0)
        k = sign / radius
        pieces += [(trans, 0.0, k), (arc, k, k), (trans, k, 0.0), (float(rng.uniform(50, 110)), 0.0, 0.0)]
        sign = -sign if rng.random() < 0.7 else sign
    pts, yaw = _integrate(np.array([0.0, 0.0]), 0.0, pieces)
    n_fwd, n_bwd = _lane_counts(rng, min_lanes)
    road = _add_road(
        mb, pts, yaw, n_fwd, n_bwd, float(rng.uniform(*LANE_WIDTH_M)), _road_cuts(rng, len(pts) - 1, max_piece=44)
    )
    _maybe_crosswalk(mb, rng, road)


def _maybe_crosswalk(mb: _MapBuilder, rng: np.random.Generator, road: _Road) -> None:
    """A mid-block crosswalk across a road (display only) with probability 0.5."""
    if rng.random() < 0.5:
        i = int(rng.integers(len(road.pts) // 4, 3 * len(road.pts) // 4))
        j = min(i + 3, len(road.pts) - 1)
        lo, hi = -road.n_fwd * road.width, road.n_bwd * road.width
        e1 = np.stack([_offset(road.pts[i], road.yaw[i], lo), _offset(road.pts[i], road.yaw[i], hi)])
        e2 = np.stack([_offset(road.pts[j], road.yaw[j], lo), _offset(road.pts[j], road.yaw[j], hi)])
        mb.crosswalks.append((e1, e2))


def _map_dead_end(mb: _MapBuilder, rng: np.random.Generator, min_lanes: int) -> None:
    length = float(rng.uniform(230, 320))
    kap = float(rng.uniform(-1, 1)) / 400.0
    pts, yaw = _integrate(np.array([-length, 0.0]), 0.0, [(length, kap, kap)])
    n_fwd, n_bwd = _lane_counts(rng, min_lanes)
    road = _add_road(mb, pts, yaw, n_fwd, n_bwd, float(rng.uniform(*LANE_WIDTH_M)), _road_cuts(rng, len(pts) - 1))
    _maybe_crosswalk(mb, rng, road)


def _map_merge(mb: _MapBuilder, rng: np.random.Generator, min_lanes: int) -> None:
    """A road whose on-ramp runs parallel (acceleration lane), then tapers into the rightmost lane."""
    length = int(rng.uniform(380, 460))
    kap = float(rng.uniform(-1, 1)) / 2000.0
    pts, yaw = _integrate(np.array([-length * 0.6, 0.0]), 0.0, [(length, kap, kap)])
    width = float(rng.uniform(*LANE_WIDTH_M))
    n_fwd = int(rng.integers(max(1, min_lanes - 1), 3))
    n_bwd = int(rng.integers(1, 3))
    s_end = int(length * rng.uniform(0.55, 0.65))
    taper = int(rng.uniform(35, 55))
    accel = int(rng.uniform(30, 60))
    s_mid, s_start = s_end - taper, s_end - taper - accel
    cuts = _road_cuts(rng, len(pts) - 1, (s_start, s_mid, s_end))
    road = _add_road(mb, pts, yaw, n_fwd, n_bwd, width, cuts)
    main = road.fwd[n_fwd - 1]
    p_at = {c: k for k, c in enumerate(cuts)}
    k_start, k_mid, k_end = p_at[s_start], p_at[s_mid], p_at[s_end]
    # Acceleration lane: parallel to the rightmost lane, neighbour of it, split like it.
    acc_ids = []
    for p in range(k_start, k_mid):
        i0, i1 = cuts[p], cuts[p + 1]
        idx = _sub_idx(i0, i1, False)
        lb = _offset(pts[idx], yaw[idx], -n_fwd * width)
        rb = _offset(pts[idx], yaw[idx], -(n_fwd + 1) * width)
        lid = mb.lane(lb, rb, rmark="SOLID_WHITE")
        mb.neighbours(main[p], lid)
        acc_ids.append(lid)
    # Taper: the lane slides into the rightmost lane (no neighbour link: not parallel).
    taper_ids = []
    for p in range(k_mid, k_end):
        i0, i1 = cuts[p], cuts[p + 1]
        idx = np.unique(np.concatenate([np.arange(i0, i1, 3), [i1]]))
        u = (idx - s_mid) / float(s_end - s_mid)
        shift = _smootherstep(u) * width
        lb = _offset(pts[idx], yaw[idx], -n_fwd * width + shift)
        rb = _offset(pts[idx], yaw[idx], -(n_fwd + 1) * width + shift)
        taper_ids.append(mb.lane(lb, rb, rmark="SOLID_WHITE"))
    chain = acc_ids + taper_ids
    for a, b in zip(chain[:-1], chain[1:]):
        mb.link(a, b)
    mb.link(chain[-1], main[k_end])
    # The ramp: a curve from off to the right into the acceleration lane.
    p1 = _offset(pts[s_start], yaw[s_start], -(n_fwd + 0.5) * width)
    back = float(rng.uniform(90, 130))
    side = float(rng.uniform(22, 45))
    y0 = float(yaw[s_start])
    p0 = p1 - back * np.array([math.cos(y0), math.sin(y0)]) + side * np.array([math.sin(y0), -math.cos(y0)])
    ramp = _resample(_hermite(p0, y0 + math.atan2(side, back) * 0.9, p1, y0, n=200), 1.0)
    ryaw = _headings(ramp)
    ramp_road = _add_road(
        mb, _offset(ramp, ryaw, 0.5 * width), ryaw, 1, 0, width, _road_cuts(rng, len(ramp) - 1), area=False
    )
    mb.link(ramp_road.fwd[0][-1], chain[0])
    idx = _sub_idx(0, len(ramp) - 1, True)
    mb.areas.append(
        np.concatenate(
            [_offset(ramp[idx], ryaw[idx], 0.5 * width + 0.5), _offset(ramp[idx], ryaw[idx], -0.5 * width - 0.5)[::-1]]
        )
    )
    idx = np.arange(s_start, s_end + 1, 5)
    mb.areas.append(
        np.concatenate(
            [_offset(pts[idx], yaw[idx], -n_fwd * width), _offset(pts[idx], yaw[idx], -(n_fwd + 1) * width - 0.5)[::-1]]
        )
    )


def _map_intersection(mb: _MapBuilder, rng: np.random.Generator, n_arms: int, min_lanes: int) -> None:
    """A 4-way or T intersection: arm roads start at radius r, connectors join them (is_intersection)."""
    width = float(rng.uniform(*LANE_WIDTH_M))
    if n_arms == 4:
        angles = np.array([0.0, 0.5, 1.0, 1.5]) * np.pi + rng.uniform(-0.2, 0.2, 4)
    else:
        side = rng.choice([0.5, 1.5])
        angles = np.array([0.0, side, 1.0]) * np.pi + rng.uniform(-0.15, 0.15, 3)
        angles[2] = angles[0] + np.pi + rng.uniform(-0.08, 0.08)
    # Lane counts: opposite arms carry the same streams (arm i outgoing = opposite arm incoming).
    a_out, a_in = _lane_counts(rng, min_lanes)
    c_out, c_in = _lane_counts(rng, min_lanes)
    if n_arms == 4:
        counts = [(a_out, a_in), (c_out, c_in), (a_in, a_out), (c_in, c_out)]
    else:
        counts = [(a_out, a_in), (min(c_out, 2), min(c_in, 2)), (a_in, a_out)]
    max_w = max(o + i for o, i in counts) * width
    radius = max_w / 2.0 / math.sin(math.radians(70)) + float(rng.uniform(4.0, 7.0))
    arms: list[_Road] = []
    for ang, (n_out, n_in) in zip(angles, counts):
        length = float(rng.uniform(150, 210))
        start = radius * np.array([math.cos(ang), math.sin(ang)])
        kap = float(rng.uniform(-1, 1)) / 800.0
        bend = float(rng.uniform(40, 80))
        pts, yaw = _integrate(start, float(ang), [(bend, 0.0, 0.0), (length - bend, kap, kap)])
        arms.append(_add_road(mb, pts, yaw, n_out, n_in, width, _road_cuts(rng, len(pts) - 1)))
        if rng.random() < 0.6:
            lo, hi = -n_out * width, n_in * width
            e1 = np.stack([_offset(pts[1], yaw[1], lo), _offset(pts[1], yaw[1], hi)])
            e2 = np.stack([_offset(pts[4], yaw[4], lo), _offset(pts[4], yaw[4], hi)])
            mb.crosswalks.append((e1, e2))
    for i, arm_in in enumerate(arms):
        heading_in = angles[i] + np.pi
        for j, arm_out in enumerate(arms):
            if i == j:
                continue
            turn = float(_wrap(angles[j] - heading_in))
            n_in, n_out = arm_in.n_bwd, arm_out.n_fwd
            if abs(turn) < math.radians(40):
                pairs = [(k, min(k, n_out - 1)) for k in range(n_in)]
            elif turn > 0:
                pairs = [(0, 0)]
            else:
                pairs = [(n_in - 1, n_out - 1)]
            for k, m in pairs:
                _connector(mb, arm_in, k, arm_out, m, width)
    corner_pts = []
    for arm in arms:
        corner_pts.append(_offset(arm.pts[0], arm.yaw[0], -arm.n_fwd * width - 0.5))
        corner_pts.append(_offset(arm.pts[0], arm.yaw[0], arm.n_bwd * width + 0.5))
    corners = np.array(corner_pts)
    order = np.argsort(np.arctan2(corners[:, 1], corners[:, 0]))
    mb.areas.append(corners[order])


def _connector(mb: _MapBuilder, arm_in: _Road, k: int, arm_out: _Road, m: int, width: float) -> None:
    """Intersection lane from incoming lane k of ``arm_in`` to outgoing lane m of ``arm_out``."""
    p0 = _offset(arm_in.pts[0], arm_in.yaw[0], (k + 0.5) * width)
    y0 = float(arm_in.yaw[0] + np.pi)
    p1 = _offset(arm_out.pts[0], arm_out.yaw[0], -(m + 0.5) * width)
    y1 = float(arm_out.yaw[0])
    centre = _hermite(p0, y0, p1, y1, n=16)
    yaw = _headings(centre)
    yaw[0], yaw[-1] = y0, y1
    lid = mb.lane(
        _offset(centre, yaw, 0.5 * width), _offset(centre, yaw, -0.5 * width), inter=True, lmark="NONE", rmark="NONE"
    )
    mb.link(arm_in.bwd[k][-1], lid)
    mb.link(lid, arm_out.fwd[m][0])


def _generate_map(rng: np.random.Generator, kind: str, min_lanes: int = 1) -> MapData:
    mb = _MapBuilder(rng)
    if kind == "straight":
        _map_straight(mb, rng, min_lanes)
    elif kind == "curved":
        _map_curved(mb, rng, min_lanes)
    elif kind == "four_way":
        _map_intersection(mb, rng, 4, min_lanes)
    elif kind == "t_junction":
        _map_intersection(mb, rng, 3, min_lanes)
    elif kind == "merge":
        _map_merge(mb, rng, min_lanes)
    elif kind == "dead_end":
        _map_dead_end(mb, rng, min_lanes)
    else:
        raise SynthError(f"unknown map kind {kind!r}; choose one of {', '.join(MAP_KINDS)}")
    return mb.build()


def generate_map(rng: np.random.Generator, kind: str | None = None) -> MapData:
    """A procedural road map of ``kind`` (one of :data:`MAP_KINDS`; random if None).

    Lanes are 20–57 m pieces (shorter on curves, so that outer lanes stay under 60 m) linked
    by successors, with boundaries one lane width apart (3.3–3.8 m), neighbour links between parallel
    same-direction lanes, both travel directions,
    1–3 lanes per direction, intersections with left/right/straight connector lanes
    (is_intersection), drivable-area polygons and a few crosswalks. The whole map is rotated
    by a random angle about the origin.
    """
    if kind is None:
        kind = str(rng.choice(MAP_KINDS))
    return _generate_map(rng, kind)
