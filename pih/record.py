"""Rerun recordings of PiH: every stage of a prediction, logged under one entity tree.

Three writers share the same logging functions (:func:`log_prediction_stages` logs the stages
of one prediction; :func:`log_map` / :func:`log_tracks` / :func:`log_boxes` the scene):

* :func:`record_scenes` (``pih record``) and :func:`write_recording` (the same for a list of
  scenes and a loaded model: the viewer's "Record these"): one recording per run, one entity subtree per scene
  (``scenes/<scenario_id>/...``) and one blueprint tab per scene. A ``frame`` timeline (10 Hz)
  plays the whole scenario, the prediction appears at the current frame; with ``drop_sweep`` a
  ``drop_rate`` timeline (sequence = rate in per cent) holds the prediction and metrics at every
  rate of :data:`pih.evaluate.ROBUSTNESS_RATES`, with the dropped lanes drawn in red.
* :class:`SceneRecorder` (the viewer's session recording): predictions on an ``edit`` timeline.
* :func:`record_prediction_file` (the viewer's Record button): one prediction, like a scene of
  ``pih record``.

Entity tree of one scene (``R = scenes/<scenario_id>``)::

    R/map/lanes              centrelines (label: lane id; intersections tinted)
    R/map/lane_ids           lane-id labels at the midpoints of the lanes near the focal agent
    R/map/lane_boundaries    left and right boundaries
    R/map/drivable_areas     closed polygons
    R/map/crosswalks         closed polygons
    R/map/dropped_lanes      lanes the map-drop protocol removed (drop_rate timeline)
    R/agents/<id>/history    observed track (focal: blue)
    R/agents/<id>/future_gt  ground-truth future (focal: pink)
    R/agents/boxes           oriented boxes (frame timeline: one per frame)
    R/pih/anchors/road_following, R/pih/anchors/free_move   anchor paths, coloured by probability
    R/pih/lateral/paths      top-L̄ lateral paths, coloured by probability (label: probability)
    R/pih/lateral/probabilities   bar chart of the path probabilities
    R/pih/longitudinal/goals goal points, coloured by p(P)·p(g|P) (heatmap)
    R/pih/decoder/trajectories    all decoded trajectories, coloured by joint probability
    R/pih/selector/clusters  the same trajectories coloured by selector cluster
    R/pih/prediction         final K trajectories (label: rank and score; green, compare: orange)
    R/pih/prediction/endpoints
    R/metrics/K6/..., R/metrics/K1/..., R/metrics/lateral_DE/<s>m, R/metrics/displacement_m/...
    R/timings_ms/<stage>
    R/description            markdown text: scene, model, timings, metrics
    R/compare/pih/..., R/compare/metrics/...  (SceneRecorder only: the second model)

Every map, agent and stage entity but the dropped lanes is logged by the logger of a layer of
the registry :data:`pih.display.LAYERS` (``@logger(key)`` below), with the colours and
draw order of pih.display, so a recording looks like the viewer.

Coordinates are re-centred on the focal agent's position at the current step
(:func:`scene_origin`, subtracted in float64 before the float32 cast): city coordinates are in
the thousands of metres and float32 would lose centimetres there. The origin is written in the
description panel.
"""

from __future__ import annotations

import os
import sys
import threading
import uuid
from collections.abc import Callable, Iterable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pih.display import (
    AGENT,
    COMPARE,
    CROSSWALK,
    DRIVABLE,
    FOCAL,
    FREE_ANCHOR,
    FULL,
    FUTURE_GT,
    FUTURE_OTHER,
    HISTORY,
    LANE_BOUNDARY,
    LANE_CENTRE,
    LANE_DROPPED,
    LAYER,
    LAYERS,
    PREDICTION_STAGES,
    ROAD_ANCHOR,
    SCENE_STAGES,
    Layer,
    MapGeometry,
    StageGeometry,
    agent_boxes,
    cluster_colors,
    draw_order,
    goal_colors,
    lane_colors,
    lane_label_rows,
    map_geometry,
    path_colors,
    pick,
    prob_colors,
    scene_metrics,
    stage_geometry,
)
from pih.errors import DataFormatError, PiHError
from pih.predictor import Prediction, Predictor
from pih.scene import Scene

FRAME_TIMELINE = "frame"
DROP_TIMELINE = "drop_rate"
EDIT_TIMELINE = "edit"
FPS = 10.0


def drop_rate_sequence(rate: float) -> int:
    """Sequence value of a drop rate on the ``drop_rate`` timeline (per cent: 0.04 -> 4)."""
    return int(round(rate * 100))


def _rr():
    import rerun as rr

    return rr


# ------------------------------------------------------------------------------------------ helpers


def scene_origin(scene: Scene) -> np.ndarray:
    """[2] float64: the point subtracted from every logged coordinate (focal agent, current step)."""
    return np.asarray(scene.agents.position_m[scene.focal_index, scene.current_step], dtype=np.float64).copy()


def local_xy(xy: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """World points [..., 2] to the recording's frame (float32, re-centred on ``origin``)."""
    return (np.asarray(xy, dtype=np.float64)[..., :2] - origin).astype(np.float32)


def scene_root(scenario_id: str) -> str:
    return f"scenes/{_rr().escape_entity_path_part(str(scenario_id))}"


def _rgba(rgb: np.ndarray | tuple[int, int, int], alpha: np.ndarray) -> np.ndarray:
    """Colours [N, 3] (or one colour) with per-item opacity ``alpha`` [N] in 0..1 -> [N, 4] uint8."""
    alpha = np.asarray(alpha, dtype=np.float64).reshape(-1)
    rgb = np.broadcast_to(np.asarray(rgb, dtype=np.uint8).reshape(-1, 3), (len(alpha), 3))
    a = (np.clip(np.nan_to_num(alpha), 0.0, 1.0) * 255).astype(np.uint8)
    return np.concatenate([rgb, a[:, None]], 1)


def _relative(p: np.ndarray) -> np.ndarray:
    """[N] values divided by their largest (0 .. 1)."""
    p = np.asarray(p, dtype=np.float64)
    return p / max(float(p.max(initial=0)), 1e-12)


def _closed(poly: np.ndarray) -> np.ndarray:
    return np.concatenate([poly, poly[:1]]) if len(poly) > 2 else poly


def _strips(lines: Iterable[np.ndarray], origin: np.ndarray) -> list[np.ndarray]:
    return [local_xy(x, origin) for x in lines]


def _one_line(msg: object) -> str:
    return " ".join(str(msg).split())


def _skipped(path: Path | str, err: Exception) -> str:
    """One stderr line for a scene that cannot be recorded (the path once, then the reason)."""
    msg = _one_line(err)
    return f"pih: warning: skipped {msg}" if msg.startswith(str(path)) else f"pih: warning: skipped {path}: {msg}"


# ------------------------------------------------------------------------------- the layer loggers


@dataclass
class LogContext:
    """What a layer's logger reads: the stream, the scene root, the scene and the origin; for a
    prediction's layers its ``stages``, the subtree ``base`` (root, or root/compare) and whether
    it is the compared model's. ``logged`` collects the agents' track ids that were logged."""

    rec: Any
    root: str
    scene: Scene
    origin: np.ndarray
    static: bool = False
    step: int | None = None
    future_len: int = 60
    base: str = ""
    stages: StageGeometry | None = None
    compare: bool = False
    logged: set[str] = field(default_factory=set)
    _map: MapGeometry | None = None

    @property
    def map(self) -> MapGeometry:
        if self._map is None:
            self._map = map_geometry(self.scene)
        return self._map

    @property
    def geometry(self) -> StageGeometry:
        """``stages``, for the loggers of a prediction's layers (only run with one)."""
        assert self.stages is not None
        return self.stages

    def entity(self, key: str, **parts: str) -> str:
        """Entity path of layer ``key`` (pih.display.LAYERS) under this scene (or prediction) root."""
        lay = LAYER[key]
        path = lay.entity.format(**{k: _rr().escape_entity_path_part(v) for k, v in parts.items()})
        if lay.from_prediction:  # the registry names prediction entities from the scene root
            return f"{self.base or self.root}/{path}"
        return f"{self.root}/{path}"


@dataclass(frozen=True)
class Logger:
    """How the recorder logs one layer: ``log(ctx)``; ``per_frame`` ones at each frame's time
    (agents' boxes), the others once per scene or prediction."""

    layer: Layer
    log: Callable[[LogContext], None]
    per_frame: bool = False


LOGGERS: dict[str, Logger] = {}


def logger(key: str, *, per_frame: bool = False) -> Callable:
    """Register the decorated ``fn(ctx)`` as the recorder's logger of layer ``key``."""

    def register(fn: Callable[[LogContext], None]) -> Callable[[LogContext], None]:
        if key not in LAYER:
            raise KeyError(f"logger for {key!r}, which is not a layer of pih.display.LAYERS")
        if key in LOGGERS:
            raise KeyError(f"layer {key!r} has two loggers")
        LOGGERS[key] = Logger(LAYER[key], fn, per_frame)
        return fn

    return register


def _log_layers(ctx: LogContext, stages: tuple[str, ...], *, per_frame: bool = False) -> None:
    """Log every registered layer of ``stages`` (in registry order) with its logger."""
    for lay in LAYERS:
        lg = LOGGERS[lay.key]
        if lay.stage in stages and lg.per_frame == per_frame:
            lg.log(ctx)


@logger("lanes")
def _log_lanes(ctx: LogContext) -> None:
    rr, g = _rr(), ctx.map
    ctx.rec.log(
        ctx.entity("lanes"),
        rr.LineStrips2D(
            _strips(g.centerline_m, ctx.origin),
            radii=0.12,
            colors=lane_colors(g.is_intersection),
            labels=[f"lane {int(i)}" for i in g.lane_id],
            show_labels=False,
            draw_order=draw_order("lanes"),
        ),
        static=ctx.static,
    )
    ctx.rec.log(
        f"{ctx.root}/map/lane_boundaries",
        rr.LineStrips2D(
            _strips(g.left_boundaries + g.right_boundaries, ctx.origin),
            radii=0.06,
            colors=LANE_BOUNDARY,
            draw_order=draw_order("lane_boundaries"),
        ),
        static=ctx.static,
    )


@logger("lane_ids")
def _log_lane_ids(ctx: LogContext) -> None:
    """Lane-id labels at lane midpoints near the focal agent (the viewer's choice of lanes)."""
    rr, g = _rr(), ctx.map
    n = len(g.lane_id)
    mid = local_xy(g.centerline_m[:, g.centerline_m.shape[1] // 2], ctx.origin) if n else np.zeros((0, 2), np.float32)
    rows = lane_label_rows(mid.astype(np.float64), np.zeros(2))
    ctx.rec.log(
        ctx.entity("lane_ids"),
        rr.Points2D(
            mid[rows].reshape(-1, 2),
            radii=0.15,
            colors=LANE_CENTRE,
            labels=[str(int(g.lane_id[r])) for r in rows],
            show_labels=True,
            draw_order=draw_order("lane_ids"),
        ),
        static=ctx.static,
    )


def _log_closed_outlines(ctx: LogContext, key: str, polygons, radius: float, colour) -> None:
    """Closed outlines of map areas (drivable areas, crosswalks) as one static line-strip entity."""
    ctx.rec.log(
        ctx.entity(key),
        _rr().LineStrips2D(
            _strips([_closed(p) for p in polygons], ctx.origin),
            radii=radius,
            colors=colour,
            draw_order=draw_order(key),
        ),
        static=ctx.static,
    )


@logger("drivable")
def _log_drivable(ctx: LogContext) -> None:
    _log_closed_outlines(ctx, "drivable", ctx.map.drivable_areas, 0.08, DRIVABLE)


@logger("crosswalks")
def _log_crosswalks(ctx: LogContext) -> None:
    _log_closed_outlines(ctx, "crosswalks", ctx.map.crosswalks, 0.1, CROSSWALK)


@logger("agents", per_frame=True)
def _log_boxes(ctx: LogContext) -> None:
    """Oriented boxes of the agents valid at ``ctx.step`` (the target filled in the viewer: blue)."""
    b = agent_boxes(ctx.scene, ctx.step)
    corners = local_xy(b.corners_m(), ctx.origin)
    ctx.rec.log(
        ctx.entity("agents"),
        _rr().LineStrips2D(
            [np.concatenate([c, c[:1]]) for c in corners],
            radii=0.1,
            colors=pick(b.is_focal, FOCAL, AGENT),
            labels=[
                f"{t} {tid}" + (" (focal)" if f else "") for t, tid, f in zip(b.object_type, b.track_id, b.is_focal)
            ],
            show_labels=False,
            draw_order=draw_order("agents"),
        ),
    )
    # The target's box again above every prediction layer, as the viewer draws it: on the frame
    # timeline the target moves away from where the prediction starts and would hide under it.
    # Logged every frame, empty where the target is not valid, so no stale outline lingers.
    focal = [np.concatenate([c, c[:1]]) for c, f in zip(corners, b.is_focal) if f]
    ctx.rec.log(
        f"{ctx.root}/agents/target_outline",
        _rr().LineStrips2D(focal, radii=0.12, colors=[FOCAL] * len(focal), draw_order=draw_order("target_outline")),
    )


def _log_track_part(
    ctx: LogContext,
    key: str,
    steps: np.ndarray,
    radius: tuple[float, float],
    colour: tuple[tuple[int, int, int], tuple[int, int, int]],
) -> None:
    """``agents/<id>/<key>`` of every agent with >= 2 valid points at ``steps`` (focal: first
    radius and colour)."""
    rr, ag = _rr(), ctx.scene.agents
    for a in range(ag.num_agents):
        v = ag.valid[a, steps]
        if v.sum() < 2:
            continue
        tid = str(ag.track_id[a])
        focal = a == ctx.scene.focal_index
        ctx.rec.log(
            ctx.entity(key, track=tid),
            rr.LineStrips2D(
                [local_xy(ag.position_m[a, steps][v], ctx.origin)],
                radii=radius[0] if focal else radius[1],
                colors=colour[0] if focal else colour[1],
                labels=[f"{tid} {key}"],
                show_labels=False,
                draw_order=draw_order(key),
            ),
            static=ctx.static,
        )
        ctx.logged.add(tid)


@logger("history")
def _log_history(ctx: LogContext) -> None:
    _log_track_part(ctx, "history", np.arange(ctx.scene.num_observed), (0.25, 0.12), (FOCAL, HISTORY))


@logger("future_gt")
def _log_future(ctx: LogContext) -> None:
    _log_track_part(ctx, "future_gt", ctx.scene.future_steps(ctx.future_len), (0.2, 0.08), (FUTURE_GT, FUTURE_OTHER))


def _lanes_label(row: np.ndarray) -> str:
    return "lanes " + ",".join(str(int(x)) for x in row if x >= 0)


@logger("road_anchors")
def _log_road_anchors(ctx: LogContext) -> None:
    g = ctx.geometry
    ctx.rec.log(
        ctx.entity("road_anchors"),
        _rr().LineStrips2D(
            _strips(g.road_anchors, ctx.origin),
            radii=0.15,
            colors=_rgba(ROAD_ANCHOR, 0.35 + 0.65 * _relative(g.road_anchor_prob)),
            labels=[
                f"road anchor p={pr:.3f} {_lanes_label(ln)}" for pr, ln in zip(g.road_anchor_prob, g.road_anchor_lanes)
            ],
            show_labels=False,
            draw_order=draw_order("road_anchors"),
        ),
    )


@logger("free_anchors")
def _log_free_anchors(ctx: LogContext) -> None:
    g = ctx.geometry
    ctx.rec.log(
        ctx.entity("free_anchors"),
        _rr().LineStrips2D(
            _strips(g.free_anchors, ctx.origin),
            radii=0.06,
            colors=_rgba(FREE_ANCHOR, 0.25 + 0.75 * _relative(g.free_anchor_prob)),
            labels=[f"free-move anchor {i} p={pr:.3f}" for i, pr in enumerate(g.free_anchor_prob)],
            show_labels=False,
            draw_order=draw_order("free_anchors"),
        ),
    )


@logger("paths")
def _log_paths(ctx: LogContext) -> None:
    """The top-L̄ lateral paths (coloured by p(P)) and their probabilities as a bar chart."""
    rr, g = _rr(), ctx.geometry
    path = ctx.entity("paths")
    ctx.rec.log(
        path,
        rr.LineStrips2D(
            _strips(g.paths, ctx.origin),
            radii=0.3,
            colors=path_colors(g),
            labels=[
                f"P{i} {'road' if r else 'free'} p={pr:.2f}"
                for i, (pr, r) in enumerate(zip(g.path_prob, g.path_is_road))
            ],
            draw_order=draw_order("paths"),
        ),
    )
    ctx.rec.log(path.rsplit("/", 1)[0] + "/probabilities", rr.BarChart(np.asarray(g.path_prob, dtype=np.float32)))


@logger("goals")
def _log_goals(ctx: LogContext) -> None:
    g = ctx.geometry
    ctx.rec.log(
        ctx.entity("goals"),
        _rr().Points2D(
            local_xy(g.goal_points.reshape(-1, 2), ctx.origin),
            radii=0.35,
            colors=goal_colors(g),
            labels=[
                f"P{i} goal {j}: p(g|P)={gp:.3f} joint={gp * pp:.4f}"
                for i, (pp, row) in enumerate(zip(g.path_prob, g.goal_prob))
                for j, gp in enumerate(row)
            ],
            show_labels=False,
            draw_order=draw_order("goals"),
        ),
    )


@logger("decoded")
def _log_decoded(ctx: LogContext) -> None:
    """All decoded trajectories coloured by joint probability, and again by selector cluster
    (``pih/selector/clusters``: the viewer's colours of this layer)."""
    rr, g = _rr(), ctx.geometry
    dp = np.asarray(g.decoded_prob, dtype=np.float64)
    strips = _strips(g.decoded, ctx.origin)
    ctx.rec.log(
        ctx.entity("decoded"),
        rr.LineStrips2D(
            strips,
            radii=0.08,
            colors=_rgba(prob_colors(dp), 0.3 + 0.7 * _relative(dp)),
            labels=[f"decoded {i} p={x:.4f} cluster {c}" for i, (x, c) in enumerate(zip(dp, g.decoded_cluster))],
            show_labels=False,
            draw_order=draw_order("decoded"),
        ),
    )
    ctx.rec.log(
        f"{ctx.base or ctx.root}/pih/selector/clusters",
        rr.LineStrips2D(
            strips,
            radii=0.1,
            colors=cluster_colors(g.decoded_cluster),
            class_ids=np.asarray(g.decoded_cluster, dtype=np.uint16),
            labels=[f"cluster {c}" for c in g.decoded_cluster],
            show_labels=False,
            draw_order=draw_order("clusters"),
        ),
    )


@logger("final")
def _log_final(ctx: LogContext) -> None:
    """The K final trajectories and their end points (labels: rank and score); full PiH green,
    the compared model orange, as in the viewer."""
    rr, g = _rr(), ctx.geometry
    traj = _strips(g.trajectories, ctx.origin)
    colour, order = (COMPARE, draw_order("compare")) if ctx.compare else (FULL, draw_order("final"))
    labels = [f"#{k + 1} score {s:.3f}" for k, s in enumerate(g.scores)]
    path = ctx.entity("final")
    ctx.rec.log(path, rr.LineStrips2D(traj, radii=0.35, colors=colour, labels=labels, draw_order=order))
    ctx.rec.log(
        f"{path}/endpoints",
        rr.Points2D(
            np.array([t[-1] for t in traj], np.float32).reshape(-1, 2),
            radii=0.6,
            colors=colour,
            labels=labels,
            show_labels=False,
            draw_order=order,
        ),
    )


# ------------------------------------------------------------------------------------ scene logging


def log_map(rec, root: str, scene: Scene, origin: np.ndarray, *, static: bool) -> None:
    """``root/map/*``: every layer of the ``map`` stage (lanes, lane ids, drivable areas, crosswalks)."""
    _log_layers(LogContext(rec, root, scene, origin, static=static), ("map",))


def log_dropped_lanes(rec, root: str, full: Scene, dropped: Scene, origin: np.ndarray) -> np.ndarray:
    """``root/map/dropped_lanes``: lanes of ``full`` that ``dropped`` no longer has. Returns their ids."""
    rr = _rr()
    gone = ~np.isin(full.lanes.lane_id, dropped.lanes.lane_id)
    rec.log(
        f"{root}/map/dropped_lanes",
        rr.LineStrips2D(
            _strips(full.lanes.centerline_m[gone], origin),
            radii=0.5,
            colors=LANE_DROPPED,
            labels=[f"dropped lane {int(i)}" for i in full.lanes.lane_id[gone]],
            draw_order=draw_order("lanes_dropped"),
        ),
    )
    return full.lanes.lane_id[gone]


def log_tracks(rec, root: str, scene: Scene, origin: np.ndarray, *, static: bool, future_len: int = 60) -> set[str]:
    """``root/agents/<id>/history`` (observed) and ``.../future_gt`` (ground truth): the layers of
    the ``agents`` and ``ground_truth`` stages logged once per scene. Returns the ids logged."""
    ctx = LogContext(rec, root, scene, origin, static=static, future_len=future_len)
    _log_layers(ctx, ("agents", "ground_truth"))
    return ctx.logged


def log_boxes(rec, root: str, scene: Scene, step: int, origin: np.ndarray) -> None:
    """``root/agents/boxes``: the per-frame layers (agents' boxes at ``step``, at the current time)."""
    _log_layers(LogContext(rec, root, scene, origin, step=step), SCENE_STAGES, per_frame=True)


# ------------------------------------------------------------------------------- prediction logging


def _log_series_style(rec, entity: str, name: str, logged_styles: set[str] | None) -> None:
    if logged_styles is not None and entity in logged_styles:
        return
    rr = _rr()
    rec.log(entity, rr.SeriesLines(names=name), rr.SeriesPoints(names=name, marker_sizes=3.0), static=True)
    if logged_styles is not None:
        logged_styles.add(entity)


def _scalar(rec, entity: str, value: float | None, name: str, styles: set[str] | None) -> None:
    if value is None or not np.isfinite(value):
        return
    _log_series_style(rec, entity, name, styles)
    rec.log(entity, _rr().Scalars(float(value)))


def log_metrics(
    rec, base: str, prediction: Prediction, styles: set[str] | None = None, series_prefix: str = ""
) -> dict | None:
    """``base/metrics/...``: this scene's metrics (K6, K1, lateral DE) as scalars at the current time."""
    m = scene_metrics(prediction)
    if m is None:
        return None
    for block in (k for k in m if k.startswith("K")):
        for name, value in m[block].items():
            _scalar(rec, f"{base}/metrics/{block}/{name}", value, f"{series_prefix}{block} {name}", styles)
    for s, (value, count) in m["lateral_DE"].items():
        if count:
            _scalar(rec, f"{base}/metrics/lateral_DE/{s}m", value, f"{series_prefix}lateral DE {s} m", styles)
    return m


def log_prediction_stages(rec, base: str, prediction: Prediction, origin: np.ndarray, *, compare: bool = False) -> None:
    """Every stage of ``prediction`` under ``base/pih/...`` at the stream's current time: the
    loggers of the registry's layers of the model stages (``compare``: the compared model's colours).

    The one function that draws a prediction: ``pih record``, the drop sweep, the viewer's
    session recording (and its compare model) and the Record button all call it.
    """
    ctx = LogContext(rec, base, prediction.scene, origin, base=base, stages=stage_geometry(prediction), compare=compare)
    _log_layers(ctx, PREDICTION_STAGES)


def log_timings(rec, base: str, prediction: Prediction, styles: set[str] | None = None) -> None:
    for stage, ms in prediction.timings_ms.items():
        _scalar(rec, f"{base}/timings_ms/{stage}", ms, f"{stage} ms", styles)


def log_displacement_over_frames(rec, base: str, prediction: Prediction, styles: set[str] | None = None) -> None:
    """``base/metrics/displacement_m/{best,top1}`` on the frame timeline: error of the best (min FDE)
    and of the top-scored trajectory at every future frame (frame = current step + 1 + j)."""
    f = prediction.features
    if not f.has_future:
        return
    o = prediction.output
    traj = o.trajectories[0].numpy().astype(np.float64)  # [K, F, 2] agent frame (distances are frame-free)
    valid = o.trajectory_valid[0].numpy().astype(bool)
    if not valid.any():
        return
    gt, gv = f.future_xy.astype(np.float64), f.future_valid.astype(bool)
    n = min(traj.shape[1], len(gt))
    err = np.linalg.norm(traj[:, :n] - gt[None, :n], axis=-1)  # [K, n]
    last = np.flatnonzero(gv[:n])
    if len(last) == 0:
        return
    fde = np.where(valid, err[:, last[-1]], np.inf)
    best = int(np.argmin(fde))
    top = int(np.argmax(np.where(valid, o.scores[0].numpy(), -np.inf)))
    rr = _rr()
    cur = prediction.scene.current_step
    for name, k in (("best", best), ("top1", top)):
        entity = f"{base}/metrics/displacement_m/{name}"
        _log_series_style(rec, entity, f"displacement {name} (m)", styles)
        for j in np.flatnonzero(gv[:n]):
            rec.set_time(FRAME_TIMELINE, sequence=int(cur + 1 + j))
            rec.log(entity, rr.Scalars(float(err[k, j])))
    rec.set_time(FRAME_TIMELINE, sequence=int(cur))


# -------------------------------------------------------------------------------------- description


def _fmt_metrics(m: dict | None) -> str:
    if m is None:
        return "no ground-truth future: no metrics"
    rows = []
    for block in (k for k in m if k.startswith("K")):
        rows.append(
            f"| {block} | "
            + " | ".join(f"{m[block][x]:.3f}" for x in ("minADE", "minFDE", "MR", "brier_minFDE"))
            + " |"
        )
    lat = ", ".join(f"{s} m: {v:.3f}" for s, (v, c) in m["lateral_DE"].items() if c)
    return (
        "| | minADE | minFDE | MR | brier-minFDE |\n|---|---|---|---|---|\n"
        + "\n".join(rows)
        + f"\n\nlateral DE: {lat or 'n/a'}"
    )


def describe(
    prediction: Prediction,
    origin: np.ndarray,
    *,
    model: str = "",
    note: str = "",
    metrics: dict | None = None,
    sweep: list[tuple[float, int, dict | None]] | None = None,
) -> str:
    """Markdown text of a scene and its prediction for the TextDocumentView."""
    s = prediction.scene
    ag = s.agents
    types, counts = np.unique(ag.object_type, return_counts=True)
    behaviour = s.extras.get("behaviour", "")
    lines = [
        f"# {s.scenario_id}",
        "",
        s.description or "_(no description)_",
        "",
        f"- **city** {s.city}" + (f" · **behaviour** {behaviour}" if behaviour else ""),
        f"- **agents** {ag.num_agents} (" + ", ".join(f"{c} {t}" for t, c in zip(types, counts)) + f"); focal track "
        f"`{s.focal_track_id}` ({ag.object_type[s.focal_index]})",
        f"- **map** {s.lanes.num_lanes} lanes, {len(s.areas.drivable_area_id)} drivable areas, "
        f"{len(s.areas.crosswalk_id)} crosswalks",
        f"- **time** {s.num_timesteps} steps at 10 Hz, {s.num_observed} observed (current frame {s.current_step})",
        f"- **model** {model or 'unknown'}",
        "- **timings** " + ", ".join(f"{k} {v:.1f} ms" for k, v in prediction.timings_ms.items()),
        f"- **frame** coordinates are world minus ({origin[0]:.3f}, {origin[1]:.3f}) m "
        "(focal agent at the current step)",
    ]
    if note:
        lines += ["", "## Edits", note]
    lines += ["", "## Metrics", _fmt_metrics(metrics if metrics is not None else scene_metrics(prediction))]
    if sweep:
        lines += [
            "",
            "## Map-drop sweep (drop_rate timeline, per cent)",
            "| rate | lanes dropped | K6 minFDE | K6 MR |",
            "|---|---|---|---|",
        ]
        for rate, n, m in sweep:
            k6 = next((m[k] for k in m if k.startswith("K") and k != "K1"), None) if m else None
            lines.append(f"| {rate:.0%} | {n} | " + (f"{k6['minFDE']:.3f} | {k6['MR']:.2f}" if k6 else "- | -") + " |")
    return "\n".join(lines)


def _log_text(rec, base: str, text: str, *, static: bool) -> None:
    rr = _rr()
    rec.log(f"{base}/description", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=static)


# ---------------------------------------------------------------------------------------- blueprint


def scene_tab(root: str, name: str, *, compare: bool = False, edits_log: bool = False):
    """One tab: the 2-D map beside the metric plots, the path probabilities and the text panel."""
    import rerun.blueprint as rrb

    metric_contents = ["+ $origin/metrics/**"] + (["+ $origin/compare/metrics/**"] if compare else [])
    side = [
        rrb.TimeSeriesView(origin=root, contents=metric_contents, name="metrics"),
        rrb.BarChartView(origin=f"{root}/pih/lateral/probabilities", name="lateral path probabilities"),
        rrb.TextDocumentView(origin=f"{root}/description", name="scene"),
    ]
    if edits_log:
        side.append(rrb.TextLogView(origin="edits", name="edits"))
    return rrb.Horizontal(
        rrb.Spatial2DView(
            origin=root,
            name="map",
            contents=[
                "+ $origin/**",
                "- $origin/metrics/**",
                "- $origin/timings_ms/**",
                "- $origin/compare/metrics/**",
            ],
        ),
        rrb.Vertical(*side, row_shares=[3, 2, 3] + ([2] if edits_log else [])),
        column_shares=[3, 2],
        name=name,
    )


def make_blueprint(
    tabs: list[tuple[str, str]], *, timeline: str = FRAME_TIMELINE, compare: bool = False, edits_log: bool = False
):
    """Blueprint with one tab per (entity root, tab name); the time panel on ``timeline`` at 10 fps."""
    import rerun.blueprint as rrb

    views = [scene_tab(root, name, compare=compare, edits_log=edits_log) for root, name in tabs]
    top = rrb.Tabs(*views) if len(views) != 1 else views[0]
    return rrb.Blueprint(top, rrb.TimePanel(timeline=timeline, fps=FPS), collapse_panels=False)


# ------------------------------------------------------------------------------------ pih record


def _open(path: Path, app_id: str, blueprint=None):
    rr = _rr()
    rec = rr.RecordingStream(app_id, recording_id=str(uuid.uuid4()))
    rec.set_log_time_enabled(False)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec.save(path, default_blueprint=blueprint)
    return rec


def _record_scene(
    rec,
    root: str,
    prediction: Prediction,
    *,
    model: str = "",
    note: str = "",
    sweep: list[tuple[float, Prediction]] | None = None,
) -> None:
    """One scene as ``pih record`` writes it: static map and tracks, boxes over the ``frame``
    timeline, the prediction at the current frame and, given ``sweep`` [(rate, prediction)], the
    ``drop_rate`` timeline. Rate 0 (the plain prediction) is logged on both timelines."""
    scene = prediction.scene
    origin = scene_origin(scene)
    styles: set[str] = set()
    rec.reset_time()
    log_map(rec, root, scene, origin, static=True)
    log_tracks(rec, root, scene, origin, static=True)
    cur = scene.current_step
    for t in range(scene.num_timesteps):
        rec.reset_time()
        rec.set_time(FRAME_TIMELINE, sequence=t)
        if sweep and t == cur:
            rec.set_time(DROP_TIMELINE, sequence=0)
        log_boxes(rec, root, scene, t, origin)
    rec.reset_time()
    rec.set_time(FRAME_TIMELINE, sequence=cur)
    if sweep:
        rec.set_time(DROP_TIMELINE, sequence=0)
        log_dropped_lanes(rec, root, scene, scene, origin)
    log_prediction_stages(rec, root, prediction, origin)
    metrics = log_metrics(rec, root, prediction, styles)
    log_timings(rec, root, prediction, styles)
    rec.reset_time()
    rec.set_time(FRAME_TIMELINE, sequence=cur)
    log_displacement_over_frames(rec, root, prediction, styles)
    rows: list[tuple[float, int, dict | None]] = []
    if sweep:
        rows.append((0.0, 0, metrics))
        for rate, p in sweep:
            if drop_rate_sequence(rate) == 0:
                continue
            rec.reset_time()
            rec.set_time(DROP_TIMELINE, sequence=drop_rate_sequence(rate))
            gone = log_dropped_lanes(rec, root, scene, p.scene, origin)
            log_prediction_stages(rec, root, p, origin)
            rows.append((rate, len(gone), log_metrics(rec, root, p, styles)))
            log_timings(rec, root, p, styles)
    rec.reset_time()
    _log_text(
        rec,
        root,
        describe(prediction, origin, model=model, note=note, metrics=metrics, sweep=rows or None),
        static=True,
    )


def _expand(scene_dirs: Iterable[Path | str], warn: Callable[[str], None]) -> list[Path]:
    from pih.data import find_scenes

    out: list[Path] = []
    for d in scene_dirs:
        try:
            found = find_scenes(d)
        except PiHError as e:
            warn(_skipped(d, e))
            continue
        if not found:
            # A folder with no scene inside: let read_scene say what is missing.
            found = [Path(d)]
        out.extend(found)
    return out


class RecordingStopped(PiHError):
    """A recording was stopped before its end (``should_stop``); no file was left behind."""


class NothingToRecord(DataFormatError):
    """None of a recording's scenes could be read or predicted; no file was left behind."""


@dataclass(frozen=True)
class RecordingResult:
    """What :func:`write_recording` wrote: the file, how many scenes it holds, the skipped ones."""

    path: Path
    recorded: int
    skipped: tuple[str, ...]


def write_recording(
    sources: Iterable[tuple[str, Callable[[], Scene]]],
    out: Path | str,
    predictor: Predictor,
    model: str,
    *,
    drop_sweep: bool = False,
    seed: int = 0,
    warn: Callable[[str], None] | None = None,
    on_scene: Callable[[int], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    lock: AbstractContextManager | None = None,
) -> RecordingResult:
    """One recording of ``sources`` ((name, read) pairs: ``read()`` gives the scene) predicted by
    ``predictor``, laid out as ``pih record`` writes it (see the module docstring).

    A source whose read or prediction raises a PiHError is skipped with one ``warn`` line. If no
    source is readable :class:`NothingToRecord` is raised; if ``should_stop()`` turns true (it is
    asked before each source) :class:`RecordingStopped` is. Either way no file is left behind: the
    file is written next to ``out`` under a temporary name and renamed when complete.
    ``on_scene(done)`` is called after each source; ``lock``, if given, is held around each
    scene's predictions (the viewer's model lock, so that its clicks wait for one scene at most)."""
    from pih.evaluate import ROBUSTNESS_RATES
    from pih.scene import drop_map

    out = Path(out)
    if out.suffix != ".rrd":
        raise DataFormatError(out, "a recording's file name must end in .rrd")
    rec = None
    tmp = out.with_name(f".{out.name}.{uuid.uuid4().hex[:8]}.partial")
    tabs: list[tuple[str, str]] = []
    used: set[str] = set()
    skipped: list[str] = []
    try:
        for done, (name, read) in enumerate(sources, 1):
            if should_stop is not None and should_stop():
                raise RecordingStopped(f"recording stopped after {done - 1} scenes; nothing written")
            try:
                scene = read()
                with lock if lock is not None else nullcontext():
                    prediction = predictor.predict(scene)
                    sweep = None
                    if drop_sweep:
                        fl = predictor.feature_config.future_steps
                        sweep = [
                            (r, predictor.predict(drop_map(scene, r, seed, future_len=fl)))
                            for r in ROBUSTNESS_RATES
                            if drop_rate_sequence(r) != 0
                        ]
            except PiHError as e:
                skipped.append(name)
                if warn is not None:
                    warn(_skipped(name, e))
                if on_scene is not None:
                    on_scene(done)
                continue
            key = str(scene.scenario_id)
            n = 2
            while key in used:
                key, n = f"{scene.scenario_id}_{n}", n + 1
            used.add(key)
            root = scene_root(key)
            if rec is None:
                rec = _open(tmp, "pih")
            _record_scene(rec, root, prediction, model=model, sweep=sweep)
            tabs.append((root, key))
            if on_scene is not None:
                on_scene(done)
        if rec is None:
            raise NothingToRecord(out, f"no readable scene to record (of {len(skipped)})")
        rec.send_blueprint(make_blueprint(tabs), make_active=True, make_default=True)
        rec.disconnect()
        rec = None
        tmp.replace(out)
    finally:
        if rec is not None:
            rec.disconnect()
        tmp.unlink(missing_ok=True)
    return RecordingResult(out, len(tabs), tuple(skipped))


def record_scenes(
    scene_dirs: Iterable[Path | str],
    out: Path | str,
    checkpoint: Path | str | None = None,
    drop_sweep: bool = False,
    *,
    progress: bool = True,
    seed: int = 0,
) -> Path:
    """Write one recording of every readable scene of ``scene_dirs`` to ``out`` (``pih record``).

    Each entry is a scenario folder or a folder holding some. Unreadable scenes are reported on
    stderr in one line and skipped; if none is readable a :class:`PiHError` is raised and no file
    is left behind. With ``drop_sweep`` every rate of ROBUSTNESS_RATES is predicted (map-drop
    protocol with ``seed``). See :func:`write_recording`.
    """
    from functools import partial

    from tqdm import tqdm

    from pih.data import read_scene

    out = Path(out)
    if out.suffix != ".rrd":
        raise DataFormatError(out, "the output of pih record must end in .rrd")

    def warn(msg: str) -> None:
        tqdm.write(msg, file=sys.stderr)

    dirs = _expand(scene_dirs, warn)
    predictor = Predictor.from_checkpoint(checkpoint)  # a bad checkpoint is an error, not a bad scene
    model = f"{predictor.name} ({checkpoint})" if checkpoint else f"{predictor.name} (bundled checkpoint)"
    sources = [(str(d), partial(read_scene, d)) for d in dirs]
    bar = tqdm(total=len(dirs), desc="record", unit="scene", disable=not progress, file=sys.stderr)
    try:
        result = write_recording(
            sources,
            out,
            predictor,
            model,
            drop_sweep=drop_sweep,
            seed=seed,
            warn=warn,
            on_scene=lambda _d: bar.update(),
        )
    except NothingToRecord:
        # Name what the user gave, not every folder found in it.
        given = ", ".join(map(str, scene_dirs)) or "(no scene folders)"
        raise NothingToRecord(given, "no readable scene to record") from None
    finally:
        bar.close()
    return result.path


def record_prediction_file(
    prediction: Prediction, path: Path | str, edits_description: str, *, model: str = ""
) -> Path:
    """A one-prediction recording of the current scene and its edits (the viewer's Record button).

    Laid out like one scene of ``pih record``: the (edited) map static, boxes on the ``frame``
    timeline, every stage at the current frame, ``edits_description`` in the text panel.
    """
    path = Path(path)
    root = scene_root(prediction.scene.scenario_id)
    # Written under a temporary name in the same folder and renamed when complete: a failed or
    # interrupted write never leaves a truncated file under the final name.
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.partial")
    try:
        rec = _open(tmp, "pih", make_blueprint([(root, str(prediction.scene.scenario_id))]))
        try:
            _record_scene(rec, root, prediction, model=model, note=edits_description)
        finally:
            rec.disconnect()
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


class SceneRecorder:
    """A session recording of the viewer: each prediction at ``edit = edit_index``.

    At every call the scene (map as it is after the edits, tracks, boxes at the current step),
    every stage, the metrics and, if given, a second model's prediction under ``compare/`` are
    logged under ``scenes/<scenario_id>/`` at that edit; ``label`` goes to the ``edits`` text
    log. Thread-safe: a lock serialises calls, and time is set in the calling thread (rerun's
    time is per thread). The file is complete after :meth:`close`.
    """

    def __init__(self, path: Path, app_id: str = "pih") -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._rec = _open(self.path, app_id)
        self._tabs: list[tuple[str, str]] = []
        self._agents: dict[str, set[str]] = {}
        self._had_compare: dict[str, bool] = {}
        self._styles: set[str] = set()
        self._closed = False

    def log_prediction(
        self,
        prediction: Prediction,
        edit_index: int,
        label: str,
        compare: Prediction | None = None,
        *,
        model: str = "",
        compare_model: str = "",
    ) -> None:
        rr = _rr()
        scene = prediction.scene
        root = scene_root(scene.scenario_id)
        origin = scene_origin(scene)
        with self._lock:
            if self._closed:
                raise RuntimeError("the session recording is closed")
            rec = self._rec
            rec.reset_time()
            rec.set_time(EDIT_TIMELINE, sequence=int(edit_index))
            if root not in {r for r, _ in self._tabs}:
                self._tabs.append((root, str(scene.scenario_id)))
                rec.send_blueprint(
                    make_blueprint(self._tabs, timeline=EDIT_TIMELINE, compare=True, edits_log=True),
                    make_active=True,
                    make_default=True,
                )
            rec.log("edits", rr.TextLog(f"[{edit_index}] {scene.scenario_id}: {label}", level=rr.TextLogLevel.INFO))
            log_map(rec, root, scene, origin, static=False)
            agents = log_tracks(rec, root, scene, origin, static=False)
            for gone in sorted(self._agents.get(root, set()) - agents):
                rec.log(f"{root}/agents/{rr.escape_entity_path_part(gone)}", rr.Clear(recursive=True))
            self._agents[root] = agents
            log_boxes(rec, root, scene, scene.current_step, origin)
            log_prediction_stages(rec, root, prediction, origin)
            metrics = log_metrics(rec, root, prediction, self._styles)
            log_timings(rec, root, prediction, self._styles)
            if compare is not None:
                log_prediction_stages(rec, f"{root}/compare", compare, origin, compare=True)
                log_metrics(rec, f"{root}/compare", compare, self._styles, series_prefix="compare ")
            elif self._had_compare.get(root):
                rec.log(f"{root}/compare", rr.Clear(recursive=True))
            self._had_compare[root] = compare is not None
            note = f"edit {edit_index}: {label}"
            if compare is not None:
                note += f"\n\ncompare model: {compare_model or 'second model'} (under `compare/`)"
            _log_text(rec, root, describe(prediction, origin, model=model, note=note, metrics=metrics), static=False)

    def flush(self) -> None:
        """Write what is logged so far to the file (its size then tells how big it is)."""
        with self._lock:
            if not self._closed:
                self._rec.flush()

    def close(self) -> None:
        """Flush and disconnect: the file is complete afterwards. Safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._rec.flush()
            self._rec.disconnect()

    def __enter__(self) -> SceneRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
