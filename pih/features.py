"""Scene -> model inputs and ground truth, in the focal agent's frame (docs/design.md: Inputs, Labels).

Pure functions of a Scene: no model code, no I/O. Dimension legend: B batch, A agents,
T observed steps, F future steps, P neighbours (P_obs), R road segments (P_road), D points per
segment, L lateral anchors, M waypoints per path.

Feature layouts are named (AGENT_FEATURES, ROAD_FEATURES); code that needs a channel asks for
it by name through ``AGENT_INDEX`` / ``ROAD_INDEX``, never by a bare slice.
"""

from __future__ import annotations

import functools
import math
import weakref
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # torch is imported inside the functions that build tensors: a reader/featuriser
    import torch  # process (a forked `pih eval` worker) never pays for importing it

from pih.anchors import AnchorConfig, RoadFollowingCandidates, anchor_arc_lengths, road_following_candidates
from pih.errors import SceneError
from pih.geometry import (
    Frame2D,
    batched_interp_polylines,
    norm_xy,
    sample_at_arc_lengths,
    sample_polyline_segments,
    wrap_angle,
)
from pih.kinematics import smoothed_kinematics
from pih.scene import LANE_TYPES, LaneGraph, Scene

AGENT_TYPE_GROUPS: dict[str, int] = {
    "vehicle": 0,
    "bus": 1,
    "pedestrian": 2,
    "cyclist": 3,
    "motorcyclist": 3,
    "riderless_bicycle": 3,
    "static": 4,
    "background": 4,
    "construction": 4,
    "unknown": 4,
}
NUM_TYPE_GROUPS = 5
AGENT_FEATURES: tuple[str, ...] = (
    "x",
    "y",
    "vx",
    "vy",
    "ax",
    "ay",
    "cos_yaw",
    "sin_yaw",
    "valid",
    "type_vehicle",
    "type_bus",
    "type_pedestrian",
    "type_cyclist",
    "type_other",
)
ROAD_FEATURES: tuple[str, ...] = (
    "x",
    "y",
    "dir_x",
    "dir_y",
    "is_intersection",
    "turn_left",
    "turn_straight",
    "turn_right",
    "lane_vehicle",
    "lane_bike",
    "lane_bus",
)
AGENT_INDEX = {n: i for i, n in enumerate(AGENT_FEATURES)}
ROAD_INDEX = {n: i for i, n in enumerate(ROAD_FEATURES)}
TURN_THRESHOLD_RAD = np.deg2rad(30.0)
DT_S = 0.1
_TYPE_ONE_HOT = np.eye(NUM_TYPE_GROUPS)  # row g: the one-hot of type group g (read-only)
_TYPE_ONE_HOT.flags.writeable = False


@dataclass(frozen=True)
class FeatureConfig:
    """Input window and tensor sizes (paper §3.1, §5.3). Saved inside every checkpoint."""

    obs_steps: int = 20  # T
    future_steps: int = 30  # F
    num_neighbours: int = 32  # P_obs
    num_road_segments: int = 128  # P_road
    road_points: int = 10  # D
    road_piece_m: float = 20.0  # lanes are split into pieces at most this long
    road_radius_m: float = 100.0
    standing_path_m: float = 2.0  # a ground-truth path shorter than this is "standing"
    anchors: AnchorConfig = field(default_factory=AnchorConfig)


@dataclass(frozen=True)
class SceneFeatures:
    """Model inputs (and, when the scene has a future, ground truth) for one focal agent.

    origin_m [2], yaw_rad: agent_from_world (origin at the focal agent's current position, +x
    along its current heading).
    x_tar [T, I_A], x_tar_valid [T]; x_obs [P, T, I_A], x_obs_valid [P, T], obs_agent_index [P]
    (row in scene.agents, -1 pad); x_road [R, D, I_R], x_road_valid [R, D], road_lane_id [R]
    (-1 pad); road_paths [L_r, M, 2], road_paths_valid [L_r], road_paths_real [L_r, M],
    road_path_lane_ids [L_r, S], road_fallback.
    Ground truth (has_future): future_xy [F, 2], future_valid [F], gt_path [M, 2], gt_path_real
    [M] (waypoint reached by the ground truth), standing (no path: lateral terms masked).
    """

    origin_m: np.ndarray
    yaw_rad: float
    x_tar: np.ndarray
    x_tar_valid: np.ndarray
    x_obs: np.ndarray
    x_obs_valid: np.ndarray
    obs_agent_index: np.ndarray
    x_road: np.ndarray
    x_road_valid: np.ndarray
    road_lane_id: np.ndarray
    road_paths: np.ndarray
    road_paths_valid: np.ndarray
    road_paths_real: np.ndarray
    road_path_lane_ids: np.ndarray
    road_fallback: bool
    has_future: bool
    future_xy: np.ndarray
    future_valid: np.ndarray
    gt_path: np.ndarray
    gt_path_real: np.ndarray
    standing: bool

    @property
    def frame(self) -> Frame2D:
        return Frame2D(self.origin_m, self.yaw_rad)


# ----------------------------------------------------------------------------- agents


def agent_features(
    scene: Scene, agent_rows: np.ndarray, frame: Frame2D, steps: np.ndarray, steps_ok: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """[A, T, I_A] features of the given agents over ``steps`` in the agent frame, and [A, T] valid.

    ``steps_ok`` [T] is False for steps before the scene starts (left padding).
    """
    ag = scene.agents
    st = np.where(steps_ok, steps, 0)
    rows = agent_rows[:, None]
    valid = ag.valid[rows, st] & steps_ok  # [A, T]
    pos = frame.agent_from_world(ag.position_m[rows, st])  # [A, T, 2]
    # Velocity and acceleration from the observed positions themselves (never the stored velocity,
    # which a source may have computed with later samples), smoothed over 0.3 s of the past.
    vel, acc = smoothed_kinematics(pos, valid, DT_S)  # [A, T, 2] each
    yaw = ag.heading_rad[rows, st] - frame.yaw_rad
    types = [AGENT_TYPE_GROUPS[t] for t in ag.object_type[agent_rows].tolist()]
    # Each channel cast into its float32 slot (the values the float64 concatenation had), then
    # every invalid step zeroed: the result of np.where(valid, feats, 0.0).astype(float32).
    feats = np.empty(valid.shape + (len(AGENT_FEATURES),), dtype=np.float32)
    feats[..., 0:2] = pos
    feats[..., 2:4] = vel
    feats[..., 4:6] = acc
    feats[..., 6] = np.cos(yaw)
    feats[..., 7] = np.sin(yaw)
    feats[..., 8] = valid
    feats[..., 9:] = _TYPE_ONE_HOT[types][:, None]
    feats[~valid] = 0.0
    return feats, valid


# ------------------------------------------------------------------------------- roads


@dataclass(frozen=True)
class LanePieces:
    """Lanes split into pieces of at most road_piece_m, each resampled to D points (world frame).

    points_m [Q, D, 2]; lane_row [Q] row of its lane; attributes [Q, 7] (is_intersection, turn
    one-hot, lane-type one-hot) constant along a piece.
    """

    points_m: np.ndarray
    lane_row: np.ndarray
    attributes: np.ndarray


_PIECES_CACHE: weakref.WeakKeyDictionary[LaneGraph, dict] = weakref.WeakKeyDictionary()


def lane_turn_direction(centerlines_m: np.ndarray) -> np.ndarray:
    """[N] turn of each lane from its geometry: 0 left, 1 straight, 2 right (heading change
    between the first and last centreline segment beyond +-30 degrees)."""
    d0 = centerlines_m[:, 1] - centerlines_m[:, 0]
    d1 = centerlines_m[:, -1] - centerlines_m[:, -2]
    change = wrap_angle(np.arctan2(d1[:, 1], d1[:, 0]) - np.arctan2(d0[:, 1], d0[:, 0]))
    return np.where(change > TURN_THRESHOLD_RAD, 0, np.where(change < -TURN_THRESHOLD_RAD, 2, 1))


_LANE_TYPE_ARRAY = np.array(LANE_TYPES)
_TURNS = np.arange(3)  # lane_turn_direction's values: 0 left, 1 straight, 2 right


@functools.lru_cache(maxsize=8)
def _unit_steps(points: int) -> np.ndarray:
    """np.linspace(0, 1, points), made once per size (read-only)."""
    out = np.linspace(0.0, 1.0, points)
    out.flags.writeable = False
    return out


def lane_pieces(lanes: LaneGraph, piece_m: float, points: int) -> LanePieces:
    """World-frame lane pieces of a graph; cached per graph object (the viewer re-predicts often)."""
    key = (piece_m, points)
    per_graph = _PIECES_CACHE.setdefault(lanes, {})
    if key in per_graph:
        return per_graph[key]
    n = lanes.num_lanes
    length = lanes.lane_length_m  # [N]
    n_pieces = np.maximum(1, np.ceil(length / piece_m - 1e-6)).astype(np.int64)  # [N]
    lane_row = np.arange(n).repeat(n_pieces)  # [Q]
    piece_k = np.arange(len(lane_row)) - (n_pieces.cumsum() - n_pieces).repeat(n_pieces)
    piece_len = (length / n_pieces)[lane_row]  # [Q]
    frac = _unit_steps(points)  # [D]
    s = (piece_k[:, None] + frac[None]) * piece_len[:, None]  # [Q, D]
    owner = lane_row.repeat(points)
    pts = batched_interp_polylines(lanes.centerline_m, s.reshape(-1), owner).reshape(len(lane_row), points, 2)
    # Per lane [N, 7]: is_intersection, turn one-hot, lane-type one-hot (exact 0/1 floats, as
    # np.eye rows are), then one row per piece. Every lane type is one of LANE_TYPES (LaneGraph
    # checks), so the comparison with each type is the one-hot of its index.
    table = np.empty((n, 1 + 3 + len(LANE_TYPES)))
    table[:, 0] = lanes.is_intersection
    if n:
        table[:, 1:4] = lane_turn_direction(lanes.centerline_m)[:, None] == _TURNS
        table[:, 4:] = lanes.lane_type[:, None] == _LANE_TYPE_ARRAY
    attrs = table[lane_row]
    out = LanePieces(points_m=pts, lane_row=lane_row, attributes=attrs)
    per_graph[key] = out
    return out


def _gradient_axis1(p: np.ndarray) -> np.ndarray:
    """np.gradient(p, axis=1) (unit spacing, first-order edges) bit for bit, in fewer numpy calls."""
    if p.shape[1] < 2:
        return np.gradient(p, axis=1)  # raises as numpy does
    out = np.empty_like(p)
    out[:, 1:-1] = (p[:, 2:] - p[:, :-2]) / 2.0
    out[:, 0] = p[:, 1] - p[:, 0]
    out[:, -1] = p[:, -1] - p[:, -2]
    return out


def road_features(lanes: LaneGraph, frame: Frame2D, cfg: FeatureConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """([R, D, I_R] features, [R, D] valid, [R] lane id) of the R nearest pieces within range."""
    r, d = cfg.num_road_segments, cfg.road_points
    x = np.zeros((r, d, len(ROAD_FEATURES)), dtype=np.float32)
    valid = np.zeros((r, d), dtype=bool)
    lane_id = np.full(r, -1, dtype=np.int64)
    if lanes.num_lanes == 0:
        return x, valid, lane_id
    pieces = lane_pieces(lanes, cfg.road_piece_m, d)
    pts = frame.agent_from_world(pieces.points_m)  # [Q, D, 2]
    dist = norm_xy(pts).min(-1)  # [Q]
    near = (dist <= cfg.road_radius_m).nonzero()[0]  # (np.flatnonzero of a 1-D mask)
    if len(near) > r:
        near = near[np.argpartition(dist[near], r - 1)[:r]]
    near = near[dist[near].argsort(kind="stable")]
    k = len(near)
    p = pts[near]  # [k, D, 2]
    direc = _gradient_axis1(p)
    direc /= np.maximum(norm_xy(direc)[..., None], 1e-9)
    # Each channel cast into its float32 slot: the values of the float64 concatenation, cast.
    xk = x[:k]
    xk[..., 0:2] = p
    xk[..., 2:4] = direc
    xk[..., 4:] = pieces.attributes[near][:, None]
    valid[:k] = True
    lane_id[:k] = lanes.lane_id[pieces.lane_row[near]]
    return x, valid, lane_id


# --------------------------------------------------------------------------- ground truth


def distance_gated(points: np.ndarray, min_step_m: float = 0.5) -> np.ndarray:
    """Drop points closer than ``min_step_m`` to the last kept one, so that observation noise of
    a slow or standing agent does not add arc length to its path."""
    if not math.isfinite(min_step_m):
        # NaN would keep every point (no comparison with it holds) and inf only the ends.
        raise ValueError(f"min_step_m must be a finite distance, got {min_step_m}")
    d = points[1:] - points[:-1]  # np.diff(points, axis=0)
    step = np.hypot(d[:, 0], d[:, 1])  # [P-1] distance of each point to the one before
    # Up to the first short step every point is kept (each is measured from its kept predecessor);
    # only the rest needs the point-by-point walk, on Python floats (the same differences, and
    # np.hypot on them, as on the array rows, without an array per step).
    short = (step < min_step_m).nonzero()[0]
    first = int(short[0]) + 1 if len(short) else len(points)
    kept = list(range(first))
    xy = points.tolist()
    hypot = np.hypot
    kx, ky = xy[first - 1]
    # hypot(dx, dy) >= min_step_m decided on dx*dx + dy*dy where that is a billionth away from
    # min_step_m**2 (far beyond either one's rounding error; overflow and underflow agree);
    # np.hypot itself, a call per point, only in between, for a NaN, and for a step of 0 or less.
    m2 = min_step_m * min_step_m
    hi, lo = (m2 * (1 + 1e-9), m2 * (1 - 1e-9)) if min_step_m > 0 else (math.inf, -math.inf)
    for j in range(first, len(xy)):
        px, py = xy[j]
        dx, dy = px - kx, py - ky
        d2 = dx * dx + dy * dy
        if d2 > hi or (not d2 < lo and hypot(dx, dy) >= min_step_m):
            kept.append(j)
            kx, ky = px, py
    lx, ly = xy[-1]
    if len(kept) == 1 or hypot(lx - kx, ly - ky) > 1e-9:
        kept.append(len(xy) - 1)
    return points[kept]


def gt_path(future_xy: np.ndarray, future_valid: np.ndarray, cfg: FeatureConfig) -> tuple[np.ndarray, np.ndarray, bool]:
    """Fixed-distance ground-truth path from the agent's (origin) future positions.

    Returns (path [M, 2], real [M], standing). Past the ground truth's length the path is
    extended straight along its last direction (real = False there). A standing agent (path
    shorter than standing_path_m) gets a straight path along its heading and no real waypoint.
    """
    s = anchor_arc_lengths(cfg.anchors)
    pts = np.concatenate([np.zeros((1, 2)), future_xy[future_valid]], axis=0)
    poly = distance_gated(pts)
    if len(poly) < 2:
        total = 0.0
    else:
        diffs = poly[1:] - poly[:-1]  # np.diff(poly, axis=0)
        lengths = norm_xy(diffs)
        total = float(lengths.sum())
    if total < cfg.standing_path_m:
        return np.stack([s, np.zeros_like(s)], -1), np.zeros(len(s), dtype=bool), True
    if len(poly) < 2:  # only with standing_path_m <= 0: one point, sampled as such
        return (*sample_at_arc_lengths(poly, s), False)
    path, real = sample_polyline_segments(poly, s, diffs, lengths)  # the segments measured once
    return path, real, False


# ---------------------------------------------------------------------------- the builder


def scene_features(scene: Scene, cfg: FeatureConfig = FeatureConfig(), with_future: bool = True) -> SceneFeatures:
    """All model inputs (and ground truth) of the scene's focal agent at its current step."""
    ag = scene.agents
    cur = scene.current_step
    f = scene.focal_index
    frame = Frame2D(ag.position_m[f, cur], ag.heading_rad[f, cur])
    steps = np.arange(cur - cfg.obs_steps + 1, cur + 1)
    steps_ok = steps >= 0

    # Neighbours: the P nearest other agents valid at the current step.
    others = (ag.valid[:, cur] & (np.arange(ag.num_agents) != f)).nonzero()[0]
    dist = norm_xy(ag.position_m[others, cur] - ag.position_m[f, cur])
    others = others[dist.argsort(kind="stable")][: cfg.num_neighbours]
    # The target and its neighbours in one pass (rows are independent: the same values as one
    # pass each, in half the numpy calls).
    feats, feats_valid = agent_features(scene, np.concatenate([[f], others]), frame, steps, steps_ok)  # [1+k, T, I_A]
    x_tar, x_tar_valid = feats[:1], feats_valid[:1]
    p = cfg.num_neighbours
    x_obs = np.zeros((p, cfg.obs_steps, len(AGENT_FEATURES)), dtype=np.float32)
    x_obs_valid = np.zeros((p, cfg.obs_steps), dtype=bool)
    obs_index = np.full(p, -1, dtype=np.int64)
    if len(others):
        x_obs[: len(others)], x_obs_valid[: len(others)] = feats[1:], feats_valid[1:]
        obs_index[: len(others)] = others

    x_road, x_road_valid, road_lane_id = road_features(scene.lanes, frame, cfg)
    rf: RoadFollowingCandidates = road_following_candidates(scene.lanes, frame, cfg.anchors)

    m = cfg.anchors.num_waypoints
    fut_steps = np.arange(cur + 1, cur + 1 + cfg.future_steps)
    has_future = with_future and fut_steps[-1] < scene.num_timesteps
    future_xy = np.zeros((cfg.future_steps, 2))
    future_valid = np.zeros(cfg.future_steps, dtype=bool)
    path = np.zeros((m, 2))
    path_real = np.zeros(m, dtype=bool)
    standing = False
    if has_future:
        future_valid = ag.valid[f, fut_steps].copy()
        future_xy = np.where(future_valid[:, None], frame.agent_from_world(ag.position_m[f, fut_steps]), 0.0)
        if not future_valid[-1]:
            raise SceneError(f"focal track {scene.focal_track_id} is not valid at the last future step")
        path, path_real, standing = gt_path(future_xy, future_valid, cfg)

    return SceneFeatures(
        origin_m=frame.origin_m,
        yaw_rad=frame.yaw_rad,
        x_tar=x_tar[0],
        x_tar_valid=x_tar_valid[0],
        x_obs=x_obs,
        x_obs_valid=x_obs_valid,
        obs_agent_index=obs_index,
        x_road=x_road,
        x_road_valid=x_road_valid,
        road_lane_id=road_lane_id,
        road_paths=rf.path_m.astype(np.float32),
        road_paths_valid=rf.valid,
        road_paths_real=rf.real,
        road_path_lane_ids=rf.lane_ids,
        road_fallback=rf.fallback,
        has_future=has_future,
        future_xy=future_xy.astype(np.float32),
        future_valid=future_valid,
        gt_path=path.astype(np.float32),
        gt_path_real=path_real,
        standing=standing,
    )


# ------------------------------------------------------------------------------- batching


@dataclass
class PiHBatch:
    """A batch of model inputs as tensors (the fields of SceneFeatures that the network reads).

    x_tar [B, T, I_A], x_tar_valid [B, T]; x_obs [B, P, T, I_A], x_obs_valid [B, P, T];
    x_road [B, R, D, I_R], x_road_valid [B, R, D]; road_paths [B, L_r, M, 2],
    road_paths_valid [B, L_r]; future_xy [B, F, 2], future_valid [B, F]; gt_path [B, M, 2],
    gt_path_real [B, M]; standing [B]; has_future [B].
    """

    x_tar: torch.Tensor
    x_tar_valid: torch.Tensor
    x_obs: torch.Tensor
    x_obs_valid: torch.Tensor
    x_road: torch.Tensor
    x_road_valid: torch.Tensor
    road_paths: torch.Tensor
    road_paths_valid: torch.Tensor
    future_xy: torch.Tensor
    future_valid: torch.Tensor
    gt_path: torch.Tensor
    gt_path_real: torch.Tensor
    standing: torch.Tensor
    has_future: torch.Tensor

    @property
    def batch_size(self) -> int:
        return self.x_tar.shape[0]

    def to(self, device: torch.device | str) -> PiHBatch:
        return PiHBatch(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})


BATCH_FIELDS = tuple(f.name for f in fields(PiHBatch))


def collate(items: list[SceneFeatures]) -> PiHBatch:
    """Stack per-scene features into a PiHBatch (all per-scene arrays share their shapes)."""
    import torch

    out = {}
    for name in BATCH_FIELDS:
        arr = np.stack([np.asarray(getattr(x, name)) for x in items])
        # np.stack made a fresh array: no second copy when it is float32 already
        out[name] = torch.from_numpy(arr.astype(np.float32, copy=False) if arr.dtype.kind == "f" else arr)
    return PiHBatch(**out)


def batch_from_arrays(arrays: dict[str, np.ndarray], index: np.ndarray | slice) -> PiHBatch:
    """A PiHBatch from a feature cache (dict of stacked arrays) at ``index``."""
    import torch

    return PiHBatch(**{n: torch.from_numpy(np.array(arrays[n][index])) for n in BATCH_FIELDS})  # copies: writable


def recompute_kinematics(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Agent features [..., T, I_A] with vx, vy, ax, ay rebuilt from their x, y channels by the
    current rule (:func:`pih.kinematics.smoothed_kinematics`): upgrades a cache in place of
    re-reading every scene (positions, not kinematics, are what a cache stores faithfully)."""
    xi, yi = AGENT_INDEX["x"], AGENT_INDEX["y"]
    vel, acc = smoothed_kinematics(x[..., [xi, yi]].astype(np.float64), valid, DT_S)
    out = np.array(x, copy=True)
    out[..., AGENT_INDEX["vx"]], out[..., AGENT_INDEX["vy"]] = vel[..., 0], vel[..., 1]
    out[..., AGENT_INDEX["ax"]], out[..., AGENT_INDEX["ay"]] = acc[..., 0], acc[..., 1]
    return np.where(valid[..., None], out, 0.0).astype(x.dtype)
