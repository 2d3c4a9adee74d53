"""The one shape of a scenario that the rest of PiH sees: frozen struct-of-arrays dataclasses.

Frames: every array here is in the dataset's world (city) frame, metres. Time runs at 10 Hz.
Dimension legend: A agents, T timesteps, N lanes, C centreline points, P boundary points.
Every padded array has a boolean ``*valid`` mask beside it (True = real entry).

Map editing is pure: :func:`without_lanes` and :func:`drop_map` return new scenes.
"""

from __future__ import annotations

import dataclasses
import functools
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import cached_property
from itertools import chain
from typing import Any

import numpy as np

from pih.errors import SceneError

AGENT_TYPES: tuple[str, ...] = (
    "vehicle",
    "pedestrian",
    "cyclist",
    "motorcyclist",
    "bus",
    "static",
    "background",
    "construction",
    "riderless_bicycle",
    "unknown",
)
LANE_TYPES: tuple[str, ...] = ("VEHICLE", "BIKE", "BUS")
_AGENT_TYPE_SET = frozenset(AGENT_TYPES)
_LANE_TYPE_SET = frozenset(LANE_TYPES)
#: Object categories of AV2: 0 fragment, 1 unscored, 2 scored, 3 focal.
CATEGORY_FOCAL = 3
CATEGORY_SCORED = 2
#: Centrelines are resampled to this many points so lanes stack into one [N, C, 2] array.
CENTERLINE_POINTS = 20
NO_LANE = -1


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise SceneError(msg)


def _check_shape(name: str, arr: np.ndarray, shape: tuple[int | None, ...]) -> None:
    # A plain loop, not a genexpr: every Scene read runs this ~30 times.
    got = arr.shape
    if len(got) == len(shape):
        for s, d in zip(shape, got):
            if s is not None and s != d:
                break
        else:
            return
    raise SceneError(f"{name} has shape {got}, expected {tuple('*' if s is None else s for s in shape)}")


def _freeze(*arrays: np.ndarray) -> None:
    for a in arrays:
        a.flags.writeable = False


def polyline_length_m(points: np.ndarray) -> float:
    """Arc length of a [P, 2+] polyline."""
    if len(points) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(points[:, :2], axis=0), axis=-1).sum())


def resample_polyline(points: np.ndarray, count: int) -> np.ndarray:
    """Resample a [P, D] polyline to ``count`` points equally spaced in arc length."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 1:
        return np.repeat(pts, count, axis=0)
    seg = np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=-1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 1e-9:
        return np.repeat(pts[:1], count, axis=0)
    targets = np.linspace(0.0, s[-1], count)
    return np.stack([np.interp(targets, s, pts[:, d]) for d in range(pts.shape[1])], axis=-1)


def centerline_from_boundaries(left: np.ndarray, right: np.ndarray, count: int = CENTERLINE_POINTS) -> np.ndarray:
    """Centreline as the mean of both boundaries resampled by arc length to ``count`` points."""
    return 0.5 * (resample_polyline(left[:, :2], count) + resample_polyline(right[:, :2], count))


def resample_polylines(points: np.ndarray, valid: np.ndarray, count: int) -> np.ndarray:
    """:func:`resample_polyline` of N padded polylines at once: points [N, P, D] whose valid [N, P]
    entries form a prefix of each row -> [N, count, D]. One searchsorted for the whole map (a per-lane
    Python loop was most of the time spent reading a scene)."""
    return _resample_groups(points, valid, count, (len(points),))


def _resample_groups(points: np.ndarray, valid: np.ndarray, count: int, sizes: tuple[int, ...]) -> np.ndarray:
    """:func:`resample_polylines` of consecutive groups of rows (``sizes`` rows each) in one pass:
    each group gives exactly what its own call gives (its rows are offset for the sorted search by
    its own longest line, as that call offsets them; every other step is row by row)."""
    pts = np.asarray(points, dtype=np.float64)
    n, p, d = pts.shape
    if n == 0:
        return np.zeros((0, count, d))
    num = valid.sum(1)  # [N]
    _check(bool((num >= 1).all()), "a polyline to resample has no valid point")
    last = np.maximum(num - 1, 0)
    # Segment lengths as np.linalg.norm computes them (sqrt of the reduced squares), without its wrapper.
    step = pts[:, 1:, :2] - pts[:, :-1, :2]  # [N, P-1, 2]
    seg = np.sqrt(np.add.reduce(step * step, axis=-1))  # [N, P-1]
    seg = np.where(np.arange(p - 1)[None] < last[:, None], seg, 0.0)  # padding adds no length
    s = np.zeros((n, p))  # [N, P] arc length at each point
    np.add.accumulate(seg, axis=1, out=s[:, 1:])  # np.cumsum's own loop, without its wrapper
    total = s[:, -1]  # [N]
    t = _unit_steps(count)[None] * total[:, None]  # [N, count]
    # Row-offset both so that one sorted search serves every row of a group.
    idx = np.empty((n, count), dtype=np.intp)
    start = 0
    for size in sizes:
        if size == 0:
            continue
        rows = slice(start, start + size)
        offset = (np.arange(size) * (total[rows].max() + 1.0))[:, None]
        found = np.searchsorted((s[rows] + offset).ravel(), (t[rows] + offset).ravel(), side="right")
        idx[rows] = found.reshape(size, count) - 1 - (np.arange(size) * p)[:, None]
        start += size
    idx = np.minimum(np.maximum(idx, 0), np.maximum(last - 1, 0)[:, None])  # [N, count] segment start
    base = (np.arange(n) * p)[:, None]
    i0 = base + idx  # [N, count] flat indices of each segment's two ends
    i1 = base + np.minimum(idx + 1, last[:, None])
    # np.take: the same gathers as fancy indexing, several times faster on these small arrays.
    s_flat = s.ravel()
    s0 = np.take(s_flat, i0)
    span = np.take(s_flat, i1) - s0
    pos = span > 0
    frac = np.where(pos, (t - s0) / np.where(pos, span, 1.0), 0.0)[..., None]  # [N, count, 1]
    pts_flat = pts.reshape(n * p, d)
    a = np.take(pts_flat, i0, axis=0)
    out = a + frac * (np.take(pts_flat, i1, axis=0) - a)
    degenerate = (total <= 1e-9) | (num == 1)
    if degenerate.any():
        out[degenerate] = pts[degenerate, :1]
    return out


@functools.lru_cache(maxsize=16)
def _unit_steps(count: int) -> np.ndarray:
    """``np.linspace(0, 1, count)``, made once per count (read-only)."""
    steps = np.linspace(0.0, 1.0, count)
    steps.flags.writeable = False
    return steps


def pad_prefix(
    flat: np.ndarray, counts: np.ndarray, width: int, fill: float | int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``counts`` [N] consecutive entries of ``flat`` [sum counts, ...] as one prefix-padded
    [N, width, ...] array (padding ``fill``, dtype of ``flat``) and its valid [N, width] mask;
    ``width`` >= every count. The one padding of :func:`pad_polylines`, :func:`pad_ids` and the readers."""
    valid = np.arange(width)[None] < counts[:, None]  # [N, width]
    shape = (len(counts), width, *flat.shape[1:])
    out = np.zeros(shape, dtype=flat.dtype) if fill == 0 else np.full(shape, fill, dtype=flat.dtype)
    out[valid] = flat  # row-major order of valid matches the order of flat
    return out, valid


def pad_polylines(lines: list[np.ndarray], dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Stack variable-length [P_i, dim] polylines into ([N, P, dim], valid [N, P])."""
    n = len(lines)
    parts = [np.asarray(x, dtype=np.float64).reshape(-1, dim) for x in lines]
    counts = np.fromiter((len(x) for x in parts), dtype=np.int64, count=n)
    p = max(int(counts.max()) if n else 0, 1)
    return pad_prefix(np.concatenate(parts) if n else np.zeros((0, dim)), counts, p)


def pad_ids(rows: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """Per-row id lists -> (ids [N, S] padded with NO_LANE, valid [N, S]); S >= 1."""
    n = len(rows)
    counts = np.fromiter(map(len, rows), dtype=np.int64, count=n)
    s = max(int(counts.max()) if n else 0, 1)
    flat = list(chain.from_iterable(rows))
    if set(map(type, flat)) <= {int}:  # Python ints (the readers'): one assignment, not one per row
        try:
            return pad_prefix(np.fromiter(flat, np.int64, count=len(flat)), counts, s, NO_LANE)
        except OverflowError:
            pass  # an id beyond int64: the loop below raises as it always did
    out = np.full((n, s), NO_LANE, dtype=np.int64)
    valid = np.zeros((n, s), dtype=bool)
    for i, r in enumerate(rows):
        out[i, : len(r)] = r
        valid[i, : len(r)] = True
    return out, valid


def unpad(arr: np.ndarray, valid: np.ndarray) -> list[np.ndarray]:
    """Inverse of :func:`pad_polylines`: one array of the valid rows per entry."""
    return [a[v] for a, v in zip(arr, valid)]


@dataclass(frozen=True, eq=False)
class AgentTracks:
    """Tracks of A agents over T timesteps, world frame.

    track_id [A] str; object_type [A] str (one of AGENT_TYPES); object_category [A] int (0..3);
    position_m [A, T, 2]; heading_rad [A, T]; velocity_mps [A, T, 2]; valid [A, T];
    size_m [A, 2] (length, width), NaN where the source does not know it.
    Invalid entries are zero; valid entries are finite.
    """

    track_id: np.ndarray
    object_type: np.ndarray
    object_category: np.ndarray
    position_m: np.ndarray
    heading_rad: np.ndarray
    velocity_mps: np.ndarray
    valid: np.ndarray
    size_m: np.ndarray

    def __post_init__(self) -> None:
        a = len(self.track_id)
        _check(a > 0, "a scene needs at least one agent")
        _check_shape("position_m", self.position_m, (a, None, 2))
        t = self.position_m.shape[1]
        _check_shape("heading_rad", self.heading_rad, (a, t))
        _check_shape("velocity_mps", self.velocity_mps, (a, t, 2))
        _check_shape("valid", self.valid, (a, t))
        _check_shape("size_m", self.size_m, (a, 2))
        _check_shape("object_type", self.object_type, (a,))
        _check_shape("object_category", self.object_category, (a,))
        _check(self.valid.dtype == bool, "valid must be a boolean mask")
        _check(len(set(self.track_id.tolist())) == a, "track ids are not unique")
        bad_types = set(self.object_type.tolist()) - _AGENT_TYPE_SET
        _check(not bad_types, f"unknown object types {sorted(bad_types)}")
        for name in ("position_m", "heading_rad", "velocity_mps"):
            arr = getattr(self, name)
            if np.isfinite(arr).all():  # the common case, without the masked copy
                continue
            vals = arr[self.valid]
            if not np.all(np.isfinite(vals)):
                bad = np.argwhere(~np.isfinite(arr.reshape(a, t, -1)).all(-1) & self.valid)[0]
                raise SceneError(f"{name} is not finite for track {self.track_id[bad[0]]} at timestep {bad[1]}")
        _freeze(self.position_m, self.heading_rad, self.velocity_mps, self.valid, self.size_m)

    @property
    def num_agents(self) -> int:
        return len(self.track_id)

    @property
    def num_timesteps(self) -> int:
        return self.position_m.shape[1]

    def index_of(self, track_id: str) -> int:
        hits = np.flatnonzero(self.track_id == str(track_id))
        if len(hits) == 0:
            raise SceneError(f"track {track_id!r} is not in the scene")
        return int(hits[0])


@dataclass(frozen=True, eq=False)
class LaneGraph:
    """N lane segments and their topology, world frame.

    lane_id [N] int64 (unique); centerline_m [N, C, 2] (C = CENTERLINE_POINTS, equal arc-length
    spacing, derived from the boundaries); left/right_boundary_m [N, P, 3] with
    left/right_boundary_valid [N, P]; is_intersection [N] bool; lane_type [N] str (LANE_TYPES);
    left/right_mark_type [N] str; successors / predecessors [N, S] lane ids with
    successors_valid / predecessors_valid [N, S]; left/right_neighbor_id [N] (NO_LANE = none).
    Every id referenced must be a lane of the graph (readers repair dangling ids first).
    """

    lane_id: np.ndarray
    centerline_m: np.ndarray
    left_boundary_m: np.ndarray
    left_boundary_valid: np.ndarray
    right_boundary_m: np.ndarray
    right_boundary_valid: np.ndarray
    is_intersection: np.ndarray
    lane_type: np.ndarray
    left_mark_type: np.ndarray
    right_mark_type: np.ndarray
    successors: np.ndarray
    successors_valid: np.ndarray
    predecessors: np.ndarray
    predecessors_valid: np.ndarray
    left_neighbor_id: np.ndarray
    right_neighbor_id: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.lane_id)
        _check_shape("centerline_m", self.centerline_m, (n, CENTERLINE_POINTS, 2))
        _check_shape("left_boundary_m", self.left_boundary_m, (n, None, 3))
        _check_shape("right_boundary_m", self.right_boundary_m, (n, None, 3))
        _check_shape("left_boundary_valid", self.left_boundary_valid, self.left_boundary_m.shape[:2])
        _check_shape("right_boundary_valid", self.right_boundary_valid, self.right_boundary_m.shape[:2])
        for name in (
            "is_intersection",
            "lane_type",
            "left_mark_type",
            "right_mark_type",
            "left_neighbor_id",
            "right_neighbor_id",
        ):
            _check_shape(name, getattr(self, name), (n,))
        _check_shape("successors_valid", self.successors_valid, self.successors.shape)
        _check_shape("predecessors_valid", self.predecessors_valid, self.predecessors.shape)
        _check(self.successors.ndim == 2 and len(self.successors) == n, "successors must be [N, S]")
        _check(self.predecessors.ndim == 2 and len(self.predecessors) == n, "predecessors must be [N, S]")
        ids = set(self.lane_id.tolist())
        # Integer ids: the set's size is np.unique's (a float id could be NaN, which np.unique merges).
        unique = len(ids) if self.lane_id.dtype.kind in "iub" else len(np.unique(self.lane_id))
        _check(unique == n, "lane ids are not unique")
        _check(bool(np.isfinite(self.centerline_m).all()), "a lane centreline is not finite")
        for side in ("left", "right"):
            b, v = getattr(self, f"{side}_boundary_m"), getattr(self, f"{side}_boundary_valid")
            finite = bool(np.isfinite(b).all()) or bool(np.isfinite(b[v]).all())  # padding may be anything
            _check(finite, f"a {side} lane boundary is not finite")
            _check(bool((v.sum(-1) >= 2).all()) if n else True, f"a {side} lane boundary has < 2 points")
        bad = set(self.lane_type.tolist()) - _LANE_TYPE_SET
        _check(not bad, f"unknown lane types {sorted(bad)}")
        refs = (
            ("successor", self.successors, self.successors_valid),
            ("predecessor", self.predecessors, self.predecessors_valid),
            ("left neighbour", self.left_neighbor_id, self.left_neighbor_id != NO_LANE),
            ("right neighbour", self.right_neighbor_id, self.right_neighbor_id != NO_LANE),
        )
        # One set test for every reference; only a miss looks for which kind of reference it is.
        if not ids.issuperset(chain.from_iterable(arr[mask].tolist() for _, arr, mask in refs)):
            for name, arr, mask in refs:
                missing = set(arr[mask].tolist()) - ids
                _check(not missing, f"{name} ids {sorted(missing)[:5]} point at lanes absent from the graph")
        _freeze(
            self.centerline_m,
            self.left_boundary_m,
            self.right_boundary_m,
            self.successors,
            self.predecessors,
            self.successors_valid,
            self.predecessors_valid,
        )

    @property
    def num_lanes(self) -> int:
        return len(self.lane_id)

    @cached_property
    def index_by_id(self) -> dict[int, int]:
        return {int(i): k for k, i in enumerate(self.lane_id)}

    @cached_property
    def successor_index(self) -> list[list[int]]:
        """Successor lanes as row indices, one list per lane (for graph search)."""
        order = np.argsort(self.lane_id, kind="stable")
        rows = order[np.searchsorted(self.lane_id[order], self.successors[self.successors_valid])]  # [K] row-major
        flat, out, start = rows.tolist(), [], 0
        for count in self.successors_valid.sum(1).tolist():
            out.append(flat[start : start + count])
            start += count
        return out

    @cached_property
    def lane_length_m(self) -> np.ndarray:
        """[N] centreline arc length."""
        from pih.geometry import norm_xy

        return norm_xy(np.diff(self.centerline_m, axis=1)).sum(-1)

    @staticmethod
    def build(
        lane_id: list[int],
        left_boundaries: list[np.ndarray],
        right_boundaries: list[np.ndarray],
        is_intersection: list[bool],
        lane_type: list[str],
        successors: list[list[int]],
        predecessors: list[list[int]],
        left_neighbor_id: list[int | None],
        right_neighbor_id: list[int | None],
        left_mark_type: list[str] | None = None,
        right_mark_type: list[str] | None = None,
    ) -> LaneGraph:
        """Build a graph from per-lane lists; boundaries are [P, 2] or [P, 3] (z = 0 if absent)."""

        def as3(b: np.ndarray) -> np.ndarray:
            b = np.asarray(b, dtype=np.float64)
            _check(b.ndim == 2 and b.shape[1] in (2, 3), f"a lane boundary has shape {b.shape}")
            return b if b.shape[1] == 3 else np.concatenate([b, np.zeros((len(b), 1))], axis=1)

        lb, lbv = pad_polylines([as3(b) for b in left_boundaries], 3)
        rb, rbv = pad_polylines([as3(b) for b in right_boundaries], 3)
        return LaneGraph.from_padded(
            lane_id,
            lb,
            lbv,
            rb,
            rbv,
            is_intersection,
            lane_type,
            successors,
            predecessors,
            left_neighbor_id,
            right_neighbor_id,
            left_mark_type,
            right_mark_type,
        )

    @staticmethod
    def from_padded(
        lane_id: list[int] | np.ndarray,
        left_boundary_m: np.ndarray,
        left_boundary_valid: np.ndarray,
        right_boundary_m: np.ndarray,
        right_boundary_valid: np.ndarray,
        is_intersection: list[bool],
        lane_type: list[str],
        successors: list[list[int]] | tuple[np.ndarray, np.ndarray],
        predecessors: list[list[int]] | tuple[np.ndarray, np.ndarray],
        left_neighbor_id: list[int | None],
        right_neighbor_id: list[int | None],
        left_mark_type: list[str] | None = None,
        right_mark_type: list[str] | None = None,
        *,
        checked: bool = False,
    ) -> LaneGraph:
        """:meth:`build` from boundaries already padded: [N, P, 3] with prefix masks [N, P] (a reader
        that holds every point in one array skips a per-lane Python pass). Successors and
        predecessors are per-lane id lists, or already padded as :func:`pad_ids` pads them.

        ``checked``: the caller has made both boundaries float64 arrays of one width whose padding
        is zero and has raised its own error for any boundary with fewer than 2 points or a
        non-finite coordinate (the AV2 reader); this skips redoing that. The graph's own checks
        (``__post_init__``) run either way."""
        n = len(lane_id)
        lbv, rbv = left_boundary_valid, right_boundary_valid
        if checked:
            lb, rb = left_boundary_m, right_boundary_m
        else:
            lb = np.where(lbv[..., None], left_boundary_m, 0.0)  # [N, P, 3] padding zeroed
            rb = np.where(rbv[..., None], right_boundary_m, 0.0)
            short = (lbv.sum(1) < 2) | (rbv.sum(1) < 2)  # [N]
            if short.any() or not (np.isfinite(lb).all() and np.isfinite(rb).all()):
                finite = np.isfinite(lb).all((1, 2)) & np.isfinite(rb).all((1, 2))  # [N]
                for k in np.flatnonzero(short | ~finite)[:1]:
                    _check(not short[k], f"lane {lane_id[k]} has a boundary of < 2 points")
                    _check(False, f"lane {lane_id[k]} boundary is not finite")
        same = lb.shape == rb.shape and lbv.shape == rbv.shape and lb.dtype == rb.dtype
        if same and lbv.dtype == rbv.dtype == bool and n:
            # Both sides in one pass; each side resampled exactly as its own call resamples it.
            both = _resample_groups(
                np.concatenate([lb[..., :2], rb[..., :2]]), np.concatenate([lbv, rbv]), CENTERLINE_POINTS, (n, n)
            )
            centre = 0.5 * (both[:n] + both[n:])  # [N, CENTERLINE_POINTS, 2]
        else:
            centre = 0.5 * (
                resample_polylines(lb[..., :2], lbv, CENTERLINE_POINTS)
                + resample_polylines(rb[..., :2], rbv, CENTERLINE_POINTS)
            )  # [N, CENTERLINE_POINTS, 2]
        succ, succ_v = successors if isinstance(successors, tuple) else pad_ids(successors)
        pred, pred_v = predecessors if isinstance(predecessors, tuple) else pad_ids(predecessors)
        marks_l = left_mark_type if left_mark_type is not None else ["UNKNOWN"] * n
        marks_r = right_mark_type if right_mark_type is not None else ["UNKNOWN"] * n
        return LaneGraph(
            lane_id=np.asarray(lane_id, dtype=np.int64).reshape(n),
            centerline_m=centre,
            left_boundary_m=lb,
            left_boundary_valid=lbv,
            right_boundary_m=rb,
            right_boundary_valid=rbv,
            is_intersection=np.asarray(is_intersection, dtype=bool).reshape(n),
            lane_type=np.asarray(lane_type, dtype=object).reshape(n).astype(str),
            left_mark_type=np.asarray(marks_l, dtype=object).reshape(n).astype(str),
            right_mark_type=np.asarray(marks_r, dtype=object).reshape(n).astype(str),
            successors=succ,
            successors_valid=succ_v,
            predecessors=pred,
            predecessors_valid=pred_v,
            left_neighbor_id=np.asarray(
                [NO_LANE if x is None else x for x in left_neighbor_id], dtype=np.int64
            ).reshape(n),
            right_neighbor_id=np.asarray(
                [NO_LANE if x is None else x for x in right_neighbor_id], dtype=np.int64
            ).reshape(n),
        )

    def select(self, keep: np.ndarray) -> LaneGraph:
        """The sub-graph of lanes where ``keep`` [N] is True; references to dropped lanes vanish."""
        keep = np.asarray(keep, dtype=bool)
        kept_ids = self.lane_id[keep]

        def strip(ids: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            valid = valid & np.isin(ids, kept_ids)
            return np.where(valid, ids, NO_LANE), valid

        succ, succ_v = strip(self.successors[keep], self.successors_valid[keep])
        pred, pred_v = strip(self.predecessors[keep], self.predecessors_valid[keep])
        ln = self.left_neighbor_id[keep]
        rn = self.right_neighbor_id[keep]
        return LaneGraph(
            lane_id=kept_ids,
            centerline_m=self.centerline_m[keep],
            left_boundary_m=self.left_boundary_m[keep],
            left_boundary_valid=self.left_boundary_valid[keep],
            right_boundary_m=self.right_boundary_m[keep],
            right_boundary_valid=self.right_boundary_valid[keep],
            is_intersection=self.is_intersection[keep],
            lane_type=self.lane_type[keep],
            left_mark_type=self.left_mark_type[keep],
            right_mark_type=self.right_mark_type[keep],
            successors=succ,
            successors_valid=succ_v,
            predecessors=pred,
            predecessors_valid=pred_v,
            left_neighbor_id=np.where(np.isin(ln, kept_ids), ln, NO_LANE),
            right_neighbor_id=np.where(np.isin(rn, kept_ids), rn, NO_LANE),
        )


@dataclass(frozen=True, eq=False)
class MapAreas:
    """Map elements drawn for context only (the model does not read them), world frame.

    drivable_area_id [G]; drivable_area_m [G, P, 3] with drivable_area_valid [G, P];
    crosswalk_id [W]; crosswalk_edge1_m / crosswalk_edge2_m [W, Q, 3] with *_valid [W, Q].
    """

    drivable_area_id: np.ndarray
    drivable_area_m: np.ndarray
    drivable_area_valid: np.ndarray
    crosswalk_id: np.ndarray
    crosswalk_edge1_m: np.ndarray
    crosswalk_edge1_valid: np.ndarray
    crosswalk_edge2_m: np.ndarray
    crosswalk_edge2_valid: np.ndarray

    def __post_init__(self) -> None:
        g, w = len(self.drivable_area_id), len(self.crosswalk_id)
        _check_shape("drivable_area_m", self.drivable_area_m, (g, None, 3))
        _check_shape("drivable_area_valid", self.drivable_area_valid, self.drivable_area_m.shape[:2])
        for e in ("edge1", "edge2"):
            _check_shape(f"crosswalk_{e}_m", getattr(self, f"crosswalk_{e}_m"), (w, None, 3))
            _check_shape(
                f"crosswalk_{e}_valid",
                getattr(self, f"crosswalk_{e}_valid"),
                getattr(self, f"crosswalk_{e}_m").shape[:2],
            )

    @staticmethod
    def build(
        drivable_areas: dict[int, np.ndarray] | None = None,
        crosswalks: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
    ) -> MapAreas:
        """From {id: [P, 2|3] polygon} and {id: (edge1, edge2)} (z = 0 where absent)."""
        drivable_areas = drivable_areas or {}
        crosswalks = crosswalks or {}

        def as3(b: np.ndarray) -> np.ndarray:
            b = np.asarray(b, dtype=np.float64).reshape(len(b), -1)
            return b if b.shape[1] == 3 else np.concatenate([b, np.zeros((len(b), 1))], axis=1)

        da, dav = pad_polylines([as3(v) for v in drivable_areas.values()], 3)
        e1, e1v = pad_polylines([as3(v[0]) for v in crosswalks.values()], 3)
        e2, e2v = pad_polylines([as3(v[1]) for v in crosswalks.values()], 3)
        return MapAreas(
            drivable_area_id=np.asarray(list(drivable_areas), dtype=np.int64),
            drivable_area_m=da,
            drivable_area_valid=dav,
            crosswalk_id=np.asarray(list(crosswalks), dtype=np.int64),
            crosswalk_edge1_m=e1,
            crosswalk_edge1_valid=e1v,
            crosswalk_edge2_m=e2,
            crosswalk_edge2_valid=e2v,
        )


@dataclass(frozen=True, eq=False)
class Scene:
    """One scenario: agent tracks, lane graph and display-only map areas.

    timestamps_ns [T]; steps 0..num_observed-1 are observed (the "current" step is
    num_observed-1); focal_index indexes agents. ``description`` is free text (sample scenes
    carry their behaviour there) and ``extras`` keeps source fields (map_id, slice_id).
    """

    scenario_id: str
    city: str
    timestamps_ns: np.ndarray
    num_observed: int
    focal_index: int
    agents: AgentTracks
    lanes: LaneGraph
    areas: MapAreas
    description: str = ""
    extras: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = self.agents.num_timesteps
        _check_shape("timestamps_ns", self.timestamps_ns, (t,))
        _check(0 < self.num_observed <= t, f"num_observed={self.num_observed} outside 1..{t}")
        _check(0 <= self.focal_index < self.agents.num_agents, f"focal index {self.focal_index} out of range")
        _check(
            bool(self.agents.valid[self.focal_index, self.current_step]),
            f"focal track {self.focal_track_id} is not valid at the current step {self.current_step}",
        )

    @property
    def current_step(self) -> int:
        return self.num_observed - 1

    @property
    def num_timesteps(self) -> int:
        return self.agents.num_timesteps

    @property
    def focal_track_id(self) -> str:
        return str(self.agents.track_id[self.focal_index])

    def future_steps(self, future_len: int) -> np.ndarray:
        """Indices of the first ``future_len`` future timesteps (clipped to the scene)."""
        return np.arange(self.num_observed, min(self.num_observed + future_len, self.num_timesteps))

    def replace(self, **changes: Any) -> Scene:
        return dataclasses.replace(self, **changes)


# ---------------------------------------------------------------- map editing (pure functions)


def without_lanes(scene: Scene, lane_ids: Iterable[int]) -> Scene:
    """A new scene whose lane graph no longer holds (nor references) the given lane ids."""
    drop = np.asarray(list(lane_ids) if not isinstance(lane_ids, np.ndarray) else lane_ids, dtype=np.int64)
    keep = ~np.isin(scene.lanes.lane_id, drop)
    if keep.all():
        return scene
    return scene.replace(lanes=scene.lanes.select(keep))


def lanes_near_points(lanes: LaneGraph, points_m: np.ndarray, radius_m: float) -> np.ndarray:
    """[N] bool: lanes whose centreline passes within ``radius_m`` of any of ``points_m`` [Q, 2].

    Distance is measured to the centreline's segments, not only its vertices. Lanes whose bounding
    box lies farther than ``radius_m`` from the points' bounding box cannot be near and are skipped
    (the same answer; the test's margin is far above rounding).
    """
    if lanes.num_lanes == 0 or len(points_m) == 0:
        return np.zeros(lanes.num_lanes, dtype=bool)
    pts = np.asarray(points_m, dtype=np.float64)  # [Q, 2]
    cl = lanes.centerline_m  # [N, C, 2]
    if np.isfinite(radius_m) and np.isfinite(pts).all():
        grow = radius_m + 1e-6 * (1.0 + abs(radius_m))
        lo, hi = pts.min(0) - grow, pts.max(0) + grow  # [2]
        idx = np.flatnonzero(((cl.max(1) >= lo) & (cl.min(1) <= hi)).all(-1))  # lanes whose box meets
    else:  # NaN or infinite input: every lane through the formula, as before
        idx = np.arange(lanes.num_lanes)
    near = np.zeros(lanes.num_lanes, dtype=bool)
    if len(idx) == 0:
        return near
    c = cl[idx]  # [N', C, 2]
    a, ab = c[:, :-1], c[:, 1:] - c[:, :-1]  # [N', C-1, 2]
    p = pts[:, None, None, :]  # [Q, 1, 1, 2]
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)  # [Q, N', C-1]
    d = np.linalg.norm(a + t[..., None] * ab - p, axis=-1)
    near[idx] = d.min(axis=(0, 2)) <= radius_m
    return near


#: Map-drop protocol constants (docs/design.md: Evaluation): radius around the ground-truth future and
#: the rates of the robustness sweep.
DROP_RADIUS_M = 5.0
ROBUSTNESS_RATES: tuple[float, ...] = (0.0, 0.02, 0.04, 0.06, 0.08, 0.10)
#: How holes are placed. ``near-future``: the evaluation protocol (lanes near the ground-truth
#: future). ``off-route``: lanes along a road-following route the agent does NOT take (a probe
#: for a pull toward holes). ``random``: future-blind, for training augmentation -- lanes near the
#: agent's current position or along any of its road-following candidates, alike. ``route``:
#: future-blind, for training augmentation -- the evaluation's geometry (lanes within the radius of
#: a path) around ONE road-following candidate drawn at random, up to the distance constant velocity
#: covers over the horizon; when the agent takes that candidate the hole lies on its way, as in the
#: evaluation, but which candidate is drawn never depends on the future.
DROP_MODES: tuple[str, ...] = ("near-future", "off-route", "random", "route")
RANDOM_DROP_RADIUS_M = 20.0
#: The ``route`` mode reaches at least this far along the drawn candidate (a slow agent still gets a hole).
ROUTE_DROP_MIN_REACH_M = 10.0


def _focal_future(scene: Scene, future_len: int) -> np.ndarray:
    steps = scene.future_steps(future_len)
    valid = scene.agents.valid[scene.focal_index, steps]
    return scene.agents.position_m[scene.focal_index, steps][valid]


def _road_candidates(scene: Scene):
    """The focal agent's road-following candidates and its frame (observed data only)."""
    from pih.anchors import AnchorConfig, road_following_candidates
    from pih.geometry import Frame2D

    ag = scene.agents
    frame = Frame2D(
        ag.position_m[scene.focal_index, scene.current_step], ag.heading_rad[scene.focal_index, scene.current_step]
    )
    return road_following_candidates(scene.lanes, frame, AnchorConfig()), frame


def _candidate_route_lanes(scene: Scene) -> list[np.ndarray]:
    """Lane ids of each road-following candidate route of the focal agent (observed data only)."""
    rf, _ = _road_candidates(scene)
    if rf.fallback:
        return []
    return [row[row >= 0] for row, ok in zip(rf.lane_ids, rf.valid) if ok]


def _drawn_route_points(scene: Scene, future_len: int, seed: int) -> np.ndarray:
    """[Q, 2] world points of one road-following candidate drawn by rng(seed, scenario id), from the
    agent up to its constant-velocity reach over ``future_len`` steps (observed data only)."""
    from pih.anchors import AnchorConfig

    rf, frame = _road_candidates(scene)
    here = scene.agents.position_m[scene.focal_index, scene.current_step][None]
    ok = np.flatnonzero(rf.valid)
    if rf.fallback or len(ok) == 0:
        return here
    rng = np.random.default_rng([seed, zlib.crc32(scene.scenario_id.encode()), 1])
    k = int(ok[rng.integers(len(ok))])
    from pih.kinematics import backward_velocity

    f, t, ts = scene.focal_index, scene.current_step, scene.timestamps_ns
    step_s = float(np.median(np.diff(ts[: t + 1]))) * 1e-9 if t > 0 else 0.1
    # Speed from observed positions, not the stored velocity (a source may difference over a later sample).
    ag = scene.agents
    v = backward_velocity(ag.position_m[f : f + 1, : t + 1], ag.valid[f : f + 1, : t + 1], ts[: t + 1])[0, t]
    speed_mps = float(np.linalg.norm(v))
    reach_m = max(ROUTE_DROP_MIN_REACH_M, speed_mps * step_s * future_len)
    on_path = rf.real[k] & (AnchorConfig().arc_lengths_m <= reach_m)
    return np.concatenate([here, frame.world_from_agent(rf.path_m[k][on_path])])


def drop_pool(
    scene: Scene, mode: str, future_len: int = 30, radius_m: float = DROP_RADIUS_M, seed: int = 0
) -> np.ndarray:
    """[N] bool: the lanes a map drop of ``mode`` may remove (see DROP_MODES); ``seed`` draws the
    candidate of the ``route`` mode."""
    lanes = scene.lanes
    if mode == "near-future":
        return lanes_near_points(lanes, _focal_future(scene, future_len), radius_m)
    if mode == "route":
        return lanes_near_points(lanes, _drawn_route_points(scene, future_len, seed), radius_m)
    if mode == "random":
        here = scene.agents.position_m[scene.focal_index, scene.current_step][None]
        pool = lanes_near_points(lanes, here, RANDOM_DROP_RADIUS_M)
        for ids in _candidate_route_lanes(scene):
            pool |= np.isin(lanes.lane_id, ids)
        return pool
    if mode == "off-route":
        on_route = lanes_near_points(lanes, _focal_future(scene, future_len), radius_m)
        pool = np.zeros(lanes.num_lanes, dtype=bool)
        for ids in _candidate_route_lanes(scene):
            route = np.isin(lanes.lane_id, ids)
            # A route not taken: one that leaves the ground truth (some of its lanes are far from it).
            if (route & ~on_route).any():
                pool |= route & ~on_route
        return pool
    raise SceneError(f"unknown drop mode {mode!r}; choose one of {', '.join(DROP_MODES)}")


def map_drop_lane_ids(
    scene: Scene,
    drop_rate: float,
    seed: int,
    future_len: int = 30,
    radius_m: float = DROP_RADIUS_M,
    mode: str = "near-future",
) -> np.ndarray:
    """Lane ids the map-drop protocol removes at ``drop_rate`` (docs/design.md, Evaluation).

    From the pool of ``mode`` (default: the lanes passing within ``radius_m`` of the focal agent's
    ground-truth future), choose round(drop_rate * number of lanes in the scene) with a generator
    seeded by ``seed`` and the scenario id (all of them if fewer). Rates are fractions: 0.1 = 10 %.
    Only ``random`` and ``route`` are blind to the future: use them (and only them) to make training data.
    """
    if not 0.0 <= drop_rate <= 1.0:
        raise SceneError(f"drop rate {drop_rate} is outside 0..1 (it is a fraction, 0.1 = 10 %)")
    if mode not in DROP_MODES:
        raise SceneError(f"unknown drop mode {mode!r}; choose one of {', '.join(DROP_MODES)}")
    n_drop = int(round(drop_rate * scene.lanes.num_lanes))
    if n_drop == 0:
        return np.zeros(0, dtype=np.int64)
    near = np.flatnonzero(drop_pool(scene, mode, future_len, radius_m, seed))
    if len(near) <= n_drop:
        return scene.lanes.lane_id[near]
    rng = np.random.default_rng([seed, zlib.crc32(scene.scenario_id.encode())])
    chosen = rng.choice(near, size=n_drop, replace=False)
    return np.sort(scene.lanes.lane_id[chosen])


def drop_map(
    scene: Scene,
    drop_rate: float,
    seed: int,
    future_len: int = 30,
    radius_m: float = DROP_RADIUS_M,
    mode: str = "near-future",
) -> Scene:
    """The scene after the map-drop protocol at ``drop_rate`` (see :func:`map_drop_lane_ids`)."""
    return without_lanes(scene, map_drop_lane_ids(scene, drop_rate, seed, future_len, radius_m, mode))


def transform_scene(scene: Scene, rotation_rad: float, translation_m: tuple[float, float]) -> Scene:
    """The scene rigidly moved: p' = R(rotation) p + t. Used by invariance tests and augmentation."""
    c, s = np.cos(rotation_rad), np.sin(rotation_rad)
    rot = np.array([[c, -s], [s, c]])
    t = np.asarray(translation_m, dtype=np.float64)

    def tf2(x: np.ndarray) -> np.ndarray:
        return x @ rot.T + t

    def tf3(x: np.ndarray) -> np.ndarray:
        out = x.copy()
        out[..., :2] = tf2(x[..., :2])
        return out

    ag = scene.agents
    v = ag.valid
    agents = dataclasses.replace(
        ag,
        position_m=np.where(v[..., None], tf2(ag.position_m), 0.0),
        velocity_mps=np.where(v[..., None], ag.velocity_mps @ rot.T, 0.0),
        heading_rad=np.where(
            v, np.arctan2(np.sin(ag.heading_rad + rotation_rad), np.cos(ag.heading_rad + rotation_rad)), 0.0
        ),
    )
    ln = scene.lanes
    lanes = dataclasses.replace(
        ln,
        centerline_m=tf2(ln.centerline_m),
        left_boundary_m=np.where(ln.left_boundary_valid[..., None], tf3(ln.left_boundary_m), 0.0),
        right_boundary_m=np.where(ln.right_boundary_valid[..., None], tf3(ln.right_boundary_m), 0.0),
    )
    ar = scene.areas
    areas = dataclasses.replace(
        ar,
        drivable_area_m=tf3(ar.drivable_area_m),
        crosswalk_edge1_m=tf3(ar.crosswalk_edge1_m),
        crosswalk_edge2_m=tf3(ar.crosswalk_edge2_m),
    )
    return scene.replace(agents=agents, lanes=lanes, areas=areas)
