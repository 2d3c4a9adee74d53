"""ScenarioNet reader: one pickled scenario dict per file (nuScenes, Waymo, nuPlan, ... converted).

Format: ScenarioNet's scenario description (its own documentation); what this reader takes
from a file is listed below and in docs/design.md (Data). A file is a pickle, so it is loaded with
:class:`SafeUnpickler`, which builds only numpy arrays / dtypes / scalars, builtin containers
and ``collections.defaultdict`` / ``OrderedDict``; any other class is refused before anything
is imported or called.

What becomes of a file (:func:`read_scenarionet`, :func:`read_log`):

* Tracks: position[:, :2], heading, valid, size (length/width or ``size`` (T, 3); the value at
  the track's first valid step, so no later sample). Types: VEHICLE -> vehicle, PEDESTRIAN ->
  pedestrian, CYCLIST -> cyclist, TRAFFIC_CONE / TRAFFIC_BARRIER -> construction, other known
  ones see :data:`TRACK_TYPES`, the rest unknown. Non-finite positions or headings at valid
  steps are marked invalid (one DataRepairWarning with the count). The file's velocities are
  NOT read: velocity comes from positions by backward differences
  (:func:`pih.data.kinematics.backward_velocity`), never from a later sample.
* Lanes (``LANE_*``): ``polyline`` is the centreline in driving direction; LaneGraph wants
  boundaries, so they are the centreline offset by +- half the lane width (Waymo ``width``
  holds per-point distances to the left / right boundary: their mean, median over the lane;
  else 3.5 m), which keeps LaneGraph's centreline (mean of the boundaries) on the file's.
  ``LANE_SURFACE_UNSTRUCTURE`` (nuScenes junction connectors; in older nuScenes files a lane
  with ``speed_limit_kmh`` and no ``polygon``) -> is_intersection; ``LANE_BIKE_LANE`` -> BIKE.
  Lane ids are strings in the file: numeric unique ids keep their value, else lanes are
  numbered in file order; ``extras["lane_ids"]`` maps our id -> the file's id. References to
  lanes absent from the file are dropped (DataRepairWarning). A file with no topology keys at
  all (older nuScenes converter) gets successors / predecessors rebuilt from geometry
  (:func:`rebuild_successors`); neighbours then stay empty.
* Map areas (display only): lane polygons and ``DRIVEWAY`` polygons -> drivable areas;
  ``CROSSWALK`` / ``CROSS_WALK`` polygons or polylines -> crosswalks (the two long sides of
  their oriented bounding box). Road lines and road edges (including ``ROAD_EDGE_SIDEWALK``
  polygons, which are not drivable) have no place in MapAreas and are skipped, as are
  traffic lights, stop signs and speed bumps.
* The map is cropped to lanes and areas within :data:`CROP_RADIUS_M` of any valid agent
  position (Waymo files carry a large map).
* Target and current step: see :func:`choose_target`. ``extras``: format, dataset, map,
  source_id, tracks_to_predict, sdc_id, lane_ids, drives_on_left (True for nuScenes Singapore
  maps: left-hand traffic; the lanes' driving direction already encodes it).
"""

from __future__ import annotations

import io
import math
import pickle
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pih.data.kinematics import backward_velocity
from pih.data.windows import cut_track_windows, safe_id, zero_velocity_at_run_starts
from pih.errors import DataFormatError, DataRepairWarning, SceneError
from pih.scene import CATEGORY_FOCAL, CATEGORY_SCORED, AgentTracks, LaneGraph, MapAreas, Scene, lanes_near_points

name = "scenarionet"

#: ScenarioNet track types -> pih.scene.AGENT_TYPES (anything else: unknown).
TRACK_TYPES: dict[str, str] = {
    "VEHICLE": "vehicle",
    "PEDESTRIAN": "pedestrian",
    "CYCLIST": "cyclist",
    "BICYCLE": "cyclist",
    "MOTORCYCLIST": "motorcyclist",
    "MOTORCYCLE": "motorcyclist",
    "BUS": "bus",
    "TRAFFIC_CONE": "construction",
    "TRAFFIC_BARRIER": "construction",
    "CONSTRUCTION": "construction",
    "TRAFFIC_LIGHT": "static",
    "TRAFFIC_SIGN": "static",
    "STATIC": "static",
    "OTHER": "unknown",
    "UNSET": "unknown",
}
#: Files that sit beside scenario files in a ScenarioNet dataset and are not scenarios.
NOT_SCENARIOS = ("dataset_summary.pkl", "dataset_mapping.pkl")
DEFAULT_LANE_WIDTH_M = 3.5
HISTORY_STEPS = 20  # 2 s at 10 Hz
FUTURE_STEPS = 30  # 3 s
CROP_RADIUS_M = 200.0
#: Geometric successor rebuild: B follows A when B starts within this of A's end ...
LINK_DISTANCE_M = 1.5
#: ... and their headings there agree within this.
LINK_ANGLE_DEG = 40.0
#: Windows keep lanes within this of the focal agent (pih.data.windows.cut_track_windows).
WINDOW_MAP_RADIUS_M = 150.0
#: nuScenes annotates at 2 Hz; ScenarioNet interpolates to 10 Hz: keyframes every 5 steps.
NUSCENES_KEYFRAME_PERIOD = 5


# ------------------------------------------------------------------------------- unpickling


def _safe_globals() -> dict[tuple[str, str], object]:
    import builtins
    import collections

    try:
        from numpy._core import multiarray as ma
        from numpy._core import numeric as nu
    except ImportError:  # numpy < 2
        from numpy.core import multiarray as ma  # type: ignore[no-redef]
        from numpy.core import numeric as nu  # type: ignore[no-redef]
    allowed: dict[tuple[str, str], object] = {}
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[(mod, "_reconstruct")] = ma._reconstruct
        allowed[(mod, "scalar")] = ma.scalar
    for mod in ("numpy.core.numeric", "numpy._core.numeric"):
        if hasattr(nu, "_frombuffer"):
            allowed[(mod, "_frombuffer")] = nu._frombuffer
    allowed[("numpy", "ndarray")] = np.ndarray
    allowed[("numpy", "dtype")] = np.dtype
    # numpy >= 1.25 pickles dtypes of some kinds by their class (numpy.dtypes.Float64DType ...).
    import numpy.dtypes as npd

    for attr in dir(npd):
        obj = getattr(npd, attr)
        if isinstance(obj, type) and issubclass(obj, np.dtype):
            allowed[("numpy.dtypes", attr)] = obj
    for attr in (
        "dict",
        "list",
        "tuple",
        "set",
        "frozenset",
        "slice",
        "complex",
        "int",
        "float",
        "bool",
        "str",
        "bytes",
        "bytearray",
        "range",
    ):
        allowed[("builtins", attr)] = getattr(builtins, attr)
        allowed[("__builtin__", attr)] = getattr(builtins, attr)  # protocol-2 pickles of Python 2
    import _codecs

    # Protocol-2 pickles store bytes (e.g. array data) as _codecs.encode(text, "latin1"): a pure
    # text-to-bytes function of the standard codecs.
    allowed[("_codecs", "encode")] = _codecs.encode
    allowed[("collections", "defaultdict")] = collections.defaultdict
    allowed[("collections", "OrderedDict")] = collections.OrderedDict
    return allowed


_ALLOWED: dict[tuple[str, str], object] | None = None


class SafeUnpickler(pickle.Unpickler):
    """An Unpickler that builds only numpy arrays / dtypes / scalars, builtin containers,
    ``collections.defaultdict`` / ``OrderedDict`` and ``_codecs.encode`` (protocol-2 bytes) (an explicit allow-list:
    no ``eval``, ``exec``,
    ``getattr``, ``__import__``, ``os.system``, no classes of the converter such as
    ``__main__.AgentType``). Anything else raises DataFormatError before it is imported."""

    def __init__(self, file, path: object = "<pickle>") -> None:
        super().__init__(file)
        self._path = path

    def find_class(self, module: str, name: str):  # noqa: D401
        global _ALLOWED
        if _ALLOWED is None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # numpy.core is a deprecated shim in numpy 2
                _ALLOWED = _safe_globals()
        obj = _ALLOWED.get((module, name))
        if obj is None:
            raise DataFormatError(self._path, f"refusing to unpickle class {module}.{name}")
        return obj

    def persistent_load(self, pid):
        raise DataFormatError(self._path, "refusing to unpickle a persistent id")


def safe_load(path: Path | str) -> object:
    """Unpickle ``path`` with :class:`SafeUnpickler`; every failure is a one-line DataFormatError."""
    path = Path(path)
    if not path.is_file():
        raise DataFormatError(path, "file is missing" if not path.exists() else "not a file")
    data = path.read_bytes()
    if not data:
        raise DataFormatError(path, "file is empty")
    try:
        return SafeUnpickler(io.BytesIO(data), path).load()
    except DataFormatError:
        raise
    except EOFError:
        raise DataFormatError(path, "not a complete pickle (file truncated?)") from None
    except (
        pickle.UnpicklingError,
        ValueError,
        TypeError,
        KeyError,
        IndexError,
        AttributeError,
        OverflowError,
        MemoryError,
        UnicodeDecodeError,
        RecursionError,
    ) as e:
        msg = str(e).splitlines()[0] if str(e) else ""
        raise DataFormatError(
            path, f"not a readable pickle ({e.__class__.__name__}{': ' + msg if msg else ''})"
        ) from None


# ------------------------------------------------------------------------------ small helpers


def _array(value: object, path: Path, what: str, ndim: tuple[int, ...] = (1, 2)) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataFormatError(path, f"{what} is not numeric") from None
    if arr.ndim not in ndim:
        raise DataFormatError(path, f"{what} has shape {arr.shape}")
    return arr


def _points(value: object, path: Path, what: str) -> np.ndarray | None:
    """A [P, 2|3] polyline, or None when it is malformed (the caller counts and skips it)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if arr.ndim != 2 or arr.shape[1] not in (2, 3) or len(arr) == 0 or not np.isfinite(arr).all():
        return None
    return arr


def _dedupe(points: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points[:, :2], axis=0), axis=-1) > eps])
    return points[keep]


def _warn(path: Path, msg: str) -> None:
    warnings.warn(f"{path}: {msg}", DataRepairWarning, stacklevel=3)


def _ref_id(x: object) -> str | None:
    """A referenced feature id: a plain id, or Waymo's neighbour dict {'feature_id': ...}."""
    if isinstance(x, dict):
        x = x.get("feature_id", x.get("id"))
    if x is None or isinstance(x, (dict, list, tuple, set)):
        return None
    if isinstance(x, (float, np.floating)) and float(x).is_integer():
        x = int(x)
    return str(x)


# -------------------------------------------------------------------------------------- lanes


def offset_boundaries(centerline: np.ndarray, half_width_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) boundaries: ``centerline`` [P, 2|3] moved by +- ``half_width_m`` along its
    left normal (vertex normals: mean of the adjacent segments' directions)."""
    xy = centerline[:, :2]
    seg = np.diff(xy, axis=0)
    seg /= np.maximum(np.linalg.norm(seg, axis=-1, keepdims=True), 1e-12)
    tang = np.concatenate([seg[:1], seg[:-1] + seg[1:], seg[-1:]], axis=0)
    norm = np.linalg.norm(tang, axis=-1, keepdims=True)
    tang = np.where(norm > 1e-9, tang / np.maximum(norm, 1e-12), np.concatenate([seg, seg[-1:]], axis=0))
    left_n = np.stack([-tang[:, 1], tang[:, 0]], axis=-1)
    z = centerline[:, 2:3] if centerline.shape[1] == 3 else np.zeros((len(xy), 1))
    left = np.concatenate([xy + half_width_m * left_n, z], axis=1)
    right = np.concatenate([xy - half_width_m * left_n, z], axis=1)
    return left, right


def _half_width(feature: dict) -> float:
    w = feature.get("width")
    if w is None:
        return DEFAULT_LANE_WIDTH_M / 2
    try:
        w = np.asarray(w, dtype=np.float64)
    except (TypeError, ValueError):
        return DEFAULT_LANE_WIDTH_M / 2
    if w.ndim == 2 and w.shape[1] == 2:  # Waymo: distance to the left / right boundary per point
        per_point = np.where((w > 0.2).all(-1), w.mean(-1), np.where(w.max(-1) > 0.2, w.max(-1), np.nan))
    else:  # a full lane width, scalar or per point
        per_point = w.reshape(-1) / 2
    per_point = per_point[np.isfinite(per_point) & (per_point > 0.2)]
    if len(per_point) == 0:
        return DEFAULT_LANE_WIDTH_M / 2
    return float(np.clip(np.median(per_point), 0.75, 3.0))


def _end_directions(centerlines: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit heading at the start and at the end of each [N, C, 2] resampled centreline."""
    d0 = centerlines[:, 1] - centerlines[:, 0]
    d1 = centerlines[:, -1] - centerlines[:, -2]
    d0 /= np.maximum(np.linalg.norm(d0, axis=-1, keepdims=True), 1e-9)
    d1 /= np.maximum(np.linalg.norm(d1, axis=-1, keepdims=True), 1e-9)
    return d0, d1


def rebuild_successors(
    centerlines: np.ndarray,
    max_distance_m: float = LINK_DISTANCE_M,
    max_angle_deg: float = LINK_ANGLE_DEG,
    chunk: int = 1024,
) -> list[list[int]]:
    """Successor rows rebuilt from geometry, for maps that carry no topology.

    ``centerlines`` [N, C, 2] in driving direction. Lane b follows lane a when b's start lies
    within ``max_distance_m`` of a's end and their headings there agree within
    ``max_angle_deg``. All pairs of lane endpoints at once (numpy, in row chunks so a few
    thousand lanes stay small). Returns one list of successor row indices per lane.
    """
    n = len(centerlines)
    if n == 0:
        return []
    start_dir, end_dir = _end_directions(centerlines)
    starts = centerlines[:, 0]
    ends = centerlines[:, -1]
    cos_min = math.cos(math.radians(max_angle_deg))
    out: list[list[int]] = [[] for _ in range(n)]
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        d = np.linalg.norm(ends[lo:hi, None, :] - starts[None, :, :], axis=-1)  # [n_chunk, N]
        agree = end_dir[lo:hi] @ start_dir.T  # [n_chunk, N] cosines
        link = (d <= max_distance_m) & (agree >= cos_min)
        link[np.arange(hi - lo), np.arange(lo, hi)] = False
        for a, b in zip(*np.nonzero(link)):
            out[lo + int(a)].append(int(b))
    return out


def _lane_int_ids(ids: list[str]) -> list[int]:
    if ids and all(re.fullmatch(r"-?\d{1,18}", i) for i in ids):
        ints = [int(i) for i in ids]
        if len(set(ints)) == len(ints) and all(i != -1 for i in ints):
            return ints
    return list(range(len(ids)))


@dataclass(frozen=True)
class _MapParts:
    lanes: LaneGraph
    areas: MapAreas
    lane_ids: dict[int, str]
    rebuilt: bool


def _read_map(features: object, path: Path, dataset: str) -> _MapParts:
    if features is None:
        features = {}
    if not isinstance(features, dict):
        raise DataFormatError(path, f"map_features is a {type(features).__name__}, expected a dict")
    bad = 0
    raw: list[tuple[str, dict, np.ndarray]] = []
    drivable: list[np.ndarray] = []
    crossings: list[tuple[np.ndarray, np.ndarray]] = []
    for fid, feat in features.items():
        if not isinstance(feat, dict):
            bad += 1
            continue
        ftype = str(feat.get("type", ""))
        if ftype.startswith("LANE_"):
            pts = _points(feat.get("polyline"), path, f"lane {fid}")
            if pts is None:
                bad += 1
                continue
            pts = _dedupe(pts)
            if len(pts) < 2:
                bad += 1
                continue
            raw.append((str(fid), feat, pts))
            poly = _points(feat.get("polygon"), path, f"lane {fid} polygon")
            if poly is not None and len(poly) >= 3:
                drivable.append(poly)
        elif ftype == "DRIVEWAY":
            poly = _points(feat.get("polygon"), path, f"driveway {fid}")
            if poly is not None and len(poly) >= 3:
                drivable.append(poly)
        elif ftype in ("CROSSWALK", "CROSS_WALK"):
            poly = _points(feat.get("polygon", feat.get("polyline")), path, f"crosswalk {fid}")
            if poly is None or len(poly) < 3:
                bad += 1
                continue
            crossings.append(crosswalk_edges(poly))
    if bad:
        _warn(path, f"skipped {bad} map features with a malformed or too short polygon/polyline")

    str_ids = [r[0] for r in raw]
    int_ids = _lane_int_ids(str_ids)
    by_str = dict(zip(str_ids, int_ids))
    has_topology = any(
        k in feat for _, feat, _ in raw for k in ("entry_lanes", "exit_lanes", "left_neighbor", "right_neighbor")
    )
    dangling = 0

    def refs(value: object) -> list[int]:
        nonlocal dangling
        if value is None:
            return []
        if not isinstance(value, (list, tuple, np.ndarray)):
            value = [value]
        out = []
        for x in value:
            rid = _ref_id(x)
            if rid is not None and rid in by_str:
                if by_str[rid] not in out:
                    out.append(by_str[rid])
            else:
                dangling += 1
        return out

    lefts, rights, inter, ltype, succ, pred, ln, rn = [], [], [], [], [], [], [], []
    for (_fid, feat, pts), lid in zip(raw, int_ids):
        left, right = offset_boundaries(pts, _half_width(feat))
        lefts.append(left)
        rights.append(right)
        ftype = str(feat.get("type"))
        connector = ftype == "LANE_SURFACE_UNSTRUCTURE" or (
            dataset == "nuscenes" and "speed_limit_kmh" in feat and "polygon" not in feat
        )
        inter.append(bool(connector))
        ltype.append("BIKE" if "BIKE" in ftype else "BUS" if "BUS" in ftype else "VEHICLE")
        s = [x for x in refs(feat.get("exit_lanes")) if x != lid]
        p = [x for x in refs(feat.get("entry_lanes")) if x != lid]
        left_n = [x for x in refs(feat.get("left_neighbor")) if x != lid]
        right_n = [x for x in refs(feat.get("right_neighbor")) if x != lid]
        succ.append(s)
        pred.append(p)
        ln.append(left_n[0] if left_n else None)
        rn.append(right_n[0] if right_n else None)
    if dangling:
        _warn(path, f"dropped {dangling} lane references to lanes absent from the file")
    try:
        lanes = LaneGraph.build(int_ids, lefts, rights, inter, ltype, succ, pred, ln, rn)
        if not has_topology and lanes.num_lanes:
            rows = rebuild_successors(lanes.centerline_m)
            succ = [[int_ids[j] for j in r] for r in rows]
            pred = [[] for _ in int_ids]
            for i, r in enumerate(rows):
                for j in r:
                    pred[j].append(int_ids[i])
            lanes = LaneGraph.build(int_ids, lefts, rights, inter, ltype, succ, pred, ln, rn)
        areas = MapAreas.build(dict(enumerate(drivable)), dict(enumerate(crossings)))
    except SceneError as e:
        raise DataFormatError(path, str(e)) from None
    return _MapParts(lanes, areas, dict(zip(int_ids, str_ids)), rebuilt=not has_topology and lanes.num_lanes > 0)


def crosswalk_edges(polygon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two long sides of a crosswalk polygon / polyline's oriented bounding box, as
    ([2, 3], [2, 3]) edges running the same way (AV2's edge1 / edge2)."""
    if len(polygon) > 3 and np.allclose(polygon[0, :2], polygon[-1, :2]):
        polygon = polygon[:-1]  # a closed ring: drop the repeated first point
    xy = polygon[:, :2]
    c = xy.mean(0)
    cov = np.cov((xy - c).T) if len(xy) > 1 else np.eye(2)
    w, v = np.linalg.eigh(cov)
    major, minor = v[:, 1], v[:, 0]
    u = (xy - c) @ major
    m = (xy - c) @ minor
    z = float(polygon[:, 2].mean()) if polygon.shape[1] == 3 else 0.0

    def edge(side: float) -> np.ndarray:
        a = c + u.min() * major + side * minor
        b = c + u.max() * major + side * minor
        return np.array([[a[0], a[1], z], [b[0], b[1], z]])

    return edge(m.min()), edge(m.max())


def _crop(parts: _MapParts, points: np.ndarray, radius_m: float) -> _MapParts:
    """Lanes / areas within ``radius_m`` of ``points`` [Q, 2] (coarsened to a 10 m grid)."""
    if len(points) == 0:
        return parts
    cells = np.unique(np.round(points / 10.0), axis=0) * 10.0
    r = radius_m + 7.5
    lanes = parts.lanes
    if lanes.num_lanes:
        keep = (
            lanes_near_points(lanes, cells, r)
            if len(cells) * lanes.num_lanes < 4_000_000
            else _near_vertices(lanes.centerline_m, cells, r)
        )
        if not keep.all():
            lanes = lanes.select(keep)
    ar = parts.areas

    def near(arr: np.ndarray, valid: np.ndarray) -> np.ndarray:
        if len(arr) == 0:
            return np.zeros(0, dtype=bool)
        return _near_vertices(np.where(valid[..., None], arr[..., :2], np.inf), cells, r)

    keep_da = near(ar.drivable_area_m, ar.drivable_area_valid)
    keep_cw = near(ar.crosswalk_edge1_m, ar.crosswalk_edge1_valid)
    areas = MapAreas(
        drivable_area_id=ar.drivable_area_id[keep_da],
        drivable_area_m=ar.drivable_area_m[keep_da],
        drivable_area_valid=ar.drivable_area_valid[keep_da],
        crosswalk_id=ar.crosswalk_id[keep_cw],
        crosswalk_edge1_m=ar.crosswalk_edge1_m[keep_cw],
        crosswalk_edge1_valid=ar.crosswalk_edge1_valid[keep_cw],
        crosswalk_edge2_m=ar.crosswalk_edge2_m[keep_cw],
        crosswalk_edge2_valid=ar.crosswalk_edge2_valid[keep_cw],
    )
    kept = set(lanes.lane_id.tolist())
    return _MapParts(lanes, areas, {k: v for k, v in parts.lane_ids.items() if k in kept}, parts.rebuilt)


def _near_vertices(lines: np.ndarray, cells: np.ndarray, r: float) -> np.ndarray:
    """[N] any vertex of [N, P, 2] within ``r`` of any of ``cells`` [Q, 2] (row-chunked)."""
    out = np.zeros(len(lines), dtype=bool)
    for lo in range(0, len(lines), 256):
        chunk = lines[lo : lo + 256]
        d = np.linalg.norm(chunk[:, :, None, :] - cells[None, None], axis=-1)  # [n, P, Q]
        out[lo : lo + 256] = (d <= r).any(axis=(1, 2))
    return out


# ------------------------------------------------------------------------------------- tracks


def _timestamps(meta: dict, length: int, path: Path) -> np.ndarray:
    ts = meta.get("ts")
    if ts is not None:
        try:
            t = np.asarray(ts, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            t = None
        if t is not None and len(t) == length and np.isfinite(t).all() and (length < 2 or np.all(np.diff(t) > 0)):
            return np.round((t - t[0]) * 1e9).astype(np.int64)
    rate = meta.get("sample_rate", 0.1)
    try:
        rate = float(rate)
    except (TypeError, ValueError):
        rate = 0.1
    if not (math.isfinite(rate) and rate > 0):
        rate = 0.1
    if ts is not None:
        _warn(path, f"metadata.ts is unusable (length, order or values); using sample_rate {rate} s")
    return np.round(np.arange(length) * rate * 1e9).astype(np.int64)


def _first_valid_value(arr: np.ndarray, valid: np.ndarray) -> float:
    vals = arr[valid] if valid.any() else arr
    vals = vals[np.isfinite(vals) & (vals > 0)]
    return float(vals[0]) if len(vals) else float("nan")


def _read_tracks(tracks: object, length: int | None, path: Path) -> tuple[AgentTracks, int]:
    if not isinstance(tracks, dict) or not tracks:
        raise DataFormatError(path, "no tracks")
    ids, types, pos_l, head_l, valid_l, size_l = [], [], [], [], [], []
    repaired = 0
    for tid, tr in tracks.items():
        if not isinstance(tr, dict) or not isinstance(tr.get("state"), dict):
            raise DataFormatError(path, f"track {tid} has no state dict")
        st = tr["state"]
        if "position" not in st:
            raise DataFormatError(path, f"track {tid} has no state.position")
        pos = _array(st["position"], path, f"track {tid} state.position", (2,))
        if pos.shape[1] < 2:
            raise DataFormatError(path, f"track {tid} state.position has shape {pos.shape}")
        t = len(pos)
        if length is None:
            length = t
        if t != length:
            raise DataFormatError(path, f"track {tid} has {t} steps, the scenario {length}")
        if "valid" in st:
            try:
                valid = np.asarray(st["valid"]).reshape(-1)
                valid = np.asarray(valid, dtype=np.float64) > 0.5
            except (TypeError, ValueError):
                raise DataFormatError(path, f"track {tid} state.valid is not boolean") from None
            if len(valid) != t:
                raise DataFormatError(path, f"track {tid} state.valid has {len(valid)} steps, position {t}")
        else:
            valid = np.ones(t, dtype=bool)
        if "heading" in st:
            head = _array(st["heading"], path, f"track {tid} state.heading").reshape(-1)
            if len(head) != t:
                raise DataFormatError(path, f"track {tid} state.heading has {len(head)} steps, position {t}")
        else:
            head = np.zeros(t)
        xy = pos[:, :2]
        bad = valid & ~(np.isfinite(xy).all(-1) & np.isfinite(head))
        if bad.any():
            repaired += int(bad.sum())
            valid = valid & ~bad
        if "size" in st:
            size = _array(st["size"], path, f"track {tid} state.size", (1, 2))
            if size.shape[0] != t:
                raise DataFormatError(path, f"track {tid} state.size has shape {size.shape}, position {t} steps")
            size = size.reshape(t, -1)
            length_m = _first_valid_value(size[:, 0], valid)
            width_m = _first_valid_value(size[:, 1], valid) if size.shape[1] > 1 else float("nan")
        else:
            lw = []
            for key in ("length", "width"):
                v = st.get(key)
                if v is None:
                    lw.append(float("nan"))
                    continue
                v = _array(v, path, f"track {tid} state.{key}", (0, 1, 2)).reshape(-1)
                lw.append(_first_valid_value(v, valid) if len(v) == t else _first_valid_value(v, np.ones(len(v), bool)))
            length_m, width_m = lw
        ids.append(str(tid))
        types.append(TRACK_TYPES.get(str(tr.get("type", "")).upper(), "unknown"))
        pos_l.append(np.where(valid[:, None], np.nan_to_num(xy, nan=0.0, posinf=0.0, neginf=0.0), 0.0))
        head_l.append(np.where(valid, np.nan_to_num(head), 0.0))
        valid_l.append(valid)
        size_l.append((length_m, width_m))
    if len(set(ids)) != len(ids):
        raise DataFormatError(path, "track ids are not unique")
    pos = np.stack(pos_l)
    valid = np.stack(valid_l)
    head = np.stack(head_l)
    head = np.arctan2(np.sin(head), np.cos(head))
    agents = AgentTracks(
        track_id=np.array(ids, dtype=str),
        object_type=np.array(types, dtype=str),
        object_category=np.ones(len(ids), dtype=np.int64),
        position_m=pos,
        heading_rad=head,
        velocity_mps=np.zeros_like(pos),
        valid=valid,
        size_m=np.array(size_l, dtype=np.float64),
    )
    return agents, repaired


# ------------------------------------------------------------------------------------ the log


@dataclass(frozen=True)
class ScenarioNetLog:
    """A whole ScenarioNet file: tracks over all its steps (velocities by backward differences),
    the (cropped) map, and the metadata a Scene needs."""

    path: Path
    scenario_id: str
    source_id: str
    dataset: str
    city: str
    timestamps_ns: np.ndarray
    agents: AgentTracks
    lanes: LaneGraph
    areas: MapAreas
    tracks_to_predict: list[str]
    sdc_id: str | None
    current_time_index: int | None
    lane_ids: dict[int, str]
    drives_on_left: bool
    lanes_rebuilt: bool

    @property
    def keyframe_period(self) -> int | None:
        """5 for nuScenes (2 Hz keyframes interpolated to 10 Hz; keyframes at step % 5 == 0)."""
        return NUSCENES_KEYFRAME_PERIOD if self.dataset == "nuscenes" else None

    def extras(self) -> dict:
        return {
            "format": name,
            "dataset": self.dataset,
            "map": self.city,
            "source_id": self.source_id,
            "tracks_to_predict": list(self.tracks_to_predict),
            "sdc_id": self.sdc_id,
            "lane_ids": {int(k): v for k, v in self.lane_ids.items()},
            "drives_on_left": self.drives_on_left,
            "lanes_rebuilt": self.lanes_rebuilt,
            "map_id": 0,
            "slice_id": self.source_id,
        }


def read_log(path: Path | str) -> ScenarioNetLog:
    """Read one ScenarioNet file (safely) into a :class:`ScenarioNetLog`."""
    path = Path(path)
    data = safe_load(path)
    if not isinstance(data, dict):
        raise DataFormatError(path, f"a ScenarioNet file holds a dict, this one a {type(data).__name__}")
    meta = data.get("metadata") or {}
    if not isinstance(meta, dict):
        raise DataFormatError(path, "metadata is not a dict")
    if "tracks" not in data:
        raise DataFormatError(path, "missing key 'tracks'")
    length = data.get("length")
    try:
        length = int(length) if length is not None else None
    except (TypeError, ValueError):
        raise DataFormatError(path, f"length {length!r} is not an integer") from None
    agents, repaired = _read_tracks(data["tracks"], length, path)
    if repaired:
        _warn(path, f"marked {repaired} track steps with non-finite position or heading invalid")
    t = agents.num_timesteps
    if t < 2:
        raise DataFormatError(path, f"scenario has {t} step(s)")
    timestamps = _timestamps(meta, t, path)
    import dataclasses

    agents = dataclasses.replace(agents, velocity_mps=backward_velocity(agents.position_m, agents.valid, timestamps))
    dataset = str(meta.get("dataset", "") or "unknown").lower()
    city = str(meta.get("map", "") or "").strip() or dataset
    source_id = str(data.get("id", meta.get("scenario_id", path.stem)))
    parts = _read_map(data.get("map_features"), path, dataset)
    pts = agents.position_m[agents.valid]
    parts = _crop(parts, pts, CROP_RADIUS_M)
    ttp_raw = meta.get("tracks_to_predict") or {}
    ttp = [str(k) for k in (ttp_raw.keys() if isinstance(ttp_raw, dict) else ttp_raw)]
    sdc = meta.get("sdc_id")
    cti = meta.get("current_time_index")
    try:
        cti = int(cti) if cti is not None else None
    except (TypeError, ValueError):
        cti = None
    return ScenarioNetLog(
        path=path,
        scenario_id=safe_id(source_id),
        source_id=source_id,
        dataset=dataset,
        city=city,
        timestamps_ns=timestamps,
        agents=agents,
        lanes=parts.lanes,
        areas=parts.areas,
        tracks_to_predict=ttp,
        sdc_id=None if sdc is None else str(sdc),
        current_time_index=cti,
        lane_ids=parts.lane_ids,
        drives_on_left=dataset == "nuscenes" and city.lower().startswith("singapore"),
        lanes_rebuilt=parts.rebuilt,
    )


def choose_target(log: ScenarioNetLog, history: int = HISTORY_STEPS, future: int = FUTURE_STEPS) -> tuple[int, int]:
    """(agent row of the target, current step) of a whole-file scene.

    Candidates in order: ``metadata.tracks_to_predict``, then ``sdc_id``. Current step: Waymo's
    ``current_time_index`` when present (moved earlier if it leaves fewer than ``future`` steps),
    and the first candidate valid there; otherwise the earliest step with ``history`` steps of
    history and ``future`` after it where the candidate is valid. A file too short for that
    takes the candidate / step with the most history + future (capped at history / future).
    The target needs at least 2 valid observed steps.
    """
    ag = log.agents
    t = ag.num_timesteps
    cands: list[int] = []
    absent = [tid for tid in log.tracks_to_predict if tid not in set(ag.track_id.tolist())]
    if absent:
        _warn(log.path, f"tracks_to_predict names {len(absent)} track(s) absent from the file ({absent[0]}, ...)")
    for tid in log.tracks_to_predict + ([log.sdc_id] if log.sdc_id is not None else []):
        hits = np.flatnonzero(ag.track_id == tid)
        if len(hits) and int(hits[0]) not in cands:
            cands.append(int(hits[0]))
    if not cands:
        raise DataFormatError(log.path, "no target: tracks_to_predict and sdc_id name no track of the file")
    steps = np.arange(t)
    seen = np.cumsum(ag.valid, axis=1)  # valid steps up to and including each step
    if log.current_time_index is not None and 0 <= log.current_time_index < t:
        cur = log.current_time_index
        if cur + future > t - 1:
            cur = max(1, t - 1 - future)
        for c in cands:
            if ag.valid[c, cur] and seen[c, cur] >= 2:
                return c, cur
    best: tuple[int, int, int] | None = None  # (score, row, step)
    for c in cands:
        ok = ag.valid[c] & (seen[c] >= 2)
        if not ok.any():
            continue
        full = ok & (steps >= history - 1) & (steps + future <= t - 1)
        if full.any():
            return c, int(np.flatnonzero(full)[0])
        score = np.minimum(steps + 1, history) + np.minimum(t - 1 - steps, future)
        score = np.where(ok, score, -1)
        s = int(np.argmax(score))
        if best is None or score[s] > best[0]:
            best = (int(score[s]), c, s)
    if best is None:
        tid = ag.track_id[cands[0]]
        raise DataFormatError(log.path, f"target {tid} has fewer than 2 valid steps (needs a history)")
    return best[1], best[2]


def read_scenarionet(path: Path | str) -> Scene:
    """The whole ScenarioNet file ``path`` as one Scene (target and current step: :func:`choose_target`)."""
    log = read_log(path)
    focal, cur = choose_target(log)
    ag = log.agents
    ttp = set(log.tracks_to_predict)
    category = np.where(np.isin(ag.track_id, list(ttp)), CATEGORY_SCORED, 1)
    category[focal] = CATEGORY_FOCAL
    agents = zero_velocity_at_run_starts(
        AgentTracks(
            track_id=ag.track_id,
            object_type=ag.object_type,
            object_category=category,
            position_m=ag.position_m,
            heading_rad=ag.heading_rad,
            velocity_mps=ag.velocity_mps.copy(),
            valid=ag.valid,
            size_m=ag.size_m,
        ),
        cur,
    )
    try:
        return Scene(
            scenario_id=log.scenario_id,
            city=log.city,
            timestamps_ns=log.timestamps_ns,
            num_observed=cur + 1,
            focal_index=focal,
            agents=agents,
            lanes=log.lanes,
            areas=log.areas,
            description=f"ScenarioNet {log.dataset} {log.source_id}",
            extras=log.extras(),
        )
    except SceneError as e:
        raise DataFormatError(path, str(e)) from None


def scenarionet_windows(path: Path | str, cfg=None) -> list[Scene]:
    """Forecasting windows of one ScenarioNet file, like :func:`pih.data.av2.cut_windows`:
    ``cfg.num_observed`` + ``cfg.num_future`` steps every ``cfg.stride``, every moving vehicle
    (vehicle / bus fully valid over the window, >= ``cfg.min_travel_m`` travelled) the focal
    agent of one scene. nuScenes windows put their current step on a 2 Hz keyframe
    (:func:`pih.data.windows.window_starts`)."""
    from pih.data.av2 import WindowConfig

    return _log_windows(read_log(path), cfg or WindowConfig())


def _log_windows(log, cfg) -> list[Scene]:
    """The windows of one read ScenarioNet log (shared by :func:`scenarionet_windows` and the converter)."""
    return cut_track_windows(
        log.scenario_id,
        log.city,
        log.timestamps_ns,
        log.agents,
        log.lanes,
        log.areas,
        cfg,
        description=f"ScenarioNet {log.dataset} {log.source_id}",
        extras=log.extras(),
        keyframe_period=log.keyframe_period,
        map_radius_m=WINDOW_MAP_RADIUS_M,
    )


# ----------------------------------------------------------------------- the format's registry API


def _is_scenario_file(p: Path) -> bool:
    return p.is_file() and p.suffix == ".pkl" and p.name not in NOT_SCENARIOS


def detect(path: Path | str) -> bool:
    """A ``.pkl`` scenario file, or a folder holding some directly."""
    path = Path(path)
    if path.is_file():
        return _is_scenario_file(path)
    return path.is_dir() and any(_is_scenario_file(p) for p in path.glob("*.pkl"))


def find(root: Path | str) -> list[Path]:
    """Every ScenarioNet scenario file at or below ``root`` (sorted; summary / mapping files skipped)."""
    root = Path(root)
    if root.is_file():
        return [root] if _is_scenario_file(root) else []
    if not root.is_dir():
        return []
    return sorted(p for p in root.rglob("*.pkl") if _is_scenario_file(p))


def select(files: list[str]) -> list[str]:
    """The ScenarioNet scenario files among ``files`` (one walk of a tree, see pih.data.formats)."""
    return [p for p in files if p.endswith(".pkl") and _is_scenario_file(Path(p))]


def read(path: Path | str) -> Scene:
    path = Path(path)
    if path.is_dir():
        raise DataFormatError(path, "a folder of ScenarioNet files: read one file (see pih.data.find_scenes)")
    return read_scenarionet(path)


# ------------------------------------------------------------------------------ conversion


@dataclass
class ConvertResult:
    """What :func:`convert_scenarionet` did: written folders, per-file errors, counted skips."""

    written: list[Path]
    files: int
    failed: list[str]  # "<file>: <reason>" (one DataFormatError each)
    skipped: dict[str, int]  # reason -> count (files or windows)
    repairs: dict[str, int]  # repair warning kind -> count of files


def _repair_kind(message: str) -> str:
    msg = message.split(": ", 1)[-1]
    return re.sub(r"\d+", "N", msg.split(" (")[0])


def convert_scenarionet(src: Path | str, out: Path | str, cfg=None, progress: bool = True) -> ConvertResult:
    """Cut every ScenarioNet file at or below ``src`` into windows (:func:`scenarionet_windows`)
    and write each as an AV2 scenario folder under ``out``.

    Nothing raises for one bad file: unreadable files are listed in ``failed``; files too short
    for a window or without a moving vehicle, and windows equal to one already written (the same
    focal track id moving the same step lengths, to 1 mm, in another file: overlapping clips of
    one log, even when each clip has its own frame; a file never merges its own windows) are
    counted in ``skipped``.
    """
    from tqdm import tqdm

    from pih.data.av2 import WindowConfig, write_scenario

    cfg = cfg or WindowConfig()
    src = Path(src)
    if not src.exists():
        raise DataFormatError(src, "no such file or directory")
    files = find(src)
    if not files:
        raise DataFormatError(src, "no ScenarioNet .pkl files found")
    out = Path(out)
    res = ConvertResult([], len(files), [], {}, {})
    seen: dict[tuple, list[tuple[Path, np.ndarray]]] = {}
    used_ids: set[str] = set()
    length = cfg.num_observed + cfg.num_future

    def skip(reason: str, n: int = 1) -> None:
        res.skipped[reason] = res.skipped.get(reason, 0) + n

    for f in tqdm(files, desc="convert", unit="file", disable=not progress):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                log = read_log(f)
            except DataFormatError as e:
                res.failed.append(str(e))
                continue
        for kind in {_repair_kind(str(w.message)) for w in caught if issubclass(w.category, DataRepairWarning)}:
            res.repairs[kind] = res.repairs.get(kind, 0) + 1
        if log.agents.num_timesteps < length:
            skip(f"file shorter than {cfg.num_observed}+{cfg.num_future} steps")
            continue
        try:
            scenes = _log_windows(log, cfg)
        except SceneError as e:
            res.failed.append(f"{f}: {e}")
            continue
        if not scenes:
            skip("file without a moving vehicle tracked over a whole window")
            continue
        for s in scenes:
            # The same focal agent over the same stretch of time, whatever the clip's frame (the
            # nuScenes clips of UniTraj are each re-centred on the ego): same id, same step lengths.
            steps_m = np.linalg.norm(np.diff(s.agents.position_m[s.focal_index], axis=0), axis=-1)
            key = (s.city, s.focal_track_id)
            if any(src_file != f and np.abs(prev - steps_m).max() < 1e-3 for src_file, prev in seen.get(key, [])):
                skip("window duplicate of one already written (overlapping clips)")
                continue
            seen.setdefault(key, []).append((f, steps_m))
            sid = s.scenario_id
            k = 1
            while sid in used_ids:
                k += 1
                sid = f"{s.scenario_id}_{k}"
            used_ids.add(sid)
            res.written.append(write_scenario(s.replace(scenario_id=sid), out))
    return res
