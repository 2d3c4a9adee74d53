"""Synthetic traffic world: procedural road maps and a traffic simulator that runs on any lane graph.

Why: PiH is trained on this CPU, so it needs a large, diverse and cheap data set whose focal
behaviours are known. Maps and traffic are separate: :func:`generate_map` builds a lane graph
(straight and curved roads, 4-way and T intersections, merges, dead ends) and
:func:`simulate_scene` populates ANY :class:`~pih.scene.LaneGraph` with traffic, so the same
simulator also runs on real Argoverse 2 maps.

The simulator (all agents vectorised, 10 Hz): every agent follows a dense reference path
(a chain of lane centrelines, optionally blended into a neighbour lane for a lane change, or
leaving the lanes for a free move: U-turn, pull-off into an unmapped lot, driving on past the
end of the mapped road). Longitudinal control is IDM against the leader on the same lanes and
against virtual stop lines (split-phase traffic lights, stop signs, random stops); lateral
control is pure pursuit on a unicycle model with bounded acceleration, jerk and yaw rate.
Observation noise is added to the written tracks only.

Each scene is simulated for :data:`SIM_STEPS` steps and the 110-step window is chosen
afterwards so that the focal behaviour starts in the future part; the label is then checked
on the focal's noise-free trajectory (and the plan redrawn when it does not hold).

Determinism: scene ``i`` of seed ``s`` uses only ``numpy.random.default_rng([s, i])``.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from pih.data.av2 import MapData, cut_windows, find_scenario_dirs, read_map, read_scenario, read_sensor_log, write_scenario
from pih.errors import PiHError
from pih.scene import CATEGORY_FOCAL, CATEGORY_SCORED, AgentTracks, LaneGraph, MapAreas, Scene

# ------------------------------------------------------------------------------------ constants

DT_S = 0.1
NUM_STEPS = 110
NUM_OBSERVED = 50
#: Steps simulated per scene: the written window of NUM_STEPS is chosen inside them.
SIM_STEPS = 160
WINDOW_SLACK = SIM_STEPS - NUM_STEPS
LANE_WIDTH_M = (3.3, 3.8)

BEHAVIOURS: tuple[str, ...] = (
    "lane_keep", "left_turn", "right_turn", "lane_change", "stop", "merge", "curved_road",
    "u_turn", "no_successor", "pull_off",
)
MAP_KINDS: tuple[str, ...] = ("straight", "curved", "four_way", "t_junction", "merge", "dead_end")
FREE_MOVES = ("u_turn", "no_successor", "pull_off")
#: Focal behaviour mix when none is asked for (fractions sum to 1).
DEFAULT_MIX: dict[str, float] = {
    "lane_keep": 0.13, "left_turn": 0.12, "right_turn": 0.11, "lane_change": 0.12, "stop": 0.12,
    "merge": 0.07, "curved_road": 0.08, "u_turn": 0.08, "no_successor": 0.08, "pull_off": 0.09,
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
    "lane_keep": (50, 80), "left_turn": (48, 58), "right_turn": (48, 58), "lane_change": (50, 60),
    "stop": (63, 80), "merge": (56, 72), "curved_road": (48, 56), "u_turn": (45, 50),
    "no_successor": (52, 64), "pull_off": (50, 58),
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


# ------------------------------------------------------------------------------------- geometry


def _wrap(a):
    """Angle(s) wrapped to (-pi, pi]."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _smootherstep(u: np.ndarray) -> np.ndarray:
    """Minimum-jerk blend 0→1 on u in [0, 1] (zero slope and curvature at both ends)."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (u * (6 * u - 15) + 10)


def _cum_length(pts: np.ndarray) -> np.ndarray:
    """[K] arc length at each vertex of a [K, 2] polyline."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=-1))])


def _resample(pts: np.ndarray, ds: float) -> np.ndarray:
    """[K, 2] polyline resampled every ``ds`` metres (last point kept)."""
    s = _cum_length(pts)
    n = max(int(math.ceil(s[-1] / ds)), 1)
    grid = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(grid, s, pts[:, 0]), np.interp(grid, s, pts[:, 1])], -1)


def _headings(pts: np.ndarray) -> np.ndarray:
    """[K] tangent direction of a [K, 2] polyline (central differences)."""
    d = np.gradient(pts, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def _integrate(start: np.ndarray, yaw0: float, pieces: list[tuple[float, float, float]],
               ds: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Reference line from (length_m, curvature_start, curvature_end) pieces (clothoid ramps).

    Returns points [K, 2] every ``ds`` metres and their headings [K].
    """
    kap = [np.zeros(1)]
    for length, k0, k1 in pieces:
        n = max(int(round(length / ds)), 1)
        kap.append(np.linspace(k0, k1, n + 1)[1:])
    kappa = np.concatenate(kap)
    yaw = yaw0 + np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    mid = yaw[:-1] + 0.5 * np.diff(yaw)
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(np.stack([np.cos(mid), np.sin(mid)], -1) * ds, 0)])
    return xy + start, yaw


def _offset(pts: np.ndarray, yaw: np.ndarray, d) -> np.ndarray:
    """Points moved ``d`` metres (scalar or [K]) to the left of heading ``yaw``."""
    d = np.asarray(d, dtype=np.float64)
    return pts + d[..., None] * np.stack([-np.sin(yaw), np.cos(yaw)], -1)


def _hermite(p0, yaw0, p1, yaw1, n: int = 64) -> np.ndarray:
    """[n, 2] cubic curve from p0 heading yaw0 to p1 heading yaw1, tangents sized for a near-circular arc."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = float(np.linalg.norm(p1 - p0))
    theta = abs(float(_wrap(yaw1 - yaw0)))
    if theta < 1e-3:
        ctrl = d / 3.0
    else:
        radius = d / (2.0 * math.sin(min(theta, math.pi - 1e-3) / 2.0))
        ctrl = 4.0 / 3.0 * math.tan(theta / 4.0) * radius
    c0 = p0 + ctrl * np.array([math.cos(yaw0), math.sin(yaw0)])
    c1 = p1 - ctrl * np.array([math.cos(yaw1), math.sin(yaw1)])
    u = np.linspace(0.0, 1.0, n)[:, None]
    return ((1 - u) ** 3) * p0 + 3 * ((1 - u) ** 2) * u * c0 + 3 * (1 - u) * u * u * c1 + (u ** 3) * p1


def _point_lane_distance(points: np.ndarray, centerlines: np.ndarray) -> np.ndarray:
    """[Q] distance from each of ``points`` [Q, 2] to the nearest centreline segment of [N, C, 2]."""
    if len(centerlines) == 0:
        return np.full(len(points), np.inf)
    a = centerlines[:, :-1].reshape(-1, 2)
    ab = centerlines[:, 1:].reshape(-1, 2) - a
    p = points[:, None, :]
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(a + t[..., None] * ab - p, axis=-1).min(-1)


# ------------------------------------------------------------------------------- map generation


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

    def lane(self, left: np.ndarray, right: np.ndarray, inter: bool = False,
             lmark: str = "DASHED_WHITE", rmark: str = "DASHED_WHITE") -> int:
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
            self.ids, [tf(b) for b in self.left], [tf(b) for b in self.right], self.inter,
            ["VEHICLE"] * len(self.ids), [self.succ[i] for i in self.ids], [self.pred[i] for i in self.ids],
            [self.ln.get(i) for i in self.ids], [self.rn.get(i) for i in self.ids], self.lmark, self.rmark,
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


def _add_road(mb: _MapBuilder, pts: np.ndarray, yaw: np.ndarray, n_fwd: int, n_bwd: int, width: float,
              cuts: list[int], area: bool = True) -> _Road:
    """Lanes of a road along a 1 m reference (``pts`` [K, 2], ``yaw`` [K]): n_fwd lanes to its
    right travelling along it, n_bwd lanes to its left travelling against it."""
    kappa = np.abs(np.gradient(np.unwrap(yaw)))
    fwd: list[list[int]] = []
    bwd: list[list[int]] = []
    for k in range(n_fwd):
        row = []
        for i0, i1 in zip(cuts[:-1], cuts[1:]):
            idx = _sub_idx(i0, i1, bool(kappa[i0:i1 + 1].max() > 1e-3))
            lb = _offset(pts[idx], yaw[idx], -k * width)
            rb = _offset(pts[idx], yaw[idx], -(k + 1) * width)
            row.append(mb.lane(lb, rb, lmark="DOUBLE_SOLID_YELLOW" if k == 0 and n_bwd else "DASHED_WHITE",
                               rmark="SOLID_WHITE" if k == n_fwd - 1 else "DASHED_WHITE"))
        fwd.append(row)
    for k in range(n_bwd):
        row = []
        for i0, i1 in reversed(list(zip(cuts[:-1], cuts[1:]))):
            idx = _sub_idx(i0, i1, bool(kappa[i0:i1 + 1].max() > 1e-3))[::-1]
            lb = _offset(pts[idx], yaw[idx], k * width)
            rb = _offset(pts[idx], yaw[idx], (k + 1) * width)
            row.append(mb.lane(lb, rb, lmark="DOUBLE_SOLID_YELLOW" if k == 0 and n_fwd else "DASHED_WHITE",
                               rmark="SOLID_WHITE" if k == n_bwd - 1 else "DASHED_WHITE"))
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
    p = np.array([0.3, 0.45, 0.25])[min_lanes - 1:]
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
    for c in range(int(rng.integers(1, 3))):
        radius = float(rng.uniform(30, 90))
        angle = math.radians(float(rng.uniform(55, 120)))
        trans = float(rng.uniform(12, 25))
        arc = max(radius * angle - trans, 10.0)
        k = sign / radius
        pieces += [(trans, 0.0, k), (arc, k, k), (trans, k, 0.0), (float(rng.uniform(50, 110)), 0.0, 0.0)]
        sign = -sign if rng.random() < 0.7 else sign
    pts, yaw = _integrate(np.array([0.0, 0.0]), 0.0, pieces)
    n_fwd, n_bwd = _lane_counts(rng, min_lanes)
    road = _add_road(mb, pts, yaw, n_fwd, n_bwd, float(rng.uniform(*LANE_WIDTH_M)),
                     _road_cuts(rng, len(pts) - 1, max_piece=44))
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
    ramp_road = _add_road(mb, _offset(ramp, ryaw, 0.5 * width), ryaw, 1, 0, width,
                          _road_cuts(rng, len(ramp) - 1), area=False)
    mb.link(ramp_road.fwd[0][-1], chain[0])
    idx = _sub_idx(0, len(ramp) - 1, True)
    mb.areas.append(np.concatenate([_offset(ramp[idx], ryaw[idx], 0.5 * width + 0.5),
                                    _offset(ramp[idx], ryaw[idx], -0.5 * width - 0.5)[::-1]]))
    idx = np.arange(s_start, s_end + 1, 5)
    mb.areas.append(np.concatenate([_offset(pts[idx], yaw[idx], -n_fwd * width),
                                    _offset(pts[idx], yaw[idx], -(n_fwd + 1) * width - 0.5)[::-1]]))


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
    corners = []
    for arm in arms:
        corners.append(_offset(arm.pts[0], arm.yaw[0], -arm.n_fwd * width - 0.5))
        corners.append(_offset(arm.pts[0], arm.yaw[0], arm.n_bwd * width + 0.5))
    corners = np.array(corners)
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
    lid = mb.lane(_offset(centre, yaw, 0.5 * width), _offset(centre, yaw, -0.5 * width), inter=True,
                  lmark="NONE", rmark="NONE")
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
    by successors, with boundaries one lane width apart (3.3–3.8 m), neighbour links between parallel same-direction lanes, both travel directions,
    1–3 lanes per direction, intersections with left/right/straight connector lanes
    (is_intersection), drivable-area polygons and a few crosswalks. The whole map is rotated
    by a random angle about the origin.
    """
    if kind is None:
        kind = str(rng.choice(MAP_KINDS))
    return _generate_map(rng, kind)


# -------------------------------------------------------------------------- lane graph analysis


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


def _route_forward(rng: np.random.Generator, info: _MapInfo, start: int, length_m: float, mode: str = "random",
                   seen: set[int] | None = None) -> list[int]:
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


# ---------------------------------------------------------------------------------------- paths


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

    def cut(self, s_max: float) -> "_Raw":
        keep = self.s < s_max
        return _Raw(self.pts[keep], self.lane[keep], self.slane[keep])

    def after(self, s_min: float) -> "_Raw":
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
    def join(*parts: "_Raw") -> "_Raw":
        parts = [p for p in parts if len(p.pts)]
        return _Raw(np.concatenate([p.pts for p in parts]), np.concatenate([p.lane for p in parts]),
                    np.concatenate([p.slane for p in parts]))

    @staticmethod
    def free(pts: np.ndarray) -> "_Raw":
        return _Raw(np.asarray(pts, dtype=np.float64), np.full(len(pts), -1, dtype=np.int64), np.zeros(len(pts)))


def _raw_route(info: _MapInfo, route: list[int]) -> _Raw:
    """The centrelines of ``route`` chained into one raw path."""
    pts, lane, slane = [], [], []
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


# ------------------------------------------------------------------------------------- planning


class _Retry(Exception):
    """A drawn plan did not realise its behaviour; the caller draws another."""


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


def _speed_schedule(rng: np.random.Generator, base: float, changes: int, lo: float = 3.0, hi: float = 22.0,
                    pulses: int = 0) -> np.ndarray:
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


def _vehicle(rng: np.random.Generator, raw: _Raw, s_init: float, v_des: float, changes: int = 1,
             pulses: int = 0, bus: bool = False) -> _Agent:
    size = (12.0, 2.6) if bus else (float(rng.uniform(4.2, 5.2)), float(rng.uniform(1.8, 2.05)))
    return _Agent(
        object_type="bus" if bus else "vehicle", raw=raw, s_init=s_init, v_init=v_des * float(rng.uniform(0.75, 1.0)),
        vdes_t=_speed_schedule(rng, v_des, changes, pulses=pulses), size_m=size,
        a_max=float(rng.uniform(1.2, 2.6)), b_comf=float(rng.uniform(1.6, 3.0)),
        headway_s=float(rng.uniform(0.9, 1.8)), gap_m=float(rng.uniform(2.0, 3.5)), a_lat=float(rng.uniform(1.8, 3.0)),
    )


@dataclass
class _Plan:
    """The focal's staged behaviour: its path, where the key event happens and when."""

    behaviour: str
    focal: _Agent
    lane_raw: _Raw          # the focal's lane route before any manoeuvre (leaders/followers use it)
    s_event: float          # arc length of the key event on the focal path (stops: < 0, timed by speed)
    entry_heading: float | None
    cause: str = ""
    side: str = ""
    leader_stop_s: float | None = None
    parked_s: float | None = None
    v_focal: float = 10.0
    #: For manoeuvres started at a fixed step (lane change, U-turn, pull-off, yield stop):
    #: trigger(s_now, v_now) -> (new focal path, extra stops, keep old stops) or None (cannot).
    trigger: object = None
    trigger_step: int | None = None
    window_start: int | None = None


def _needed_length(v_max: float) -> float:
    return v_max * SIM_STEPS * DT_S + 40.0


def _anchor_candidates(info: _MapInfo, behaviour: str) -> np.ndarray:
    """Lanes around which ``behaviour`` can be staged (see :func:`_plan_focal`)."""
    n = info.lanes.num_lanes
    ok = info.drivable.copy()
    plain = ok & ~info.inter
    if behaviour in ("left_turn", "right_turn"):
        sign = 1 if behaviour == "left_turn" else -1
        ok &= info.inter & (sign * info.turn > math.radians(45))
    elif behaviour == "lane_change":
        ok = plain & ((info.ln >= 0) | (info.rn >= 0)) & (info.length > 8)
    elif behaviour == "merge":
        ok = np.zeros(n, dtype=bool)
        for i in np.flatnonzero(plain):
            sib = info.siblings[i]
            if sib and info.wiggle[i] > max(info.wiggle[j] for j in sib) + 0.03:
                ok[i] = True
    elif behaviour == "no_successor":
        ok = plain & np.array([len(s) == 0 for s in info.succ]) & (info.length > 5)
    elif behaviour == "pull_off":
        ok = plain & (info.rn < 0) & (info.length > 8)
    elif behaviour in ("lane_keep", "curved_road", "u_turn", "stop"):
        ok = plain & (info.length > 5)
    return np.flatnonzero(ok)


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


def _plan_focal(rng: np.random.Generator, info: _MapInfo, behaviour: str) -> _Plan:
    """Draw a route and manoeuvre for the focal that stages ``behaviour`` around sim step ~20+t."""
    cands = _anchor_candidates(info, behaviour)
    if len(cands) == 0:
        raise SynthError(f"behaviour {behaviour!r} cannot be staged on this map: no lane suits it")
    anchor = int(cands[int(rng.integers(len(cands)))])
    speed_range = {
        "lane_keep": (8, 16), "left_turn": (8, 13), "right_turn": (8, 13), "lane_change": (9, 16),
        "stop": (7, 14), "merge": (9, 15), "curved_road": (9, 16), "u_turn": (6, 10),
        "no_successor": (7, 13), "pull_off": (7, 12),
    }[behaviour]
    v_f = float(rng.uniform(*speed_range))
    t_nominal_s = (WINDOW_SLACK / 2 + np.mean(EVENT_STEP_RANGE[behaviour])) * DT_S
    lead_in = v_f * t_nominal_s + 40.0
    mode = "random" if behaviour in ("left_turn", "right_turn") else "straight"
    back = _route_backward(rng, info, anchor, lead_in)
    fwd_len = _needed_length(v_f) if behaviour != "no_successor" else 0.0
    if behaviour == "no_successor":
        route = back + [anchor]
    else:
        route = back + _route_forward(rng, info, anchor, fwd_len, mode, seen=set(back))
    lane_raw = _raw_route(info, route)
    plan = _Plan(behaviour=behaviour, focal=None, lane_raw=lane_raw, s_event=0.0, entry_heading=None)  # type: ignore[arg-type]
    trigger = None
    s_anchor = float(sum(info.length[l] for l in back))
    a_len = float(info.length[anchor])
    raw = lane_raw
    cause, side = "", ""
    leader_stop = parked = None
    entry_heading = None
    entries = [k for k, l in enumerate(route[:-1]) if info.entry[l] and info.inter[route[k + 1]]]
    if entries:
        entry_heading = float(info.h_end[route[entries[0]]])

    if behaviour in ("left_turn", "right_turn", "lane_keep"):
        s_event = s_anchor + (0.0 if behaviour != "lane_keep" else float(rng.uniform(0, a_len)))
    elif behaviour == "merge":
        s_event = s_anchor + a_len
    elif behaviour == "no_successor":
        s_event = s_anchor + a_len
        end_p, end_yaw = info.point_at(anchor, a_len)
        if rng.random() < 0.35:
            ext_pts, _ = _integrate(end_p, end_yaw, [(250.0, 0.0, 0.0)], ds=2.0)
        else:
            k = float(rng.choice([-1, 1]) * rng.uniform(1 / 120, 1 / 45))
            ext_pts, _ = _integrate(end_p, end_yaw, [(float(rng.uniform(5, 20)), 0.0, 0.0), (20.0, 0.0, k),
                                                       (float(rng.uniform(15, 40)), k, k), (20.0, k, 0.0),
                                                       (220.0, 0.0, 0.0)], ds=2.0)
        raw = _Raw.join(lane_raw, _Raw.free(ext_pts[1:]))
    elif behaviour == "curved_road":
        pts = _finalize(lane_raw, int(lane_raw.s[-1]) + 1)[0]
        h = np.unwrap(_headings(pts))
        ix = np.arange(len(h))
        ahead = np.abs(h[np.minimum(ix + 80, len(h) - 1)] - h)
        bend = np.abs(h[np.minimum(ix + 5, len(h) - 1)] - h[np.maximum(ix - 5, 0)]) > 10.0 / 150.0
        ok = np.flatnonzero((ahead > math.radians(32)) & bend & (ix > 60))
        ok = ok[~info.inter[np.clip(lane_raw.at(ok.astype(float))[1], 0, None)]] if len(ok) else ok
        if len(ok) == 0:
            raise _Retry("no curve ahead on this route")
        s_event = float(ok[0])
    elif behaviour == "lane_change":
        s_event = s_anchor + float(rng.uniform(0, 0.4)) * a_len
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
    elif behaviour == "u_turn":
        s_event = s_anchor + float(rng.uniform(0.2, 0.8)) * a_len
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
    elif behaviour == "pull_off":
        s_event = s_anchor + float(rng.uniform(0.1, 0.9)) * a_len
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
            return (_Raw.join(lane_raw.cut(s_p), _Raw.free(curve), _Raw.free(lot)),
                    [(s_lot, 0, SIM_STEPS + 1, 10 ** 6)], False)
    elif behaviour == "stop":
        causes = ["yield", "leader", "parked"] + (["light", "light", "sign"] if entries else [])
        cause = str(causes[int(rng.integers(len(causes)))])
        if cause in ("light", "sign"):
            k = entries[0]
            s_event = float(sum(info.length[l] for l in route[:k + 1])) - 3.0
        else:
            s_event = s_anchor + float(rng.uniform(0, a_len))
        if cause == "yield":
            wait = int(rng.integers(15, 60)) if rng.random() < 0.7 else 10 ** 6
            decel = float(rng.uniform(1.5, 3.0))

            def trigger(s_now: float, v_now: float) -> tuple[_Raw, list, bool] | None:
                s_stop = s_now + v_now * v_now / (2 * decel) + 3.5
                return lane_raw, [(s_stop, 0, SIM_STEPS + 1, wait)], True
        if cause == "leader":
            leader_stop = s_event + float(rng.uniform(8, 14))
        elif cause == "parked":
            parked = s_event + float(rng.uniform(8, 14))
    else:
        raise SynthError(f"unknown behaviour {behaviour!r}; choose one of {', '.join(BEHAVIOURS)}")

    b_est = 2.0
    if behaviour == "stop":
        dist = v_f * t_nominal_s - v_f * v_f / (2 * b_est)
    elif behaviour in ("left_turn", "right_turn", "u_turn", "pull_off"):
        dist = v_f * t_nominal_s - 0.25 * v_f * v_f / (2 * b_est)
    else:
        dist = v_f * t_nominal_s
    s_init = max(0.0, s_event - dist)
    pulses = 1 if behaviour in ("lane_keep", "curved_road", "merge") and rng.random() < 0.5 else 0
    focal = _vehicle(rng, raw, s_init, v_f, changes=int(rng.integers(0, 3)), pulses=pulses)
    focal.role = "focal"
    focal.v_init = v_f * float(rng.uniform(0.85, 1.0))
    if behaviour == "no_successor":
        focal.vdes_t = focal.vdes_t * np.interp(np.arange(SIM_STEPS), [0, SIM_STEPS], [1.0, rng.uniform(0.6, 1.0)])
    if cause == "sign":
        focal.stops.append((s_event, 0, SIM_STEPS + 1, int(rng.integers(10, 30))))
    plan.focal, plan.s_event, plan.cause = focal, s_event, cause
    plan.leader_stop_s, plan.parked_s, plan.v_focal = leader_stop, parked, v_f
    plan.entry_heading = entry_heading
    if trigger is not None:
        # Manoeuvres start at a chosen step wherever the focal then is: the window is fixed first.
        plan.trigger = trigger
        plan.window_start = int(rng.integers(0, WINDOW_SLACK + 1))
        lo, hi = EVENT_STEP_RANGE[behaviour] if cause != "yield" else (50, 58)
        plan.trigger_step = plan.window_start + int(rng.integers(lo, hi + 1))
        focal.s_init = max(0.0, s_event - 0.92 * v_f * plan.trigger_step * DT_S)
    elif behaviour == "lane_keep":
        # Nothing to time: any window of the lane-following run will do.
        plan.window_start = int(rng.integers(0, WINDOW_SLACK + 1))
        focal.s_init = max(0.0, s_event - 0.92 * v_f * (plan.window_start + NUM_OBSERVED) * DT_S)
    return plan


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
        park.stops.append((plan.parked_s + park.size_m[0] / 2 + 0.3, 0, SIM_STEPS + 1, 10 ** 6))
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
            lead = _vehicle(rng, plan.lane_raw, s_l, v_f * slow, changes=int(rng.integers(0, 2)),
                            pulses=int(rng.integers(1, 3)))
            if plan.leader_stop_s is not None:
                lead.stops.append((plan.leader_stop_s, 0, SIM_STEPS + 1,
                                   int(rng.integers(20, 60)) if rng.random() < 0.6 else 10 ** 6))
            lead.role = "leader"
            agents.append(lead)
            occupied.append(p)
    if rng.random() < 0.5 and f.s_init > 15:
        s_b = f.s_init - float(rng.uniform(10, 25)) - 0.5 * v_f
        if s_b > 0:
            p = plan.lane_raw.at(np.array([s_b]))[0][0]
            if free_spot(p, 8.0):
                follow = _vehicle(rng, plan.lane_raw, s_b, v_f * float(rng.uniform(0.9, 1.15)),
                                  changes=int(rng.integers(0, 2)))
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
        ag = _vehicle(rng, raw, u, v_des * (0.8 if bus else 1.0), changes=int(rng.integers(0, 3)),
                      pulses=int(rng.random() < 0.25), bus=bus)
        if rng.random() < 0.22:  # a lane change somewhere ahead
            s_lc = u + float(rng.uniform(5, 90))
            _, l_at, _ = raw.at(np.array([s_lc]))
            l_at = int(l_at[0])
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
            agents.append(_Agent("cyclist", raw, u, v_des * 0.9, _speed_schedule(rng, v_des, 1, 2.0, 8.0),
                                 (1.8, 0.7), a_max=1.0, b_comf=2.0, headway_s=1.0, gap_m=2.0, a_lat=2.0,
                                 yaw_rate_max=1.2, lateral_offset_m=-1.1))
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
            agents.append(_Agent("pedestrian", _Raw.free(walk), u, v_des,
                                 _speed_schedule(rng, v_des, 1, 0.5, 2.0), (0.6, 0.6), a_max=0.6, b_comf=1.0,
                                 a_lat=1.0, yaw_rate_max=1.5, yaw_acc_max=3.0, follows_signals=False))
    return agents


# ---------------------------------------------------------------------------------- simulation


@dataclass
class _SimOut:
    """Noise-free simulated states, [A, SIM_STEPS] (positions [A, SIM_STEPS, 2])."""

    pos: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    yaw_rate: np.ndarray
    s: np.ndarray
    lane: np.ndarray
    path: np.ndarray  # [A, S, 2] reference paths
    v_cap: np.ndarray  # [A, S] curvature speed envelope along the paths, m/s


def _signal_stops(rng: np.random.Generator, info: _MapInfo, plan: _Plan, lane_at: np.ndarray) -> list[list[tuple]]:
    """Split-phase traffic lights: stop records (s, t_on, t_off, wait) at every intersection
    entry on each agent's path. One approach (heading bin) is green at a time, so lanes from
    different approaches never conflict; the focal's approach gets the timing its plan needs."""
    a, s_len = lane_at.shape
    ref = plan.entry_heading if plan.entry_heading is not None else float(rng.uniform(-np.pi, np.pi))
    prev, cur = lane_at[:, :-1], lane_at[:, 1:]
    is_entry = (prev >= 0) & (cur >= 0) & info.entry[np.maximum(prev, 0)] & info.inter[np.maximum(cur, 0)]
    rows, cols = np.nonzero(is_entry)
    per_agent: list[list[tuple]] = [[] for _ in range(a)]
    if len(rows) == 0:
        return per_agent
    bins = np.rint(_wrap(info.h_end[prev[rows, cols]] - ref) / (np.pi / 2)).astype(int) % 4
    t_nominal = int(WINDOW_SLACK / 2 + np.mean(EVENT_STEP_RANGE[plan.behaviour]))
    inf = SIM_STEPS + 1
    green: dict[int, tuple[int, int]] = {}
    if plan.behaviour == "stop" and plan.cause == "light":
        g0 = t_nominal + int(rng.integers(15, 50)) if rng.random() < 0.7 else inf
        green[0] = (g0, inf)
    else:
        g0 = 0 if rng.random() < 0.55 else int(rng.integers(0, max(t_nominal - 45, 1)))
        green[0] = (g0, inf)
    others = [x for x in rng.permutation(4).tolist() if x != 0]
    t = 0
    for x in others:
        dur = int(rng.integers(50, 100))
        if t + dur + 15 > g0:
            break
        green[x] = (t, t + dur)
        t += dur + 15
    for r, c, bn in zip(rows, cols, bins):
        s_stop = float(c + 1) - 3.0
        g = green.get(int(bn))
        if g is None:
            per_agent[r].append((s_stop, 0, inf, 10 ** 6))
            continue
        if g[0] > 0:
            per_agent[r].append((s_stop, 0, g[0], 10 ** 6))
        if g[1] < inf:
            per_agent[r].append((s_stop, g[1], inf, 10 ** 6))
    return per_agent


def _prepare_paths(info: _MapInfo, raws: list[_Raw], offsets: np.ndarray, a_lat: np.ndarray, b_comf: np.ndarray,
                   n_pts: int) -> tuple[np.ndarray, ...]:
    """Resampled reference paths of B agents and what the simulator reads from them:
    path [B, S, 2], unit tangent [B, S, 2], lane [B, S], slane [B, S], speed envelope [B, S],
    lane offsets M [B, N] (arc length on the path where each lane starts; NaN: not on it)."""
    b = len(raws)
    ds = 1.0
    path = np.empty((b, n_pts, 2))
    lane_at = np.empty((b, n_pts), dtype=np.int64)
    slane_at = np.empty((b, n_pts))
    for i, raw in enumerate(raws):
        path[i], lane_at[i], slane_at[i] = _finalize(raw, n_pts, ds)
    tang = np.gradient(path, axis=1)
    tang /= np.maximum(np.linalg.norm(tang, axis=-1, keepdims=True), 1e-9)
    if np.any(offsets != 0):
        path = path + offsets[:, None, None] * np.stack([-tang[..., 1], tang[..., 0]], -1)
    # Speed envelope from path curvature: v <= sqrt(a_lat / kappa), reached with comfortable braking.
    yaw_path = np.unwrap(np.arctan2(tang[..., 1], tang[..., 0]), axis=1)
    kappa = np.abs(np.gradient(yaw_path, axis=1)) / ds
    c = np.cumsum(np.pad(kappa, ((0, 0), (3, 3)), mode="edge"), axis=1)
    kappa = (c[:, 6:] - c[:, :-6]) / 6.0
    kappa = np.pad(kappa, ((0, 0), (0, n_pts - kappa.shape[1])), mode="edge")
    vc2 = np.minimum(a_lat[:, None] / np.maximum(kappa, 1e-4), 40.0 ** 2)
    s_grid = np.arange(n_pts) * ds
    env = np.minimum.accumulate((vc2 + 2 * b_comf[:, None] * s_grid)[:, ::-1], axis=1)[:, ::-1]
    v_cap = np.sqrt(np.maximum(env - 2 * b_comf[:, None] * s_grid, 0.0))
    # One extra all-NaN column, read for "no lane" (index -1).
    M = np.full((b, info.lanes.num_lanes + 1), np.nan)
    cover = np.zeros((b, info.lanes.num_lanes + 1))  # within-lane arc length where the path joins the lane
    for i in range(b):
        on = lane_at[i] >= 0
        if not on.any():
            continue
        ls, first = np.unique(lane_at[i][on], return_index=True)
        k = np.flatnonzero(on)[first]
        M[i, ls] = k * ds - slane_at[i, k]
        cover[i, ls] = np.where(k > 0, slane_at[i, k] - 1.0, 0.0)
        for l in ls:
            for q in info.siblings[l]:
                if np.isnan(M[i, q]):
                    M[i, q] = M[i, l] + info.length[l] - info.length[q]
    return path, tang, lane_at, slane_at, v_cap, M, cover


def _simulate(rng: np.random.Generator, info: _MapInfo, plan: _Plan, agents: list[_Agent]) -> _SimOut:
    """Run all agents for SIM_STEPS steps of DT_S (vectorised over agents). A triggered focal
    manoeuvre replaces the focal's path at ``plan.trigger_step``."""
    a = len(agents)
    v_cap_all = max(float(ag.vdes_t.max()) for ag in agents)
    n_pts = int(max(ag.s_init for ag in agents) + _needed_length(v_cap_all) + 30)
    offsets = np.array([ag.lateral_offset_m for ag in agents])
    a_lat = np.array([ag.a_lat for ag in agents])
    b_comf = np.array([ag.b_comf for ag in agents])
    path, tang, lane_at, slane_at, v_cap, M, cover = _prepare_paths(info, [ag.raw for ag in agents], offsets, a_lat,
                                                             b_comf, n_pts)
    # Stops: the agents' own, plus traffic lights for those that obey them.
    sig = _signal_stops(rng, info, plan, lane_at)
    stops = [list(ag.stops) + (sig[i] if ag.follows_signals else []) for i, ag in enumerate(agents)]
    k_max = max(1, max(len(x) for x in stops)) + (2 if plan.trigger is not None else 0)
    stop_s = np.full((a, k_max), 1e9)
    stop_on = np.full((a, k_max), SIM_STEPS + 1)
    stop_off = np.full((a, k_max), SIM_STEPS + 1)
    stop_wait = np.full((a, k_max), 10 ** 6)
    for i, row in enumerate(stops):
        for k, (s_k, on_k, off_k, w_k) in enumerate(row):
            stop_s[i, k], stop_on[i, k], stop_off[i, k], stop_wait[i, k] = s_k, on_k, off_k, w_k

    half = np.array([ag.size_m[0] / 2 for ag in agents])
    a_max = np.array([ag.a_max for ag in agents])
    headway = np.array([ag.headway_s for ag in agents])
    gap0 = np.array([ag.gap_m for ag in agents])
    w_max = np.array([ag.yaw_rate_max for ag in agents])
    wa_max = np.array([ag.yaw_acc_max for ag in agents]) * DT_S
    sq_ab = 2.0 * np.sqrt(a_max * b_comf)
    vdes = np.stack([ag.vdes_t for ag in agents])
    jerk = 8.0 * DT_S

    s = np.array([ag.s_init for ag in agents])
    v = np.array([ag.v_init for ag in agents])
    ar = np.arange(a)
    base = ar * n_pts
    px, py = path[..., 0].ravel(), path[..., 1].ravel()  # flat [A * S] lookups are the cheapest gathers
    tx, ty = tang[..., 0].ravel(), tang[..., 1].ravel()
    lane_flat, slane_flat, vcap_flat = lane_at.ravel().copy(), slane_at.ravel().copy(), v_cap.ravel().copy()
    last = n_pts - 1
    k0 = np.minimum((s + 0.5).astype(np.int64), last) + base
    x, y = px[k0].copy(), py[k0].copy()
    yaw = np.arctan2(ty[k0], tx[k0])
    acc_prev = np.zeros(a)
    w_prev = np.zeros(a)
    released = np.zeros((a, k_max), dtype=bool)
    waited = np.zeros((a, k_max))
    is_self = np.eye(a, dtype=bool)
    win = np.arange(-1, 5)[None, :]
    has_stops = bool((stop_s < 1e8).any())
    out_x, out_y = np.empty((SIM_STEPS, a)), np.empty((SIM_STEPS, a))
    out_yaw, out_v, out_acc, out_w, out_s = (np.empty((SIM_STEPS, a)) for _ in range(5))
    out_lane = np.empty((SIM_STEPS, a), dtype=np.int64)
    inf_row = np.full(a, np.inf)
    for t in range(SIM_STEPS):
        if t == plan.trigger_step:
            made = plan.trigger(float(s[0]), float(v[0]))
            if made is None:
                raise _Retry("the focal's manoeuvre has no room where the focal is")
            raw0, extra, keep_old = made
            p0, t0, l0, sl0, vc0, m0, c0 = _prepare_paths(info, [raw0], offsets[:1], a_lat[:1], b_comf[:1], n_pts)
            px[:n_pts], py[:n_pts] = p0[0, :, 0], p0[0, :, 1]
            tx[:n_pts], ty[:n_pts] = t0[0, :, 0], t0[0, :, 1]
            lane_flat[:n_pts], slane_flat[:n_pts], vcap_flat[:n_pts] = l0[0], sl0[0], vc0[0]
            M[0], cover[0] = m0[0], c0[0]
            path[0], v_cap[0] = p0[0], vc0[0]
            if not keep_old:
                stop_s[0], stop_on[0] = 1e9, SIM_STEPS + 1
            free_cols = np.flatnonzero(stop_s[0] >= 1e8)
            for col, (s_k, on_k, off_k, w_k) in zip(free_cols, extra):
                stop_s[0, col], stop_on[0, col], stop_off[0, col], stop_wait[0, col] = s_k, on_k, off_k, w_k
                released[0, col], waited[0, col] = False, 0
            has_stops = bool((stop_s < 1e8).any())
        k = np.minimum((s + 0.5).astype(np.int64), last)
        kf = k + base
        lane_cur = lane_flat[kf]
        out_x[t], out_y[t], out_yaw[t], out_v[t], out_s[t], out_lane[t] = x, y, yaw, v, s, lane_cur
        # Leader on the same lanes: centre gap g[i, j] along agent i's path to agent j.
        slane_cur = slane_flat[kf]
        g = M[:, lane_cur] + (slane_cur - s[:, None])  # lane -1 reads M's all-NaN last column
        g[~((g > 0.1) & (slane_cur >= cover[:, lane_cur])) | is_self] = np.inf
        j = g.argmin(1)
        g_v = g[ar, j] - half - half[j]
        dv = v - v[j]
        # Stop lines and virtual obstacles.
        if has_stops:
            g_s = stop_s - (s + half)[:, None]
            if t > 0:
                switching = (stop_on == t) & ~released
                if switching.any():
                    released |= switching & (g_s < (v * v / 8.0)[:, None])
            active = (stop_on <= t) & (stop_off > t) & ~released & (g_s > -2.0)
            slow = v < 0.3
            if slow.any():
                waited += active & (g_s < (gap0 + 3.0)[:, None]) & slow[:, None]
                released |= waited >= stop_wait
                active &= ~released
            g_stop = np.where(active, g_s, np.inf).min(1)
        else:
            g_stop = inf_row
        # IDM acceleration against the tighter of both constraints.
        v0 = np.maximum(np.minimum(vdes[:, t], vcap_flat[kf]), 0.1)
        vv = v * v
        s_star = gap0 + np.maximum(0.0, v * headway + v * dv / sq_ab)
        inter_v = np.square(s_star / np.maximum(g_v, 0.2))  # inf gap -> 0
        s_star_s = gap0 + v * headway + vv / sq_ab
        inter_s = np.square(s_star_s / np.maximum(g_stop, 0.2))
        acc = a_max * (1.0 - np.square(np.square(v / v0)) - np.maximum(inter_v, inter_s))
        # Drivers brake for a stop line at the constant deceleration that ends 1 m before it.
        d_req = vv / (2.0 * np.maximum(g_stop - 1.0, 0.1))
        acc = np.where(d_req > 0.6 * b_comf, np.minimum(acc, -d_req), acc)
        acc = np.minimum(np.maximum(np.minimum(np.maximum(acc, acc_prev - jerk), acc_prev + jerk), -6.0), 3.0)
        v_new = v + acc * DT_S
        stopped = v_new <= 0.0
        if stopped.any():
            v_new = np.where(stopped, 0.0, v_new)
            acc = np.where(stopped, -v / DT_S, acc)
            acc_prev = np.where(stopped, 0.0, acc)
        else:
            acc_prev = acc
        # Pure pursuit on the reference path, bounded yaw rate and yaw acceleration.
        v_avg = 0.5 * (v + v_new)
        kl = np.minimum((s + 0.5 + np.minimum(np.maximum(2.0 + 0.45 * v, 2.5), 12.0)).astype(np.int64), last) + base
        dx, dy = px[kl] - x, py[kl] - y
        dist = np.maximum(np.hypot(dx, dy), 1.0)
        alpha = np.arctan2(dy, dx) - yaw
        w = v_avg * 2.0 * np.sin(alpha) / dist
        w = np.minimum(np.maximum(w, np.maximum(-w_max, w_prev - wa_max)), np.minimum(w_max, w_prev + wa_max))
        out_acc[t], out_w[t] = acc, w
        heading_mid = yaw + (0.5 * DT_S) * w
        step = v_avg * DT_S
        x_prev, y_prev = x, y
        x = x + step * np.cos(heading_mid)
        y = y + step * np.sin(heading_mid)
        yaw = yaw + w * DT_S
        v, w_prev = v_new, w
        # Progress along the path: every 4th step the nearest reference point in a short window
        # ahead, in between the displacement projected on the path tangent (cheaper, same result).
        if t % 4 == 3:
            kk = np.minimum(np.maximum(k[:, None] + win, 0), last) + base[:, None]
            ex, ey = x[:, None] - px[kk], y[:, None] - py[kk]
            best = kk[ar, (ex * ex + ey * ey).argmin(1)]
            s = np.maximum(best - base + (x - px[best]) * tx[best] + (y - py[best]) * ty[best], 0.0)
        else:
            s = s + (x - x_prev) * tx[kf] + (y - y_prev) * ty[kf]
    out_pos = np.stack([out_x.T, out_y.T], -1)
    return _SimOut(out_pos, out_yaw.T.copy(), out_v.T.copy(), out_acc.T.copy(), out_w.T.copy(), out_s.T.copy(),
                   out_lane.T.copy(), path, v_cap)


# ----------------------------------------------------------------------- window, label, scene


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


def _check_label(plan: _Plan, info: _MapInfo, pos: np.ndarray, yaw: np.ndarray, speed: np.ndarray,
                 lane: np.ndarray, event: int) -> None:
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
        "light": " at a red light", "sign": " at a stop sign", "yield": " to yield",
        "leader": " behind a stopping vehicle", "parked": " behind a stationary vehicle",
    }.get(plan.cause, "")
    if plan.behaviour == "lane_change":
        detail = f" to the {plan.side}"
    elif plan.behaviour == "u_turn":
        detail = f" {plan.side}"
    return f"Focal vehicle at {speed_mps:.1f} m/s {what}{detail}; {n_others} other agents."


def _choose_behaviour(rng: np.random.Generator, allowed: list[str] | None = None) -> str:
    names = [b for b in BEHAVIOURS if allowed is None or b in allowed]
    p = np.array([DEFAULT_MIX[b] for b in names])
    return str(names[int(rng.choice(len(names), p=p / p.sum()))])


def _build_scene(rng: np.random.Generator, noise_rng: np.random.Generator, info: _MapInfo, map_data: MapData,
                 scenario_id: str, plan: _Plan, agents: list[_Agent], sim: _SimOut,
                 observation_noise: bool) -> Scene:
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
    keep = [0] + [i for i in np.argsort(-count[1:], kind="stable") + 1 if count[i] >= 10][:20]
    keep = np.array(sorted(keep))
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
        position_m=pos, heading_rad=heading, velocity_mps=vel, valid=valid,
        size_m=np.array([ag.size_m for ag in agents_kept], dtype=np.float64),
    )
    focal_speed = float(speed[0, NUM_OBSERVED - 1])
    return Scene(
        scenario_id=scenario_id, city="synthetic",
        timestamps_ns=np.arange(NUM_STEPS, dtype=np.int64) * int(DT_S * 1e9),
        num_observed=NUM_OBSERVED, focal_index=0, agents=tracks, lanes=map_data.lanes, areas=map_data.areas,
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


def _attempt(rng: np.random.Generator, info: _MapInfo, map_data: MapData, scenario_id: str, behaviour: str,
             observation_noise: bool, debug: dict | None = None) -> Scene:
    """One try at staging ``behaviour``: plan, populate, simulate (re-timed once), cut, check."""
    noise_rng = np.random.default_rng(int(rng.integers(2 ** 63)))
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


def simulate_scene(rng: np.random.Generator, map_data: MapData, scenario_id: str, behaviour: str | None = None,
                   *, observation_noise: bool = True) -> Scene:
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
    raise SynthError(f"could not realise behaviour {behaviour or 'any'!r} on this map after {MAX_TRIES} tries "
                     f"(last: {reasons[-1]})")


def generate_scene(seed: int, index: int, map_path: Path | None = None, behaviour: str | None = None) -> Scene:
    """Scene ``index`` of data set ``seed``: depends only on (seed, index).

    Without ``map_path`` a synthetic map suited to the behaviour is generated (and redrawn if
    the behaviour does not fit it); with it, traffic is simulated on that AV2 map archive.
    """
    rng = np.random.default_rng([seed, index])
    scenario_id = f"synth_{seed}_{index:06d}"
    if map_path is not None:
        scene = simulate_scene(rng, _read_map_cached(str(map_path)), scenario_id, behaviour)
        return scene.replace(extras={**scene.extras, "seed": seed, "index": index, "map_kind": "av2"},
                             description=f"AV2 map {Path(map_path).name}: {scene.description}")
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
        return scene.replace(extras={**scene.extras, "seed": seed, "index": index, "map_kind": kind},
                             description=f"Synthetic {kind.replace('_', ' ')} map: {scene.description}")
    raise SynthError(f"scene {scenario_id}: {last}")


@lru_cache(maxsize=4)
def _read_map_cached(path: str) -> MapData:
    return read_map(path)


# -------------------------------------------------------------------------------- data sets


def _write_one(job: tuple[int, int, str, str | None]) -> str:
    seed, index, out, map_path = job
    scene = generate_scene(seed, index, Path(map_path) if map_path else None)
    return str(write_scenario(scene, out))


def generate_dataset(n: int, seed: int, out: Path, map_path: Path | None = None, workers: int = 2,
                     progress: bool = True) -> list[Path]:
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


def _cv_endpoint_error(scene: Scene, horizon_steps: int) -> float | None:
    """Constant-velocity endpoint error of the focal: extrapolate the velocity at the current
    step for ``horizon_steps`` steps of 0.1 s; None when the scene is too short or invalid there."""
    c = scene.current_step
    end = c + horizon_steps
    f = scene.focal_index
    if end >= scene.num_timesteps or not (scene.agents.valid[f, c] and scene.agents.valid[f, end]):
        return None
    p, v = scene.agents.position_m[f], scene.agents.velocity_mps[f]
    return float(np.linalg.norm(p[c] + v[c] * horizon_steps * DT_S - p[end]))


def _summary(errors: list[float]) -> dict:
    e = np.asarray(errors, dtype=np.float64)
    if len(e) == 0:
        return {"count": 0, "median_m": None, "mean_m": None}
    return {"count": int(len(e)), "median_m": float(np.median(e)), "mean_m": float(e.mean())}


def _real_scenes(real_dirs: list[Path]) -> list[Scene]:
    """AV2 scenario folders and sensor-log windows found at or below each of ``real_dirs``."""
    scenes: list[Scene] = []
    for root in real_dirs:
        root = Path(root)
        logs = [root] if (root / "annotations.feather").is_file() else sorted(
            p.parent for p in root.rglob("annotations.feather"))
        for log in logs:
            scenes += cut_windows(read_sensor_log(log))
        if not logs or any(root.rglob("scenario_*.parquet")):
            scenes += [read_scenario(d) for d in find_scenario_dirs(root)]
    return scenes


def dataset_stats(data_dir: Path, real_dirs: list[Path] | None = None, horizon_steps: int = 30) -> dict:
    """Focal behaviour mix and constant-velocity difficulty of a synthetic data set.

    ``cv_error``: focal endpoint error after ``horizon_steps`` steps (0.1 s each) of
    constant-velocity extrapolation from the current step (num_observed - 1), median and mean
    in metres, overall and per behaviour. With ``real_dirs`` (AV2 scenario folders and/or
    sensor logs, whose windows are cut with :func:`pih.data.av2.cut_windows`) the same figure
    is computed on the real windows, so one can check that synthetic data is not easier.
    """
    import warnings

    from pih.errors import DataRepairWarning

    dirs = find_scenario_dirs(data_dir)
    if not dirs:
        raise SynthError(f"{data_dir}: no scenario folders found")
    counts: dict[str, int] = {}
    errors: list[float] = []
    per_behaviour: dict[str, list[float]] = {}
    agents: list[int] = []
    speeds: list[float] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataRepairWarning)
        for d in dirs:
            scene = read_scenario(d)
            b = str(scene.extras.get("behaviour", "unlabelled"))
            counts[b] = counts.get(b, 0) + 1
            agents.append(scene.agents.num_agents)
            speeds.append(float(np.linalg.norm(scene.agents.velocity_mps[scene.focal_index, scene.current_step])))
            err = _cv_endpoint_error(scene, horizon_steps)
            if err is not None:
                errors.append(err)
                per_behaviour.setdefault(b, []).append(err)
        real = _real_scenes(real_dirs) if real_dirs else []
    n = len(dirs)
    stats = {
        "data_dir": str(data_dir),
        "num_scenes": n,
        "horizon_steps": horizon_steps,
        "behaviour_fraction": {b: counts[b] / n for b in sorted(counts)},
        "behaviour_count": dict(sorted(counts.items())),
        "agents_per_scene_mean": float(np.mean(agents)),
        "focal_speed_mps_median": float(np.median(speeds)),
        "cv_error": _summary(errors),
        "cv_error_by_behaviour": {b: _summary(v) for b, v in sorted(per_behaviour.items())},
    }
    if real_dirs:
        real_err = [e for e in (_cv_endpoint_error(s, horizon_steps) for s in real) if e is not None]
        stats["real"] = {"dirs": [str(p) for p in real_dirs], "num_windows": len(real), "cv_error": _summary(real_err)}
    return stats


def format_stats(stats: dict) -> str:
    """A terminal table of :func:`dataset_stats`."""
    def fmt(x: float | None) -> str:
        return "   -  " if x is None else f"{x:6.2f}"

    h = stats["horizon_steps"] * DT_S
    lines = [f"{stats['num_scenes']} scenes in {stats['data_dir']}  "
             f"(mean {stats['agents_per_scene_mean']:.1f} agents, focal median speed "
             f"{stats['focal_speed_mps_median']:.1f} m/s)",
             f"{'behaviour':14s} {'share':>6s} {'count':>6s}  CV {h:.0f} s error: {'median':>6s} {'mean':>6s} m"]
    for b, frac in stats["behaviour_fraction"].items():
        e = stats["cv_error_by_behaviour"].get(b, {})
        lines.append(f"{b:14s} {frac * 100:5.1f}% {stats['behaviour_count'][b]:6d}  {'':14s}"
                     f"{fmt(e.get('median_m'))} {fmt(e.get('mean_m'))}")
    e = stats["cv_error"]
    lines.append(f"{'synthetic':14s} {'':6s} {e['count']:6d}  {'':14s}{fmt(e['median_m'])} {fmt(e['mean_m'])}")
    if "real" in stats:
        r = stats["real"]["cv_error"]
        lines.append(f"{'real AV2':14s} {'':6s} {r['count']:6d}  {'':14s}{fmt(r['median_m'])} {fmt(r['mean_m'])}")
        if e["median_m"] is not None and r["median_m"] is not None:
            verdict = "harder" if e["median_m"] >= r["median_m"] else "EASIER"
            lines.append(f"synthetic is {verdict} than real for constant velocity "
                         f"(median {e['median_m']:.2f} vs {r['median_m']:.2f} m)")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------- samples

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
        index.append({"scenario_id": scene.scenario_id, "behaviour": behaviour,
                      "title": f"{title} ({kind} map)", "description": scene.description})
    with open(out / "index.json", "w") as f:
        json.dump(index, f, indent=2)
        f.write("\n")
    return out
