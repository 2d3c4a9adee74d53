"""Lateral path anchors: road-following candidates from the lane graph, free-move K-means anchors.

Both kinds are fixed-distance paths in the agent frame: M waypoints at arc lengths
s_j = spacing * (j + 1) (60 m by default). Road-following candidates come from a depth-first
search along lane successors and change when lanes are dropped; free-move anchors are fitted
once on training paths and do not depend on the map, which is what keeps PiH robust when the
HD map is broken.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from pih.geometry import (
    Frame2D,
    _interp,
    cumulative_arc_length,
    norm_xy,
    point_to_polylines,
    sample_polyline_segments,
)
from pih.scene import LaneGraph


@dataclass(frozen=True)
class AnchorConfig:
    """Geometry of lateral paths and of the road-following search."""

    num_waypoints: int = 30  # M
    spacing_m: float = 2.0
    max_road_following: int = 16
    start_radius_m: float = 4.5  # lanes this close to the agent can start a path
    max_heading_diff_deg: float = 60.0  # ... if their direction agrees with the heading
    blend_m: float = 20.0  # paths start at the agent and converge onto their lane over this
    dedup_m: float = 1.0  # paths closer than this (mean) are the same path
    max_sequences: int = 64  # bound on the depth-first search

    @property
    def arc_lengths_m(self) -> np.ndarray:
        """[M] arc lengths of the path waypoints."""
        return self.spacing_m * (np.arange(self.num_waypoints) + 1.0)

    @property
    def length_m(self) -> float:
        return self.spacing_m * self.num_waypoints


@dataclass(frozen=True)
class RoadFollowingCandidates:
    """Up to L_r road-following paths of one scene, agent frame.

    path_m [L_r, M, 2]; real [L_r, M] (waypoint lies on a mapped lane, not the straight
    extension); valid [L_r]; lane_ids [L_r, S] the lanes each path follows (-1 padded);
    fallback: True when no lane could start a path and slot 0 holds a straight line along the
    agent's heading (so a map-only model still has one anchor).
    """

    path_m: np.ndarray
    real: np.ndarray
    valid: np.ndarray
    lane_ids: np.ndarray
    fallback: bool


@functools.lru_cache(maxsize=8)
def _arcs_and_blend(cfg: AnchorConfig) -> tuple[np.ndarray, np.ndarray, np.float64]:
    """(arc lengths [M], blend weights [M, 1], cosine of the heading limit) of a configuration."""
    s = cfg.arc_lengths_m
    w = np.clip(1.0 - s / cfg.blend_m, 0.0, 1.0)[:, None]
    s.flags.writeable = False
    w.flags.writeable = False
    return s, w, np.cos(np.deg2rad(cfg.max_heading_diff_deg))


def anchor_arc_lengths(cfg: AnchorConfig) -> np.ndarray:
    """cfg.arc_lengths_m, made once per configuration (read-only)."""
    return _arcs_and_blend(cfg)[0]


def straight_path(cfg: AnchorConfig) -> np.ndarray:
    """[M, 2] path straight along the agent's heading (+x)."""
    s = cfg.arc_lengths_m
    return np.stack([s, np.zeros_like(s)], axis=-1)


#: Up to this many candidate paths, deduplication measures every pair in one array pass.
_PAIRWISE_MAX = 16


def road_following_candidates(
    lanes: LaneGraph, frame: Frame2D, cfg: AnchorConfig, centerlines_agent: np.ndarray | None = None
) -> RoadFollowingCandidates:
    """Depth-first search along successors from the lanes under the agent (docs/design.md: anchors).

    ``centerlines_agent`` [N, C, 2] may be passed when the caller already moved the
    centrelines into the agent frame.
    """
    m, l_max = cfg.num_waypoints, cfg.max_road_following
    path_out = np.zeros((l_max, m, 2))
    real_out = np.zeros((l_max, m), dtype=bool)
    valid_out = np.zeros(l_max, dtype=bool)
    seq_len_max = 12
    lanes_out = np.full((l_max, seq_len_max), -1, dtype=np.int64)

    def fallback() -> RoadFollowingCandidates:
        path_out[0] = straight_path(cfg)
        valid_out[0] = True
        return RoadFollowingCandidates(path_out, real_out, valid_out, lanes_out, True)

    if lanes.num_lanes == 0:
        return fallback()
    cl = frame.agent_from_world(lanes.centerline_m) if centerlines_agent is None else centerlines_agent
    # Only lanes whose bounding box reaches within the start radius (plus a metre of slack) can
    # start a path: the foot-point search runs on those rows alone (it is row by row, so their
    # values are the same as on the whole map).
    reach = cfg.start_radius_m + 1.0
    # (x and y reduced one at a time: a reduction over the points axis of [N, C, 2] runs its
    # inner loop over the 2 coordinates, several times slower than these four)
    cx, cy = cl[..., 0], cl[..., 1]
    near = ((cx.min(1) <= reach) & (cx.max(1) >= -reach) & (cy.min(1) <= reach) & (cy.max(1) >= -reach)).nonzero()[0]
    dist, s_near, t_near = point_to_polylines(cl[near], np.zeros(2))
    s_query, w, cos_limit = _arcs_and_blend(cfg)  # w [M, 1]: the foot offset's weight at each waypoint
    agree = t_near[:, 0] >= cos_limit
    ok = ((dist <= cfg.start_radius_m) & agree).nonzero()[0]
    if len(ok) == 0:
        return fallback()
    ok = ok[dist[ok].argsort()]
    starts = near[ok]
    # start lane -> (foot point's arc length, tangent there, the lane's arc length at each point)
    s_starts = cumulative_arc_length(cl[starts])  # [K, C] (row by row)
    at_start = {st: (sf, tg, sa) for st, sf, tg, sa in zip(starts.tolist(), s_near[ok], t_near[ok], s_starts)}
    lengths = lanes.lane_length_m
    # Successors as rows, looked up for the lanes the search reaches only: LaneGraph.successor_index
    # of those lanes (every valid id is a lane of the graph, as LaneGraph checks).
    row_of = dict(zip(lanes.lane_id.tolist(), range(lanes.num_lanes)))
    succ_ids, succ_ok = lanes.successors.tolist(), lanes.successors_valid.tolist()
    need = cfg.length_m

    # Depth-first search: each sequence is a list of lane rows starting at a start lane.
    sequences: list[tuple[int, list[int]]] = []
    for start in starts.tolist():
        stack = [(start, [start], lengths[start] - at_start[start][0])]
        while stack and len(sequences) < cfg.max_sequences:
            lane, seq, covered = stack.pop()
            nxt = [r for r in (row_of[x] for x, ok in zip(succ_ids[lane], succ_ok[lane]) if ok) if r not in seq]
            if covered >= need or not nxt or len(seq) >= seq_len_max:
                sequences.append((start, seq))
                continue
            for x in reversed(nxt):
                stack.append((x, seq + [x], covered + lengths[x]))

    # start lane -> (foot point, rest of the lane, the foot point's fading offset w * foot)
    heads: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    arr = np.empty((len(sequences), m, 2))  # [S, M, 2] every sequence's path
    reals = np.empty((len(sequences), m), dtype=bool)  # [S, M]
    for k, (st, seq) in enumerate(sequences):
        # Polyline: the start lane from the agent's foot point on, then whole successors.
        if st not in heads:
            first = cl[st]
            sf, _, s_first = at_start[st]
            foot = np.array([_interp(sf, s_first, first[:, 0]), _interp(sf, s_first, first[:, 1])])
            heads[st] = (foot, first[s_first > sf + 1e-6], w * foot[None])
        foot_xy, rest, offset = heads[st]
        poly = np.concatenate([foot_xy[None], rest, *(cl[x][1:] for x in seq[1:])], axis=0)
        if len(poly) < 2:
            poly = np.stack([foot_xy, foot_xy + at_start[st][1]])
        diffs = poly[1:] - poly[:-1]
        pts, reals[k] = sample_polyline_segments(poly, s_query, diffs, norm_xy(diffs))
        # Start at the agent: the foot point's offset from the agent fades out over blend_m (w).
        np.subtract(pts, offset, out=arr[k])

    # Deduplicate near-identical paths, keep the first (nearest start lane, DFS order): the mean
    # waypoint distance of every pair at once (each row the same sums as one row at a time) while
    # the pairs are few, else one path at a time.
    kept: list[int] = []
    n_seq = len(arr)
    # [S][S] as Python floats (np.mean's sums: add.reduce, then the division by M)
    pair_d = (np.add.reduce(norm_xy(arr[:, None] - arr[None]), -1) / m).tolist() if 1 < n_seq <= _PAIRWISE_MAX else None
    for i in range(n_seq):
        if len(kept) >= l_max:
            break
        if kept:
            d = [pair_d[j][i] for j in kept] if pair_d is not None else None
            if d is None or any(x != x for x in d):  # no table, or a NaN: np.min decides as before
                near_dup = norm_xy(arr[kept] - arr[i][None]).mean(-1).min() < cfg.dedup_m
            else:  # no NaN: the smallest is below the limit iff one is
                near_dup = any(x < cfg.dedup_m for x in d)
            if near_dup:
                continue
        kept.append(i)
    n_kept = len(kept)
    path_out[:n_kept] = arr[kept]
    real_out[:n_kept] = reals[kept]
    valid_out[:n_kept] = True
    for slot, i in enumerate(kept):
        ids = lanes.lane_id[sequences[i][1]]
        lanes_out[slot, : len(ids)] = ids
    return RoadFollowingCandidates(path_out, real_out, valid_out, lanes_out, False)


# ------------------------------------------------------------------------ free-move anchors


def fit_free_move_anchors(paths_m: np.ndarray, num_anchors: int = 64, seed: int = 0) -> np.ndarray:
    """K-means (scikit-learn) over ground-truth paths [S, M, 2] in the agent frame -> [K, M, 2].

    Paths must already be resampled at the anchor arc lengths (see features.gt_path); callers
    pass only moving agents' paths (a standing agent has no path).
    """
    from sklearn.cluster import KMeans

    if paths_m.ndim != 3 or paths_m.shape[-1] != 2:
        raise ValueError(f"paths must be [S, M, 2], got {paths_m.shape}")
    if len(paths_m) < num_anchors:
        raise ValueError(f"need at least {num_anchors} paths to fit {num_anchors} anchors, got {len(paths_m)}")
    flat = paths_m.reshape(len(paths_m), -1)
    km = KMeans(n_clusters=num_anchors, n_init=4, random_state=seed).fit(flat)
    centres = km.cluster_centers_.reshape(num_anchors, paths_m.shape[1], 2)
    # Order by lateral end position (left to right) so anchor indices read sensibly in the UI.
    order = np.lexsort((centres[:, -1, 0], -centres[:, -1, 1]))
    return centres[order].astype(np.float32)
