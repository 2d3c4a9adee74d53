"""World-frame geometry of a scene and of every stage of a prediction, for drawing, and what
the viewer (viser) and the recorder (rerun) share about drawing it.

Both draw from these plain numpy structures, so neither knows the network's internals nor
re-runs a stage: they read a Scene and a Prediction (features + PiHOutput) only. Shared here, so
that the two never disagree:

* :data:`LAYERS`, the registry of layers (key, checkbox label, default, model stage, viewer
  node, recorder entity). The viewer attaches a drawer to each key (``viewer/layers.py``), the
  recorder a logger (``pih/record.py``); a test checks that every layer has both.
* the palette (one colour per thing) and :data:`Z`, the draw order (bottom to top).

Adding a layer: one :class:`Layer` entry here, one ``@drawer`` in viewer/layers.py, one
``@logger`` in pih/record.py (and a colour and a :data:`Z` slot here if it needs new ones).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pih.metrics import MetricAccumulator
from pih.predictor import Prediction
from pih.scene import Scene, unpad

# ------------------------------------------------------------------------------ palette (uint8 RGB)
# One palette for the viewer and the recorder: the same thing has the same colour in both.

BACKGROUND = (250, 250, 250)
DRIVABLE = (226, 228, 233)
CROSSWALK = (196, 200, 216)
LANE_BOUNDARY = (168, 172, 182)
LANE_CENTRE = (120, 126, 140)
LANE_CENTRE_INTERSECTION = (150, 138, 118)
LANE_DROPPED = (226, 74, 74)
AGENT = (92, 96, 110)
FOCAL = (24, 96, 226)  # the target agent (its box, history): blue
HISTORY = (150, 154, 166)
FUTURE_GT = (210, 36, 150)  # the target's ground-truth future: pink
FUTURE_OTHER = (120, 124, 136)  # other agents' ground-truth futures (recorder only)
ROAD_ANCHOR = (126, 82, 196)
FREE_ANCHOR = (150, 176, 208)
FULL = (22, 160, 72)  # full PiH final trajectories: green
COMPARE = (255, 130, 14)  # road-following-only model: orange
#: Categorical palette (tab10 without green/orange, which belong to the two models).
CLUSTER_PALETTE = np.array(
    [
        (31, 119, 180),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
        (188, 189, 34),
        (23, 190, 207),
        (57, 59, 121),
        (132, 60, 57),
        (99, 121, 57),
        (123, 65, 115),
    ],
    dtype=np.uint8,
)
#: Sequential map for probabilities on a light background (YlOrRd-like: pale -> dark red).
_PROB_STOPS = np.array([(254, 217, 118), (253, 141, 60), (240, 59, 32), (189, 0, 38), (110, 0, 50)], dtype=np.float64)

#: Draw order, bottom to top, as the viewer's z (m) of each thing: a few cm apart so that
#: overlapping flat layers never z-fight. The recorder logs the rank (:func:`draw_order`).
Z: dict[str, float] = {
    "drivable": -0.06,
    "crosswalks": -0.04,
    "lane_boundaries": 0.0,
    "lanes": 0.01,
    "lanes_dropped": 0.02,
    "history": 0.05,
    "agents_fill": 0.07,
    "agents": 0.08,
    "free_anchors": 0.10,
    "road_anchors": 0.12,
    "paths": 0.16,
    "decoded": 0.20,
    "clusters": 0.22,
    "goals": 0.24,
    "compare": 0.30,
    "final": 0.32,
    "target_outline": 0.34,  # the target's box again, above every prediction (scrubbed frames)
    "future_gt": 0.36,
    "lane_ids": 0.4,
    "labels": 0.5,
}
_RANK = {k: float(i) for i, k in enumerate(sorted(Z, key=Z.__getitem__))}


def draw_order(name: str) -> float:
    """Rerun ``draw_order`` of a thing of :data:`Z` (higher on top, the viewer's order)."""
    return _RANK[name]


def prob_colors(p: np.ndarray, vmax: float | None = None) -> np.ndarray:
    """[N] probabilities -> [N, 3] uint8, scaled by ``vmax`` (default: the largest value)."""
    p = np.asarray(p, dtype=np.float64).reshape(-1)
    if len(p) == 0:
        return np.zeros((0, 3), np.uint8)
    top = float(vmax if vmax is not None else p.max())
    t = np.clip(np.nan_to_num(p) / top, 0.0, 1.0) if top > 0 else np.zeros_like(p)
    x = t * (len(_PROB_STOPS) - 1)
    lo = np.clip(np.floor(x).astype(int), 0, len(_PROB_STOPS) - 2)
    f = (x - lo)[:, None]
    return np.round(_PROB_STOPS[lo] * (1 - f) + _PROB_STOPS[lo + 1] * f).astype(np.uint8)


def cluster_colors(cluster: np.ndarray) -> np.ndarray:
    """[N] selector cluster ids -> [N, 3] uint8 (categorical)."""
    c = np.asarray(cluster, dtype=np.int64).reshape(-1)
    return CLUSTER_PALETTE[np.mod(np.maximum(c, 0), len(CLUSTER_PALETTE))]


def pick(is_focal: np.ndarray, focal: tuple[int, int, int], other: tuple[int, int, int]) -> np.ndarray:
    """[N] booleans -> [N, 3] uint8: ``focal`` where True, else ``other`` (boxes, histories)."""
    f = np.asarray(is_focal, dtype=bool).reshape(-1)
    return np.where(f[:, None], np.asarray(focal, np.uint8), np.asarray(other, np.uint8)).astype(np.uint8)


def lane_colors(is_intersection: np.ndarray) -> np.ndarray:
    """[N] -> [N, 3] uint8 centreline colours (lanes in intersections tinted)."""
    return pick(is_intersection, LANE_CENTRE_INTERSECTION, LANE_CENTRE)


#: Box size (length, width) of agents whose size the data does not give, by object type.
DEFAULT_SIZE_M: dict[str, tuple[float, float]] = {
    "vehicle": (4.6, 1.9),
    "bus": (12.0, 2.6),
    "pedestrian": (0.6, 0.6),
    "cyclist": (1.8, 0.7),
    "motorcyclist": (2.1, 0.8),
    "riderless_bicycle": (1.8, 0.6),
    "static": (1.0, 1.0),
    "background": (1.0, 1.0),
    "construction": (0.6, 0.6),
    "unknown": (1.0, 1.0),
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
    cross = [
        np.concatenate([e1[:, :2], e2[::-1, :2]])
        for e1, e2 in zip(
            unpad(ar.crosswalk_edge1_m, ar.crosswalk_edge1_valid), unpad(ar.crosswalk_edge2_m, ar.crosswalk_edge2_valid)
        )
    ]
    return MapGeometry(
        lane_id=ln.lane_id,
        centerline_m=ln.centerline_m,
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
    return AgentBoxes(
        track_id=ag.track_id[rows],
        object_type=ag.object_type[rows],
        center_m=ag.position_m[rows, t],
        yaw_rad=ag.heading_rad[rows, t],
        size_m=size,
        is_focal=rows == scene.focal_index,
    )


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
    lanes = pred.features.road_path_lane_ids[:n_road][road[:n_road]] if n_road else np.zeros((0, 1), np.int64)
    pv = o["path_valid"].astype(bool)
    idx = o["path_index"][pv]
    mv = o["mode_valid"].reshape(-1).astype(bool)
    f = o["decoded"].shape[-2]
    tv = o["trajectory_valid"].astype(bool)
    return StageGeometry(
        road_anchors=w(o["anchors"][road]),
        road_anchor_prob=o["lateral_prob"][road] if len(o["lateral_prob"]) else np.zeros(0),
        road_anchor_lanes=lanes,
        free_anchors=w(o["anchors"][free]),
        free_anchor_prob=o["lateral_prob"][free] if len(o["lateral_prob"]) else np.zeros(0),
        paths=w(o["path_xy"][pv]) if len(o["lateral_prob"]) else np.zeros((0, o["path_xy"].shape[1], 2)),
        path_prob=o["path_prob"][pv] if len(o["lateral_prob"]) else np.zeros(0),
        path_is_road=is_road[idx] if len(o["lateral_prob"]) else np.zeros(0, bool),
        goal_points=w(o["goal_candidates"][pv] + o["goal_offset"][pv]),
        goal_prob=o["goal_prob"][pv],
        decoded=w(o["decoded"].reshape(-1, f, 2)[mv]),
        decoded_prob=o["joint_prob"].reshape(-1)[mv],
        decoded_cluster=o["assignment"][mv],
        trajectories=w(o["trajectories"][tv]),
        scores=o["scores"][tv],
    )


def goal_joint(g: StageGeometry) -> np.ndarray:
    """[Lb' * G] p(g|P)·p(P) of the goal candidates, in ``g.goal_points.reshape(-1, 2)`` order."""
    return (g.goal_prob * g.path_prob[:, None]).reshape(-1) if len(g.path_prob) else np.zeros(0)


def path_colors(g: StageGeometry) -> np.ndarray:
    """[Lb', 3] lateral-path colours: p(P) relative to the most likely shown path."""
    return prob_colors(g.path_prob)


def goal_colors(g: StageGeometry) -> np.ndarray:
    """[Lb' * G, 3] goal colours: p(g|P)·p(P) relative to the largest."""
    return prob_colors(goal_joint(g))


def lane_label_rows(
    mid: np.ndarray, centre: np.ndarray, radius_m: float = 45.0, limit: int = 50, min_gap_m: float = 7.0
) -> list[int]:
    """Rows of the lanes whose id label to show (midpoints ``mid`` [N, 2]): within ``radius_m``
    of ``centre``, nearest first, none closer than ``min_gap_m`` to one already kept (no clutter)."""
    if len(mid) == 0:
        return []
    d = np.linalg.norm(mid - centre, axis=-1)
    placed: list[np.ndarray] = []
    out: list[int] = []
    for r in np.argsort(d):
        if d[r] > radius_m or len(out) >= limit:
            break
        if placed and np.min(np.linalg.norm(np.asarray(placed) - mid[r], axis=-1)) < min_gap_m:
            continue
        placed.append(mid[r])
        out.append(int(r))
    return out


# ------------------------------------------------------------------------------ the layer registry

#: What a layer shows: a part of the scene, or a stage of the model (in pipeline order).
SCENE_STAGES = ("map", "agents", "ground_truth")
PREDICTION_STAGES = ("anchors", "lateral", "longitudinal", "decoder", "selector")
STAGES = SCENE_STAGES + PREDICTION_STAGES


@dataclass(frozen=True)
class Layer:
    """One layer, the same in the viewer (a checkbox, nodes under ``node``) and the recorder
    (entities at ``entity`` under the scene root; ``{track}`` stands for an agent's track id)."""

    key: str
    label: str
    stage: str
    default: bool
    node: str
    entity: str

    def __post_init__(self) -> None:
        if self.stage not in STAGES:
            raise ValueError(f"layer {self.key}: unknown stage {self.stage!r}")

    @property
    def from_prediction(self) -> bool:
        """True if the layer draws a stage of the model (it needs a prediction)."""
        return self.stage in PREDICTION_STAGES


#: Every layer, in the order of the viewer's checkboxes.
LAYERS: tuple[Layer, ...] = (
    Layer("lanes", "Lanes (dropped: dashed red)", "map", True, "/map/lanes", "map/lanes"),
    Layer("lane_ids", "Lane ids", "map", True, "/map/lane_ids", "map/lane_ids"),
    Layer("drivable", "Drivable area", "map", True, "/map/drivable", "map/drivable_areas"),
    Layer("crosswalks", "Crosswalks", "map", True, "/map/crosswalks", "map/crosswalks"),
    Layer("agents", "Agents (target: blue)", "agents", True, "/agents/boxes", "agents/boxes"),
    Layer("history", "Observed history", "agents", True, "/agents/history", "agents/{track}/history"),
    Layer(
        "future_gt", "Ground-truth future (pink)", "ground_truth", True, "/agents/future_gt", "agents/{track}/future_gt"
    ),
    Layer(
        "road_anchors",
        "Road-following candidates",
        "anchors",
        True,
        "/pih/anchors/road_following",
        "pih/anchors/road_following",
    ),
    Layer("free_anchors", "Free-move anchors", "anchors", False, "/pih/anchors/free_move", "pih/anchors/free_move"),
    Layer("paths", "Top-L̄ lateral paths (p)", "lateral", True, "/pih/lateral/paths", "pih/lateral/paths"),
    Layer(
        "goals", "Goal heatmap p(g|P)·p(P)", "longitudinal", True, "/pih/longitudinal/goals", "pih/longitudinal/goals"
    ),
    Layer(
        "decoded",
        "All L̄·M̄ decoded (by cluster)",
        "decoder",
        False,
        "/pih/decoder/trajectories",
        "pih/decoder/trajectories",
    ),
    Layer("final", "Final K trajectories + scores", "selector", True, "/pih/prediction", "pih/prediction"),
)
LAYER: dict[str, Layer] = {lay.key: lay for lay in LAYERS}


def scene_metrics(pred: Prediction) -> dict | None:
    """This scene's metrics (the `pih eval` summary of one scene), or None without a future."""
    f = pred.features
    if not f.has_future:
        return None
    o = pred.output
    acc = MetricAccumulator(k=o.trajectories.shape[1])
    acc.add(
        o.trajectories.numpy().astype(np.float64),
        o.scores.numpy(),
        o.trajectory_valid.numpy(),
        f.future_xy[None].astype(np.float64),
        f.future_valid[None],
    )
    return acc.summary()
