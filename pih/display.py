"""World-frame geometry of a scene and of every stage of a prediction, for drawing.

The viewer (viser) and the recorder (rerun) both draw from these plain numpy structures, so
neither knows the network's internals nor re-runs a stage: they read a Scene and a
Prediction (features + PiHOutput) only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pih.metrics import MetricAccumulator
from pih.predictor import Prediction
from pih.scene import Scene, unpad

#: Box size (length, width) of agents whose size the data does not give, by object type.
DEFAULT_SIZE_M: dict[str, tuple[float, float]] = {
    "vehicle": (4.6, 1.9), "bus": (12.0, 2.6), "pedestrian": (0.6, 0.6), "cyclist": (1.8, 0.7),
    "motorcyclist": (2.1, 0.8), "riderless_bicycle": (1.8, 0.6), "static": (1.0, 1.0),
    "background": (1.0, 1.0), "construction": (0.6, 0.6), "unknown": (1.0, 1.0),
}


@dataclass(frozen=True)
class MapGeometry:
    """lane_id [N]; centerline_m [N, C, 2]; left/right boundaries (lists of [P_i, 2]);
    is_intersection [N]; drivable areas and crosswalk polygons (lists of [P_i, 2])."""

    lane_id: np.ndarray
    centerline_m: np.ndarray
    left_boundaries: list[np.ndarray]
    right_boundaries: list[np.ndarray]
    is_intersection: np.ndarray
    drivable_areas: list[np.ndarray]
    crosswalks: list[np.ndarray]


def map_geometry(scene: Scene) -> MapGeometry:
    ln, ar = scene.lanes, scene.areas
    cross = [np.concatenate([e1[:, :2], e2[::-1, :2]]) for e1, e2 in zip(
        unpad(ar.crosswalk_edge1_m, ar.crosswalk_edge1_valid), unpad(ar.crosswalk_edge2_m, ar.crosswalk_edge2_valid))]
    return MapGeometry(
        lane_id=ln.lane_id, centerline_m=ln.centerline_m,
        left_boundaries=[b[:, :2] for b in unpad(ln.left_boundary_m, ln.left_boundary_valid)],
        right_boundaries=[b[:, :2] for b in unpad(ln.right_boundary_m, ln.right_boundary_valid)],
        is_intersection=ln.is_intersection,
        drivable_areas=[b[:, :2] for b in unpad(ar.drivable_area_m, ar.drivable_area_valid)],
        crosswalks=cross,
    )


@dataclass(frozen=True)
class AgentBoxes:
    """Agents present at one timestep: track_id [A'], object_type [A'], center_m [A', 2],
    yaw_rad [A'], size_m [A', 2] (length, width; defaults where unknown), is_focal [A']."""

    track_id: np.ndarray
    object_type: np.ndarray
    center_m: np.ndarray
    yaw_rad: np.ndarray
    size_m: np.ndarray
    is_focal: np.ndarray

    def corners_m(self) -> np.ndarray:
        """[A', 4, 2] box corners (front-left, front-right, rear-right, rear-left)."""
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        fwd = np.stack([c, s], -1) * (self.size_m[:, :1] / 2)
        left = np.stack([-s, c], -1) * (self.size_m[:, 1:] / 2)
        ctr = self.center_m
        return np.stack([ctr + fwd + left, ctr + fwd - left, ctr - fwd - left, ctr - fwd + left], 1)


def agent_boxes(scene: Scene, step: int | None = None) -> AgentBoxes:
    """Boxes of the agents valid at ``step`` (default: the current step)."""
    t = scene.current_step if step is None else step
    ag = scene.agents
    rows = np.flatnonzero(ag.valid[:, t])
    size = ag.size_m[rows].astype(np.float64).copy()
    unknown = ~np.isfinite(size).all(-1)
    if unknown.any():
        size[unknown] = np.array([DEFAULT_SIZE_M[str(x)] for x in ag.object_type[rows][unknown]])
    return AgentBoxes(track_id=ag.track_id[rows], object_type=ag.object_type[rows], center_m=ag.position_m[rows, t],
                      yaw_rad=ag.heading_rad[rows, t], size_m=size, is_focal=rows == scene.focal_index)


def agent_histories(scene: Scene, obs_steps: int = 20) -> list[tuple[str, np.ndarray, bool]]:
    """(track id, observed positions [T_i, 2], is_focal) of agents with >= 2 observed points."""
    ag = scene.agents
    lo = max(0, scene.num_observed - obs_steps)
    out = []
    for a in range(ag.num_agents):
        v = ag.valid[a, lo : scene.num_observed]
        if v.sum() >= 2:
            out.append((str(ag.track_id[a]), ag.position_m[a, lo : scene.num_observed][v], a == scene.focal_index))
    return out


def focal_future(scene: Scene, future_steps: int = 30) -> np.ndarray:
    """[F', 2] ground-truth future of the focal agent (valid steps only, world frame)."""
    steps = scene.future_steps(future_steps)
    v = scene.agents.valid[scene.focal_index, steps]
    return scene.agents.position_m[scene.focal_index, steps][v]


@dataclass(frozen=True)
class StageGeometry:
    """Every stage of one prediction in the world frame (Lb shown paths, Mb goals each).

    road_anchors [R', M, 2] with road_anchor_prob [R'] and road_anchor_lanes [R', S] (-1 pad);
    free_anchors [Kf, M, 2] with free_anchor_prob [Kf]; paths [Lb', M, 2] with path_prob [Lb'],
    path_is_road [Lb']; goal_points [Lb', G, 2] with goal_prob [Lb', G] (p(g|P)); decoded
    [N', F, 2] with decoded_prob [N'] (joint) and decoded_cluster [N']; trajectories
    [K', F, 2] with scores [K']. Primes: only valid entries are kept.
    """

    road_anchors: np.ndarray
    road_anchor_prob: np.ndarray
    road_anchor_lanes: np.ndarray
    free_anchors: np.ndarray
    free_anchor_prob: np.ndarray
    paths: np.ndarray
    path_prob: np.ndarray
    path_is_road: np.ndarray
    goal_points: np.ndarray
    goal_prob: np.ndarray
    decoded: np.ndarray
    decoded_prob: np.ndarray
    decoded_cluster: np.ndarray
    trajectories: np.ndarray
    scores: np.ndarray


def stage_geometry(pred: Prediction) -> StageGeometry:
    """World-frame geometry of every stage of ``pred`` (batch item 0)."""
    o = {k: v[0] for k, v in pred.output.numpy().items()}
    w = pred.to_world
    is_road = o["anchor_is_road"].astype(bool)
    valid = o["anchor_valid"].astype(bool)
    road = valid & is_road
    free = valid & ~is_road
    n_road = int(is_road.sum())
    lanes = pred.features.road_path_lane_ids[: n_road][road[:n_road]] if n_road else np.zeros((0, 1), np.int64)
    pv = o["path_valid"].astype(bool)
    idx = o["path_index"][pv]
    mv = o["mode_valid"].reshape(-1).astype(bool)
    f = o["decoded"].shape[-2]
    tv = o["trajectory_valid"].astype(bool)
    return StageGeometry(
        road_anchors=w(o["anchors"][road]), road_anchor_prob=o["lateral_prob"][road] if len(o["lateral_prob"]) else np.zeros(0),
        road_anchor_lanes=lanes,
        free_anchors=w(o["anchors"][free]), free_anchor_prob=o["lateral_prob"][free] if len(o["lateral_prob"]) else np.zeros(0),
        paths=w(o["path_xy"][pv]) if len(o["lateral_prob"]) else np.zeros((0, o["path_xy"].shape[1], 2)),
        path_prob=o["path_prob"][pv] if len(o["lateral_prob"]) else np.zeros(0),
        path_is_road=is_road[idx] if len(o["lateral_prob"]) else np.zeros(0, bool),
        goal_points=w(o["goal_candidates"][pv] + o["goal_offset"][pv]), goal_prob=o["goal_prob"][pv],
        decoded=w(o["decoded"].reshape(-1, f, 2)[mv]), decoded_prob=o["joint_prob"].reshape(-1)[mv],
        decoded_cluster=o["assignment"][mv],
        trajectories=w(o["trajectories"][tv]), scores=o["scores"][tv],
    )


def scene_metrics(pred: Prediction) -> dict | None:
    """This scene's metrics (the `pih eval` summary of one scene), or None without a future."""
    f = pred.features
    if not f.has_future:
        return None
    o = pred.output
    acc = MetricAccumulator(k=o.trajectories.shape[1])
    acc.add(o.trajectories.numpy().astype(np.float64), o.scores.numpy(), o.trajectory_valid.numpy(),
            f.future_xy[None].astype(np.float64), f.future_valid[None])
    return acc.summary()
