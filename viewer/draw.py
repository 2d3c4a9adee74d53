"""Scene and prediction geometry -> viser node specifications (pure numpy, no viser calls).

Which function draws which layer is said in ``viewer/layers.py``; colours, draw order and node
names come from ``pih.display`` (shared with the Rerun recorder).

Everything is re-centred on the focal agent's current position (``origin``) and cast to
float32 (city coordinates are in the thousands). Colours are uint8. A layer becomes few nodes:
all lanes are ONE line-segments node, all goals ONE point cloud, and so on. The app turns each
:class:`NodeSpec` into one ``client.scene.add_*`` call.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

# Colours, the draw order (Z) and the layers' node names are pih.display's: the recorder uses the
# same ones. Re-exported here for the drawing code and the tests.
from pih.display import (  # noqa: F401
    AGENT,
    BACKGROUND,
    CLUSTER_PALETTE,
    COMPARE,
    CROSSWALK,
    DRIVABLE,
    FOCAL,
    FREE_ANCHOR,
    FULL,
    FUTURE_GT,
    HISTORY,
    LANE_BOUNDARY,
    LANE_DROPPED,
    LAYER,
    ROAD_ANCHOR,
    MapGeometry,
    StageGeometry,
    Z,
    agent_boxes,
    agent_histories,
    cluster_colors,
    focal_future,
    goal_colors,
    goal_joint,
    lane_colors,
    lane_label_rows,
    map_geometry,
    path_colors,
    pick,
    prob_colors,
)
from pih.scene import Scene


def node(layer: str, child: str = "") -> str:
    """Viewer node name of ``layer`` (of pih.display.LAYERS), or of ``child`` under it."""
    base = LAYER[layer].node
    return f"{base}/{child}" if child else base


# ------------------------------------------------------------------------------ node specs


@dataclass
class NodeSpec:
    """One scene node: ``kind`` is segments | points | mesh | label; ``args`` go to add_<kind>."""

    name: str
    kind: str
    args: dict = field(default_factory=dict)


def segments_node(
    name: str, points: np.ndarray, colors: np.ndarray | Sequence[int], thickness: float
) -> NodeSpec | None:
    """A line-segments node ([N, 2, 3] float32 points, uint8 colours, screen-space thickness)."""
    if len(points) == 0:
        return None
    colors = np.asarray(colors, dtype=np.uint8)
    if colors.ndim == 2:  # per segment -> per segment end
        colors = np.repeat(colors[:, None, :], 2, axis=1)
    return NodeSpec(
        name,
        "segments",
        dict(
            points=np.ascontiguousarray(points, dtype=np.float32),
            colors=colors,
            thickness=float(thickness),
            thickness_units="screen",
        ),
    )


def points_node(
    name: str, xy: np.ndarray, z: float, colors: np.ndarray | Sequence[int], size_m: float, shape: str = "circle"
) -> NodeSpec | None:
    if len(xy) == 0:
        return None
    pts = np.empty((len(xy), 3), np.float32)
    pts[:, :2] = xy
    pts[:, 2] = z
    return NodeSpec(
        name,
        "points",
        dict(
            points=pts,
            colors=np.asarray(colors, dtype=np.uint8),
            point_size=float(size_m),
            point_shape=shape,
            precision="float32",
            point_shading="flat",
        ),
    )


def mesh_node(name: str, vertices_xy: np.ndarray, faces: np.ndarray, z: float, color: Sequence[int]) -> NodeSpec | None:
    if len(faces) == 0:
        return None
    v = np.empty((len(vertices_xy), 3), np.float32)
    v[:, :2] = vertices_xy
    v[:, 2] = z
    return NodeSpec(
        name,
        "mesh",
        dict(
            vertices=v,
            faces=np.asarray(faces, np.uint32),
            color=tuple(int(c) for c in color),
            side="double",
            flat_shading=True,
            cast_shadow=False,
            receive_shadow=False,
        ),
    )


def label_node(
    name: str, text: str, xy: np.ndarray, z: float = Z["labels"], scale: float = 0.8, anchor: str = "bottom-left"
) -> NodeSpec:
    return NodeSpec(
        name,
        "label",
        dict(text=text, position=(float(xy[0]), float(xy[1]), float(z)), font_screen_scale=scale, anchor=anchor),
    )


def polyline_segments(lines: Sequence[np.ndarray], z: float) -> tuple[np.ndarray, np.ndarray]:
    """Polylines (each [P_i, 2]) -> (segments [N, 2, 3] float32, owner line index [N])."""
    parts, owner = [], []
    for i, line in enumerate(lines):
        line = np.asarray(line)
        if len(line) >= 2:
            parts.append(np.stack([line[:-1], line[1:]], 1))
            owner.append(np.full(len(line) - 1, i))
    if not parts:
        return np.zeros((0, 2, 3), np.float32), np.zeros(0, np.int64)
    s = np.concatenate(parts)
    out = np.empty((len(s), 2, 3), np.float32)
    out[..., :2] = s
    out[..., 2] = z
    return out, np.concatenate(owner)


def array_segments(lines: np.ndarray, z: float) -> np.ndarray:
    """[L, P, 2] polylines of equal length -> [L * (P - 1), 2, 3] float32 (line-major)."""
    lines = np.asarray(lines)
    if lines.size == 0 or lines.shape[1] < 2:
        return np.zeros((0, 2, 3), np.float32)
    seg = np.stack([lines[:, :-1], lines[:, 1:]], 2).reshape(-1, 2, 2)
    out = np.empty((len(seg), 2, 3), np.float32)
    out[..., :2] = seg
    out[..., 2] = z
    return out


# ------------------------------------------------------------------------------ polygon fill


def triangulate_polygon(poly: np.ndarray) -> np.ndarray:
    """Triangulation of a polygon [P, 2] -> faces [F, 3] (indices into ``poly``; F = P - 2 for
    a simple polygon). Earcut (mapbox-earcut, C++): O(P log P) in practice, and it copes with
    self-touching map data. A closing point equal to the first is ignored; a polygon with
    fewer than 3 points or non-finite coordinates has no faces."""
    import mapbox_earcut

    pts = np.asarray(poly, dtype=np.float64).reshape(-1, 2)
    n = len(pts)
    if n >= 2 and np.array_equal(pts[0], pts[-1]):
        n -= 1
    if n < 3 or not np.isfinite(pts[:n]).all():
        return np.zeros((0, 3), np.int64)
    idx = mapbox_earcut.triangulate_float64(np.ascontiguousarray(pts[:n]), np.array([n], dtype=np.uint32))
    return np.asarray(idx, dtype=np.int64).reshape(-1, 3)


#: What one scene may send to a browser (software WebGL draws ~10k segments in ~2 s): beyond
#: these, lanes and polygons farthest from the focal agent are left out and long polylines /
#: polygons are thinned; SceneDrawing.notes says what was cut (shown in the scene panel).
MAX_LANES = 3000
MAX_POLYLINE_POINTS = 400  # per lane boundary
MAX_POLYGON_POINTS = 20_000  # per drivable-area / crosswalk polygon
MAX_AREA_POINTS = 120_000  # per layer (all drivable areas, all crosswalks)


def thin(line: np.ndarray, max_points: int) -> np.ndarray:
    """Every k-th point of a polyline / polygon ring so that at most ``max_points`` remain
    (the last point is kept)."""
    line = np.asarray(line)
    if len(line) <= max_points:
        return line
    k = int(np.ceil((len(line) - 1) / max(max_points - 1, 1)))
    out = line[::k]
    return out if np.array_equal(out[-1], line[-1]) else np.concatenate([out, line[-1:]])


def bound_polygons(
    polys: Sequence[np.ndarray],
    what: str,
    notes: list[str],
    max_points: int = MAX_POLYGON_POINTS,
    max_total: int = MAX_AREA_POINTS,
) -> list[np.ndarray]:
    """Re-centred polygons within the caps: each thinned to ``max_points``, then the nearest to
    the origin kept until ``max_total`` points; what was cut is appended to ``notes``."""
    polys = [np.asarray(p, dtype=np.float64) for p in polys if len(p)]
    thinned = sum(len(p) > max_points for p in polys)
    polys = [thin(p, max_points) for p in polys]
    if thinned:
        notes.append(f"{thinned} {what} polygon{'s' if thinned != 1 else ''} simplified (over {max_points} points)")
    total = sum(len(p) for p in polys)
    if total <= max_total:
        return polys
    near = [float(np.min(np.linalg.norm(p, axis=-1))) if np.isfinite(p).all() else np.inf for p in polys]
    kept, used = [], 0
    for i in np.argsort(near, kind="stable"):
        if used + len(polys[i]) > max_total:
            continue
        kept.append(polys[i])
        used += len(polys[i])
    notes.append(f"{len(polys) - len(kept)} of {len(polys)} {what} polygons far from the focal agent not drawn")
    return kept


def fill_polygons(polys: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Many polygons -> (vertices [V, 2], faces [F, 3]) of one mesh."""
    verts, faces, off = [], [], 0
    for p in polys:
        p = np.asarray(p, dtype=np.float64)
        f = triangulate_polygon(p)
        if len(f):
            verts.append(p)
            faces.append(f + off)
            off += len(p)
    if not faces:
        return np.zeros((0, 2)), np.zeros((0, 3), np.int64)
    return np.concatenate(verts), np.concatenate(faces)


# ------------------------------------------------------------------------------ the scene (map + agents)


class SceneDrawing:
    """Per-scene drawing data, computed once: re-centred map pieces and agent geometry.

    ``origin`` [2] (world) is the focal agent's current position; every coordinate this class
    returns is world minus origin, float32-ready.
    """

    def __init__(self, scene: Scene, obs_steps: int = 20, future_steps: int = 30) -> None:
        self.scene = scene
        self.obs_steps, self.future_steps = int(obs_steps), int(future_steps)
        foc = scene.agents
        self.origin = foc.position_m[scene.focal_index, scene.current_step].astype(np.float64).copy()
        self.heading_rad = float(foc.heading_rad[scene.focal_index, scene.current_step])
        g: MapGeometry = map_geometry(scene)
        o = self.origin
        #: What the caps (MAX_*) left out or simplified, for the UI; empty for ordinary scenes.
        self.notes: list[str] = []
        self.lane_id = np.asarray(g.lane_id, dtype=np.int64)
        self.centerline = (
            (np.asarray(g.centerline_m, dtype=np.float64) - o) if len(self.lane_id) else np.zeros((0, 2, 2))
        )
        self.is_intersection = np.asarray(g.is_intersection, dtype=bool)
        left, right = list(g.left_boundaries), list(g.right_boundaries)
        if len(self.lane_id) > MAX_LANES:
            near = np.nan_to_num(np.linalg.norm(self.centerline, axis=-1), nan=np.inf).min(-1)
            rows = np.sort(np.argsort(near, kind="stable")[:MAX_LANES])
            self.notes.append(f"showing the {MAX_LANES} lanes nearest the focal agent of {len(self.lane_id)}")
            self.lane_id, self.centerline, self.is_intersection = (
                self.lane_id[rows],
                self.centerline[rows],
                self.is_intersection[rows],
            )
            left, right = [left[r] for r in rows], [right[r] for r in rows]
        long_b = sum(len(b) > MAX_POLYLINE_POINTS for b in left + right)
        if long_b:
            self.notes.append(f"{long_b} lane boundaries simplified (over {MAX_POLYLINE_POINTS} points)")
        left = [thin(b, MAX_POLYLINE_POINTS) for b in left]
        right = [thin(b, MAX_POLYLINE_POINTS) for b in right]
        # Boundaries of every lane as segments, with their owner lane row, so a drop is a mask.
        bsegs, bown = polyline_segments([b - o for b in left] + [b - o for b in right], Z["lane_boundaries"])
        n = len(self.lane_id)
        self.boundary_segments = bsegs
        self.boundary_owner = np.where(bown >= n, bown - n, bown)
        self.centre_segments = array_segments(self.centerline, Z["lanes"])
        per = max(self.centerline.shape[1] - 1, 0) if n else 0
        self.centre_owner = np.repeat(np.arange(n), per)
        self.drivable = fill_polygons(bound_polygons([p - o for p in g.drivable_areas], "drivable-area", self.notes))
        self.crosswalks = fill_polygons(bound_polygons([p - o for p in g.crosswalks], "crosswalk", self.notes))
        boxes = agent_boxes(scene)
        self.box_corners = boxes.corners_m() - o  # [A', 4, 2]
        self.box_center = boxes.center_m - o
        self.box_yaw = boxes.yaw_rad
        self.box_is_focal = boxes.is_focal
        self.box_track = boxes.track_id
        self.histories = [(tid, xy - o, focal) for tid, xy, focal in agent_histories(scene, obs_steps)]
        self.future = focal_future(scene, future_steps) - o
        self.lane_mid = self.centerline[:, self.centerline.shape[1] // 2] if n else np.zeros((0, 2))

    # -------------------------------------------------------------- picking

    def nearest_lane(self, xy: np.ndarray, max_dist_m: float = 4.0) -> int | None:
        """Id of the lane whose centreline passes nearest the re-centred point ``xy`` (None if > max)."""
        if len(self.lane_id) == 0:
            return None
        a = self.centerline[:, :-1]
        ab = self.centerline[:, 1:] - a
        p = np.asarray(xy, dtype=np.float64)[:2]
        t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
        d = np.linalg.norm(a + t[..., None] * ab - p, axis=-1).min(-1)  # [N]
        k = int(np.argmin(d))
        return int(self.lane_id[k]) if d[k] <= max_dist_m else None

    def lane_midpoint(self, lane_id: int) -> np.ndarray:
        k = int(np.flatnonzero(self.lane_id == lane_id)[0])
        return self.lane_mid[k]

    def view_box(self, focal: int | None = None, step: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(centre [2], half extent [2]) of what the camera should show: focal history,
        ground-truth future and 60 m ahead of the agent, with a margin. ``focal`` / ``step``:
        another target agent (row) / current step than the scene's own."""
        if focal is None and step is None:
            here, heading, future = np.zeros(2), self.heading_rad, self.future
            hist = [xy for _, xy, f in self.histories if f]
        else:
            focal, step = self._who_when(focal, step)
            ag = self.scene.agents
            here = ag.position_m[focal, step] - self.origin
            heading = float(ag.heading_rad[focal, step])
            future = self.future_at(step, focal)
            hist = [xy for _, xy, f in self.histories_at(step, focal) if f]
        ahead = np.array([np.cos(heading), np.sin(heading)])
        parts = [here[None], here + ahead[None] * 60.0, here + ahead[None] * -15.0]
        if len(future):
            parts.append(future)
        parts += hist
        pts = np.concatenate(parts)
        lo, hi = pts.min(0), pts.max(0)
        centre = (lo + hi) / 2
        half = np.maximum((hi - lo) / 2 + 12.0, 25.0)
        return centre, half

    # -------------------------------------------------------------- layers

    def lanes(self, dropped: set[int] | frozenset[int]) -> list[NodeSpec]:
        drop_rows = (
            np.isin(self.lane_id, np.fromiter(dropped, np.int64, len(dropped)))
            if dropped
            else np.zeros(len(self.lane_id), bool)
        )
        keep_b = ~drop_rows[self.boundary_owner] if len(self.boundary_owner) else np.zeros(0, bool)
        keep_c = ~drop_rows[self.centre_owner] if len(self.centre_owner) else np.zeros(0, bool)
        pts = np.concatenate([self.boundary_segments[keep_b], self.centre_segments[keep_c]])
        cc = lane_colors(self.is_intersection[self.centre_owner[keep_c]])
        cols = np.concatenate([np.tile(np.asarray(LANE_BOUNDARY, np.uint8), (int(keep_b.sum()), 1)), cc])
        out = [segments_node(node("lanes"), pts, cols, 1.6)]
        if drop_rows.any():
            rows = np.flatnonzero(drop_rows)
            dash = array_segments(self.centerline[rows], Z["lanes_dropped"])
            per = self.centerline.shape[1] - 1
            dash = dash[np.tile(np.arange(per) % 2 == 0, len(rows))]
            out.append(segments_node(node("lanes") + "_dropped", dash, LANE_DROPPED, 2.5))
        return [n for n in out if n is not None]

    def lane_ids(
        self,
        dropped: set[int] | frozenset[int],
        centre: np.ndarray,
        radius_m: float = 45.0,
        limit: int = 50,
        min_gap_m: float = 7.0,
    ) -> list[NodeSpec]:
        """Lane-id labels at lane midpoints within ``radius_m`` of ``centre``, nearest first,
        skipping any label closer than ``min_gap_m`` to one already placed (no clutter)."""
        out = []
        for r in lane_label_rows(self.lane_mid, centre, radius_m, limit, min_gap_m):
            lid = int(self.lane_id[r])
            out.append(
                label_node(
                    node("lane_ids", str(lid)),
                    f"{lid}{' ✕' if lid in dropped else ''}",
                    self.lane_mid[r],
                    z=Z["lane_ids"],
                    scale=0.55,
                    anchor="center-center",
                )
            )
        return out

    def drivable_nodes(self) -> list[NodeSpec]:
        v, f = self.drivable
        n = mesh_node(node("drivable"), v, f, Z["drivable"], DRIVABLE)
        return [n] if n else []

    def crosswalk_nodes(self) -> list[NodeSpec]:
        v, f = self.crosswalks
        n = mesh_node(node("crosswalks"), v, f, Z["crosswalks"], CROSSWALK)
        return [n] if n else []

    # -------------------------------------------------------------- time: any frame, any target

    def _who_when(self, focal: int | None, step: int | None) -> tuple[int, int]:
        t = self.scene.current_step if step is None else int(np.clip(step, 0, self.scene.num_timesteps - 1))
        return (self.scene.focal_index if focal is None else int(focal)), t

    def boxes_at(self, step: int | None = None, focal: int | None = None):
        """(agent rows [A'], corners [A', 4, 2], centres [A', 2], is_focal [A']) of the agents
        valid at ``step`` (re-centred; default: the scene's current step and focal agent)."""
        focal, step = self._who_when(focal, step)
        rows = np.flatnonzero(self.scene.agents.valid[:, step])
        b = agent_boxes(self.scene, step)  # the same rows, in the same order
        return rows, b.corners_m() - self.origin, b.center_m - self.origin, rows == focal

    def histories_at(self, step: int | None = None, focal: int | None = None) -> list[tuple[str, np.ndarray, bool]]:
        """(track id, re-centred positions, is_focal) over the ``obs_steps`` steps up to ``step``
        (agents with >= 2 valid points)."""
        if step is None and focal is None:
            return self.histories
        focal, step = self._who_when(focal, step)
        ag = self.scene.agents
        lo = max(0, step + 1 - self.obs_steps)
        v = ag.valid[:, lo : step + 1]
        return [
            (str(ag.track_id[a]), ag.position_m[a, lo : step + 1][v[a]] - self.origin, a == focal)
            for a in np.flatnonzero(v.sum(1) >= 2)
        ]

    def future_at(self, step: int | None = None, focal: int | None = None) -> np.ndarray:
        """[F', 2] re-centred ground-truth future of ``focal`` after ``step`` (valid steps only)."""
        if step is None and focal is None:
            return self.future
        focal, step = self._who_when(focal, step)
        ag = self.scene.agents
        steps = np.arange(step + 1, min(step + 1 + self.future_steps, self.scene.num_timesteps))
        v = ag.valid[focal, steps]
        return ag.position_m[focal, steps][v] - self.origin

    def agent_at(self, xy: np.ndarray, step: int | None = None) -> int | None:
        """Row of the agent whose box at ``step`` contains the re-centred point ``xy`` (the
        smallest such box), or None."""
        rows, c, _, _ = self.boxes_at(step)
        if len(rows) == 0:
            return None
        p = np.asarray(xy, dtype=np.float64)[:2]
        e = np.roll(c, -1, axis=1) - c  # [A, 4, 2] edges of each convex box
        w = p - c
        cross = e[..., 0] * w[..., 1] - e[..., 1] * w[..., 0]
        inside = (cross >= 0).all(-1) | (cross <= 0).all(-1)
        if not inside.any():
            return None
        u, v = c[:, 1] - c[:, 0], c[:, 3] - c[:, 0]
        area = np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])
        k = np.flatnonzero(inside)
        return int(rows[k[np.argmin(area[k])]])

    def agent_nodes(self, step: int | None = None, focal: int | None = None) -> list[NodeSpec]:
        """Boxes (with a heading tick) of the agents valid at ``step``; the target ``focal`` is
        blue and filled."""
        _, c, centre, is_focal = self.boxes_at(step, focal)
        if len(c) == 0:
            return []
        edges = np.stack([c, np.roll(c, -1, axis=1)], 2).reshape(-1, 2, 2)  # [A*4, 2, 2]
        front_mid = (c[:, 0] + c[:, 1]) / 2
        ticks = np.stack([centre, front_mid], 1)  # heading: centre -> front
        segs = np.concatenate([edges, ticks])
        pts = np.empty((len(segs), 2, 3), np.float32)
        pts[..., :2] = segs
        pts[..., 2] = Z["agents"]
        focal_mask = np.concatenate([np.repeat(is_focal, 4), is_focal])
        out = [segments_node(node("agents"), pts, pick(focal_mask, FOCAL, AGENT), 2.2)]
        fc = c[is_focal]
        if len(fc):
            faces = np.concatenate([np.array([[0, 1, 2], [0, 2, 3]]) + 4 * k for k in range(len(fc))])
            out.append(mesh_node("/agents/focal", fc.reshape(-1, 2), faces, Z["agents_fill"], FOCAL))
            # Its outline once more above the prediction layers: at a scrubbed frame the target
            # moves away from where the (unchanged) prediction starts and would hide under it.
            outline = pts[focal_mask].copy()  # its edges and heading tick
            outline[..., 2] = Z["target_outline"]
            out.append(segments_node("/agents/target_outline", outline, FOCAL, 2.6))
        return [n for n in out if n is not None]

    def history_nodes(self, step: int | None = None, focal: int | None = None) -> list[NodeSpec]:
        hist = self.histories_at(step, focal)
        lines = [xy for _, xy, _ in hist]
        segs, own = polyline_segments(lines, Z["history"])
        if len(segs) == 0:
            return []
        focal_mask = np.array([f for _, _, f in hist])[own]
        n = segments_node(node("history"), segs, pick(focal_mask, FOCAL, HISTORY), 2.0)
        return [n] if n else []

    def future_nodes(self, step: int | None = None, focal: int | None = None) -> list[NodeSpec]:
        """Ground-truth future of the focal agent (after ``step``): dashed (so predictions below
        stay visible), drawn on top, with its end point."""
        future = self.future_at(step, focal)
        segs, _ = polyline_segments([future], Z["future_gt"])
        if len(segs) == 0:
            return []
        out = [
            segments_node(node("future_gt"), segs[::2], FUTURE_GT, 3.0),
            points_node(node("future_gt") + "_end", future[-1:], Z["future_gt"], FUTURE_GT, 0.6),
        ]
        return [n for n in out if n is not None]


# ------------------------------------------------------------------------------ the prediction (each stage)


def _xy(stage: np.ndarray, origin: np.ndarray) -> np.ndarray:
    return np.asarray(stage, dtype=np.float64) - origin


def road_anchor_nodes(g: StageGeometry, origin: np.ndarray) -> list[NodeSpec]:
    segs = array_segments(_xy(g.road_anchors, origin), Z["road_anchors"])
    n = segments_node(node("road_anchors"), segs, ROAD_ANCHOR, 2.0)
    return [n] if n else []


def free_anchor_nodes(g: StageGeometry, origin: np.ndarray) -> list[NodeSpec]:
    segs = array_segments(_xy(g.free_anchors, origin), Z["free_anchors"])
    n = segments_node(node("free_anchors"), segs, FREE_ANCHOR, 1.0)
    return [n] if n else []


def path_nodes(g: StageGeometry, origin: np.ndarray) -> list[NodeSpec]:
    """Top-L̄ lateral paths coloured by p(P) (relative to the most likely shown path); drawn
    least likely first so that the likely ones lie on top."""
    if len(g.paths) == 0:
        return []
    order = np.argsort(g.path_prob)
    segs = array_segments(_xy(g.paths[order], origin), Z["paths"])
    per = g.paths.shape[1] - 1
    cols = np.repeat(path_colors(g)[order], per, axis=0)
    n = segments_node(node("paths"), segs, cols, 3.0)
    return [n] if n else []


def goal_nodes(g: StageGeometry, origin: np.ndarray) -> list[NodeSpec]:
    """Goal candidates of the shown paths, coloured by p(g|P)·p(P) (joint, relative to the max)."""
    if len(g.goal_points) == 0:
        return []
    xy = _xy(g.goal_points, origin).reshape(-1, 2)
    order = np.argsort(goal_joint(g))  # the likely ones last: on top
    n = points_node(node("goals"), xy[order], Z["goals"], goal_colors(g)[order], 0.45)
    return [n] if n else []


def decoded_nodes(g: StageGeometry, origin: np.ndarray) -> list[NodeSpec]:
    if len(g.decoded) == 0:
        return []
    segs = array_segments(_xy(g.decoded, origin), Z["decoded"])
    per = g.decoded.shape[1] - 1
    cols = np.repeat(cluster_colors(g.decoded_cluster), per, axis=0)
    n = segments_node(node("decoded"), segs, cols, 1.3)
    return [n] if n else []


def final_nodes(
    g: StageGeometry,
    origin: np.ndarray,
    root: str = LAYER["final"].node,
    color=FULL,
    tag: str = "",
    z: float = Z["final"],
    merge_m: float = 2.5,
) -> list[NodeSpec]:
    """The K final trajectories (thick), their end points, and their score labels."""
    if len(g.trajectories) == 0:
        return []
    xy = _xy(g.trajectories, origin)
    segs = array_segments(xy, z)
    out = [
        segments_node(f"{root}/trajectories", segs, color, 4.0),
        points_node(f"{root}/endpoints", xy[:, -1], z, color, 0.6),
    ]
    # One label per group of end points closer than ``merge_m`` (scores joined, best first), so
    # that clustered modes do not stack unreadable labels on top of each other.
    groups: list[tuple[np.ndarray, list[float]]] = []
    for k in np.argsort(-g.scores):
        end = xy[k, -1]
        for gxy, scores in groups:
            if np.linalg.norm(gxy - end) < merge_m:
                scores.append(float(g.scores[k]))
                break
        else:
            groups.append((end, [float(g.scores[k])]))
    for rank, (end, scores) in enumerate(groups):
        # The compared model's labels sit left of its end points, the full model's right of them.
        out.append(
            label_node(
                f"{root}/labels/{rank}",
                tag + " / ".join(f"{v:.2f}" for v in scores),
                end,
                scale=0.7,
                anchor="center-right" if tag.startswith("road") else "center-left",
            )
        )
    return [n for n in out if n is not None]
