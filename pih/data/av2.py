"""Argoverse 2 reader and writer: motion-forecasting scenario folders and sensor logs.

A scenario folder holds ``scenario_<id>.parquet`` (one row per track and timestep) and
``log_map_archive_<id>.json``. Sensor logs hold ``annotations.feather`` (cuboids in the ego
frame of each sweep), ``city_SE3_egovehicle.feather`` (ego poses) and ``map/*.json``; they
are cut into forecasting windows that are written as scenario folders, so every later tool
reads one format.
"""

from __future__ import annotations

import json
import operator
import os
import warnings
from dataclasses import dataclass
from itertools import chain
from pathlib import Path

import numpy as np

from pih.errors import DataFormatError, DataRepairWarning, SceneError
from pih.kinematics import backward_velocity
from pih.scene import (
    AGENT_TYPES,
    LANE_TYPES,
    NO_LANE,
    AgentTracks,
    LaneGraph,
    MapAreas,
    Scene,
    pad_ids,
    pad_prefix,
    unpad,
)

SCENARIO_COLUMNS = (
    "observed",
    "track_id",
    "object_type",
    "object_category",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
    "scenario_id",
    "start_timestamp",
    "end_timestamp",
    "num_timestamps",
    "focal_track_id",
    "city",
    "map_id",
    "slice_id",
)
#: Optional columns this project adds (AV2 readers ignore them): agent box size when known.
SIZE_COLUMNS = ("length_m", "width_m")
DESCRIPTION_KEY = b"pih_description"
#: Parquet schema metadata key holding Scene.extras as JSON (e.g. the synthetic behaviour label).
EXTRAS_KEY = b"pih_extras"


# ------------------------------------------------------------------------------ file helpers


def _json_kind(value: object) -> str:
    """The JSON name of a decoded value's type (for errors)."""
    names = {list: "array", str: "string", bool: "boolean", int: "number", float: "number", dict: "object"}
    return "null" if value is None else names.get(type(value), type(value).__name__)


def _read_json(path: Path) -> dict:
    # orjson: a map archive decodes ~3x faster than with the json module (reading is most of `pih eval`).
    import orjson

    if not path.is_file():  # also keeps a FIFO or a device from being read (a stat: a few us)
        raise DataFormatError(path, "file is missing")
    try:
        data = orjson.loads(path.read_bytes())
    except orjson.JSONDecodeError as e:
        raise DataFormatError(path, f"not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise DataFormatError(path, "map JSON must be an object")
    return data


def _read_table(path: Path, kind: str):
    """Read a parquet or feather file into a pyarrow Table with one-line errors."""
    import pyarrow as pa
    import pyarrow.feather as feather
    import pyarrow.parquet as pq

    if not path.is_file():
        raise DataFormatError(path, "file is missing")
    try:
        # ParquetFile.read skips read_table's dataset discovery (half the time on a small file); one
        # thread and no pre-buffering: a scenario file is small, and `pih eval` reads in several processes.
        if kind == "parquet":
            return pq.ParquetFile(path, pre_buffer=False).read(use_threads=False)
        return feather.read_table(path)
    except (pa.ArrowInvalid, pa.ArrowIOError, OSError) as e:
        msg = str(e).splitlines()[0] if str(e) else e.__class__.__name__
        raise DataFormatError(path, f"not a readable {kind} file ({msg})") from None


def _require_columns(table, path: Path, columns: tuple[str, ...]) -> None:
    """A one-line error naming the columns missing from ``table`` (a Table, or a dict of its columns by name)."""
    have = table if isinstance(table, dict) else set(table.column_names)  # the property builds a new list each time
    missing = [c for c in columns if c not in have]
    if missing:
        raise DataFormatError(path, f"missing columns {missing}")


def _points(items: list[dict], path: Path, what: str) -> np.ndarray:
    try:
        return _xyz(items)
    except Exception:  # noqa: BLE001 - a point without z, or a malformed one: the checked path below
        pass
    try:
        pts = np.array([[p["x"], p["y"], p.get("z", 0.0)] for p in items], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as e:
        raise DataFormatError(path, f"{what} has a malformed point ({e})") from None
    return pts.reshape(-1, 3)


# -------------------------------------------------------------------------------------- map


@dataclass(frozen=True)
class MapData:
    """Everything a map archive holds, as the scene model's parts."""

    lanes: LaneGraph
    areas: MapAreas


#: The three coordinates of an AV2 map point, in one C call per point.
_XYZ = operator.itemgetter("x", "y", "z")


def _xyz(items, count: int | None = None) -> np.ndarray:
    """[P, 3] coordinates of AV2 points (a list, or an iterable of ``count`` points) that all have
    x, y and z. Raises on anything else (the caller then takes its checked path, which says what
    is wrong)."""
    n = len(items) if count is None else count
    return np.fromiter(chain.from_iterable(map(_XYZ, items)), np.float64, count=3 * n).reshape(-1, 3)


@dataclass(frozen=True)
class _LaneColumns:
    """The lane segments of a map archive as columns, before validation of the geometry.

    left_points / right_points [sum P, 3] every left (right) boundary point, lane by lane;
    left_counts / right_counts [N] points per boundary; successors / predecessors (ids [N, S],
    valid [N, S]) with dangling references already dropped (``dangling`` counts every one dropped).
    """

    left_points: np.ndarray
    right_points: np.ndarray
    left_counts: np.ndarray
    right_counts: np.ndarray
    is_intersection: list
    lane_type: list
    successors: tuple[np.ndarray, np.ndarray]
    predecessors: tuple[np.ndarray, np.ndarray]
    left_neighbor_id: list
    right_neighbor_id: list
    left_mark_type: list
    right_mark_type: list
    dangling: int


_INT64_MIN, _INT64_MAX = -(2**63), 2**63 - 1
#: Most timesteps a scenario file may declare (AV2 has 110; this only bounds a hostile file).
MAX_TIMESTEPS = 100_000

#: The fields of a lane segment the reader uses, and the value of each when the lane lacks it.
_LANE_FIELDS: tuple[tuple[str, object], ...] = (
    ("left_lane_boundary", None),
    ("right_lane_boundary", None),
    ("is_intersection", False),
    ("lane_type", "VEHICLE"),
    ("left_lane_mark_type", "UNKNOWN"),
    ("right_lane_mark_type", "UNKNOWN"),
    ("successors", None),
    ("predecessors", None),
    ("left_neighbor_id", None),
    ("right_neighbor_id", None),
)
#: Every field of a lane in one C call (a lane lacking one takes the ``.get`` form).
_LANE_GET = operator.itemgetter(*(k for k, _ in _LANE_FIELDS))
_NONE_TYPE = type(None)
_LANE_TYPE_SET = frozenset(LANE_TYPES)


def _lane_field_rows(segs: list) -> list[tuple]:
    try:
        return list(map(_LANE_GET, segs))
    except KeyError:  # an optional field left out: its default, as dict.get gives it
        return [tuple(v.get(k, d) for k, d in _LANE_FIELDS) for v in segs]


def _lane_columns_fast(segs: list, ids: list[int]) -> _LaneColumns | None:
    """:func:`_lane_columns_checked` for a well-formed archive, with whole-map list and numpy
    passes instead of one Python pass per lane and point. None (or an exception) when anything
    is unusual: the checked path then builds the columns or raises its one-line error."""
    n = len(segs)
    lb, rb, inter, lane_type, lm, rm, succ, pred, ln, rn = zip(*_lane_field_rows(segs))
    counts = np.fromiter(map(len, chain(lb, rb)), np.int64, count=2 * n)  # [2N] left boundaries, then right
    points = _xyz(chain(chain.from_iterable(lb), chain.from_iterable(rb)), int(counts.sum()))  # [sum P, 3]
    left_counts, right_counts = counts[:n], counts[n:]
    left_points, right_points = np.split(points, [int(left_counts.sum())])
    if not set(map(type, inter)) <= {bool} or not set(lane_type) <= _LANE_TYPE_SET:
        return None  # a non-boolean is_intersection, an unknown lane type: the checked path names the lane
    known = set(ids)
    dangling = 0

    def refs(column: tuple) -> tuple[np.ndarray, np.ndarray]:
        nonlocal dangling
        rows = column if set(map(type, column)) <= {list} else [x or [] for x in column]
        raw = list(chain.from_iterable(rows))
        types = set(map(type, raw))
        if not set(map(type, rows)) <= {list} or not types <= {int, str}:
            raise TypeError("reference")  # a malformed reference: the checked path names it
        per_lane = np.fromiter(map(len, rows), np.int64, count=n)  # [N]
        flat = list(map(int, raw)) if str in types else raw  # a digit string converts, as lane ids do
        flat_ids = np.fromiter(flat, np.int64, count=len(flat))  # an id beyond int64 raises: the checked path drops it
        if known.issuperset(flat):  # the common case: every reference kept
            return pad_prefix(flat_ids, per_lane, max(int(per_lane.max()), 1), NO_LANE)
        keep = np.fromiter(map(known.__contains__, flat), bool, count=len(flat))
        dangling += int(len(flat) - np.count_nonzero(keep))
        kept = np.bincount(np.repeat(np.arange(n), per_lane)[keep], minlength=n)  # [N] references kept per lane
        return pad_prefix(flat_ids[keep], kept, max(int(kept.max()), 1), NO_LANE)

    def neighbours(column: tuple) -> list[int | None]:
        nonlocal dangling
        types = set(map(type, column))
        if not types <= {int, str, _NONE_TYPE}:
            raise TypeError("neighbour")  # a malformed neighbour: the checked path names it
        conv = [None if x is None else int(x) for x in column] if str in types else list(column)
        absent = set(conv) - known
        absent.discard(None)
        if not absent:
            return conv
        dangling += sum(1 for x in conv if x in absent)
        return [None if x in absent else x for x in conv]

    return _LaneColumns(
        left_points=left_points,
        right_points=right_points,
        left_counts=left_counts,
        right_counts=right_counts,
        is_intersection=list(inter),
        lane_type=list(lane_type),
        successors=refs(succ),
        predecessors=refs(pred),
        left_neighbor_id=neighbours(ln),
        right_neighbor_id=neighbours(rn),
        left_mark_type=list(lm) if set(map(type, lm)) <= {str} else [str(x) for x in lm],
        right_mark_type=list(rm) if set(map(type, rm)) <= {str} else [str(x) for x in rm],
        dangling=dangling,
    )


def _lane_columns_checked(segs: list, ids: list[int], path: Path) -> _LaneColumns:
    """The lane columns, one lane at a time: the first bad lane raises its one-line error."""
    known = set(ids)
    dangling = 0

    def lane_ref(v: dict, key: str, x: object) -> int:
        """One referenced lane id (an integer or a digit string, as lane ids are read), or the
        one-line error of a malformed reference (bools, floats, other text, containers)."""
        try:
            if type(x) in (int, str):
                return int(x)  # type: ignore[call-overload]
        except ValueError:
            pass
        raise DataFormatError(path, f"lane {v.get('id')} {key} holds {x!r}, not a lane id")

    def refs(v: dict, key: str) -> list[int]:
        nonlocal dangling
        xs = v.get(key) or []
        if not isinstance(xs, list):
            raise DataFormatError(path, f"lane {v.get('id')} {key} must be a list of lane ids, not {type(xs).__name__}")
        out = []
        for x in xs:
            ref = lane_ref(v, key, x)
            if ref in known:
                out.append(ref)
            else:
                dangling += 1
        return out

    def neighbour(v: dict, key: str) -> int | None:
        nonlocal dangling
        x = v.get(key)
        if x is None:
            return None
        ref = lane_ref(v, key, x)
        if ref not in known:
            dangling += 1
            return None
        return ref

    cols: dict[str, list] = {k: [] for k in ("inter", "type", "succ", "pred", "ln", "rn", "lm", "rm")}
    # Every boundary point of the map in one array (one numpy call, not one per boundary).
    flat: list[tuple] = []
    counts: list[int] = []
    for lane_id, v in zip(ids, segs):
        for side in ("left", "right"):
            key = f"{side}_lane_boundary"
            if key not in v:
                raise DataFormatError(path, f"lane {lane_id} has no {key}")
            items = v[key]
            try:
                flat += [(p["x"], p["y"], p.get("z", 0.0)) for p in items]
            except (KeyError, TypeError, AttributeError) as e:
                raise DataFormatError(path, f"lane {lane_id} {key} has a malformed point ({e})") from None
            counts.append(len(items))
        lane_type = str(v.get("lane_type", "VEHICLE"))
        if lane_type not in LANE_TYPES:
            raise DataFormatError(path, f"lane {lane_id} has unknown lane_type {lane_type!r}")
        inter = v.get("is_intersection", False)
        if type(inter) is not bool:  # "false" (text), 0, null: bool() would read "false" as True
            raise DataFormatError(
                path, f"lane {lane_id} is_intersection must be true or false, not {json.dumps(inter)}"
            )
        cols["inter"].append(inter)
        cols["type"].append(lane_type)
        cols["succ"].append(refs(v, "successors"))
        cols["pred"].append(refs(v, "predecessors"))
        cols["ln"].append(neighbour(v, "left_neighbor_id"))
        cols["rn"].append(neighbour(v, "right_neighbor_id"))
        cols["lm"].append(str(v.get("left_lane_mark_type", "UNKNOWN")))
        cols["rm"].append(str(v.get("right_lane_mark_type", "UNKNOWN")))
    try:
        pts = np.array(flat, dtype=np.float64).reshape(-1, 3)
    except (TypeError, ValueError) as e:
        raise DataFormatError(path, f"a lane boundary has a malformed point ({e})") from None
    n_pts = np.asarray(counts, dtype=np.int64)  # [2N] left of lane 0, right of lane 0, left of lane 1, ...
    left_pt = np.repeat(np.arange(len(n_pts)) % 2 == 0, n_pts)  # [sum P] True: a left boundary's point
    return _LaneColumns(
        left_points=pts[left_pt],
        right_points=pts[~left_pt],
        left_counts=n_pts[0::2],
        right_counts=n_pts[1::2],
        is_intersection=cols["inter"],
        lane_type=cols["type"],
        successors=pad_ids(cols["succ"]),
        predecessors=pad_ids(cols["pred"]),
        left_neighbor_id=cols["ln"],
        right_neighbor_id=cols["rn"],
        left_mark_type=cols["lm"],
        right_mark_type=cols["rm"],
        dangling=dangling,
    )


def read_map(path: Path | str) -> MapData:
    """Read an AV2 map archive JSON. Centrelines are derived from the two lane boundaries.

    Repair (documented, with one DataRepairWarning): successor / predecessor / neighbour ids
    that point at lanes absent from the archive are dropped, as the AV2 README prescribes.
    """
    path = Path(path)
    data = _read_json(path)
    raw = data.get("lane_segments")
    if raw is not None and not isinstance(raw, dict):
        raise DataFormatError(path, f"lane_segments is a JSON {_json_kind(raw)}, not an object of lanes by id")
    if not raw:
        raise DataFormatError(path, "map has no lane segments")
    try:
        ids = [int(v["id"]) for v in raw.values()]
    except (KeyError, TypeError, ValueError) as e:
        raise DataFormatError(path, f"a lane segment has no valid id ({e})") from None
    if not (min(ids) >= _INT64_MIN and max(ids) <= _INT64_MAX):
        raise DataFormatError(path, "a lane segment id is outside the 64-bit integer range")
    segs = list(raw.values())
    try:
        cols = _lane_columns_fast(segs, ids)
    except Exception:  # noqa: BLE001 - anything unusual: the checked path says what is wrong
        cols = None
    if cols is None:
        cols = _lane_columns_checked(segs, ids, path)
    lc, rc = cols.left_counts, cols.right_counts
    lp, rp = cols.left_points, cols.right_points
    # The common case (every boundary long enough and finite) skips the search for the first bad one.
    if not (lc.min() >= 2 and rc.min() >= 2 and np.isfinite(lp).all() and np.isfinite(rp).all()):
        bad = []  # [N] per side: True where the boundary is short or has a non-finite point
        for counts, pts in ((lc, lp), (rc, rp)):
            finite = np.isfinite(pts).all(1)
            start = np.concatenate([[0], np.cumsum(counts)])[:-1]
            bad.append(
                (counts < 2) | ~np.logical_and.reduceat(np.append(finite, True), start) if len(pts) else counts < 2
            )
        n_pts = np.stack([lc, rc], 1).ravel()  # [2N] boundary k: lane k // 2, left when k is even
        for k in np.flatnonzero(np.stack(bad, 1).ravel())[:1]:
            what = f"lane {ids[k // 2]} {('left', 'right')[k % 2]}_lane_boundary"
            raise DataFormatError(
                path, f"{what} has fewer than 2 points" if n_pts[k] < 2 else f"{what} has non-finite coordinates"
            )
    # Padded [N, P, 3] boundaries of one width (the widest boundary's, either side): prefix masks.
    width = max(int(lc.max()), int(rc.max()), 1)
    left = pad_prefix(lp, lc, width)
    right = pad_prefix(rp, rc, width)
    if cols.dangling:
        warnings.warn(
            f"{path}: dropped {cols.dangling} lane references to lanes absent from the map",
            DataRepairWarning,
            stacklevel=2,
        )
    try:
        lanes = LaneGraph.from_padded(
            ids,
            *left,
            *right,
            cols.is_intersection,
            cols.lane_type,
            cols.successors,
            cols.predecessors,
            cols.left_neighbor_id,
            cols.right_neighbor_id,
            cols.left_mark_type,
            cols.right_mark_type,
            checked=True,  # float64, zero padding, every boundary >= 2 points and finite: checked above
        )
    except SceneError as e:
        raise DataFormatError(path, str(e)) from None

    areas_raw = data.get("drivable_areas") or {}
    cross_raw = data.get("pedestrian_crossings") or {}
    for key, value in (("drivable_areas", areas_raw), ("pedestrian_crossings", cross_raw)):
        if not isinstance(value, dict):
            raise DataFormatError(path, f"{key} is a JSON {_json_kind(value)}, not an object by id")
    try:
        areas = _areas_fast(areas_raw, cross_raw)
    except Exception:  # noqa: BLE001 - anything unusual: the checked path below says what is wrong
        areas = None
    if areas is not None:
        return MapData(lanes=lanes, areas=areas)
    try:
        drivable = {
            int(v.get("id", k)): _points(v["area_boundary"], path, f"drivable area {k}") for k, v in areas_raw.items()
        }
        cross = {
            int(v.get("id", k)): (
                _points(v["edge1"], path, f"crossing {k}"),
                _points(v["edge2"], path, f"crossing {k}"),
            )
            for k, v in cross_raw.items()
        }
    except (KeyError, TypeError, ValueError) as e:
        raise DataFormatError(path, f"malformed drivable area or crossing ({e})") from None
    return MapData(lanes=lanes, areas=MapAreas.build(drivable, cross))


def _areas_fast(areas_raw: dict, cross_raw: dict) -> MapAreas | None:
    """What read_map's checked area path and :meth:`MapAreas.build` give for well-formed areas
    (dicts of unique ids whose polygons and edges are non-empty lists of x, y, z points), with one
    numpy pass per kind of polyline; None (or an exception) for anything else."""
    area_ids = [int(v.get("id", k)) for k, v in areas_raw.items()]
    cross_ids = [int(v.get("id", k)) for k, v in cross_raw.items()]
    if len(set(area_ids)) != len(area_ids) or len(set(cross_ids)) != len(cross_ids):
        return None  # a repeated id: the dict of the checked path keeps the last polygon
    area_vals, cross_vals = areas_raw.values(), cross_raw.values()
    padded = []
    for lines in (
        [v["area_boundary"] for v in area_vals],
        [v["edge1"] for v in cross_vals],
        [v["edge2"] for v in cross_vals],
    ):
        counts = np.fromiter(map(len, lines), np.int64, count=len(lines))
        if len(lines) and counts.min() == 0:
            return None  # an empty polygon: MapAreas.build raises its error
        points = _xyz(chain.from_iterable(lines), int(counts.sum()))  # [sum P, 3]
        padded.append(pad_prefix(points, counts, max(int(counts.max()) if len(lines) else 0, 1)))
    (da, dav), (e1, e1v), (e2, e2v) = padded
    return MapAreas(
        drivable_area_id=np.asarray(area_ids, dtype=np.int64),
        drivable_area_m=da,
        drivable_area_valid=dav,
        crosswalk_id=np.asarray(cross_ids, dtype=np.int64),
        crosswalk_edge1_m=e1,
        crosswalk_edge1_valid=e1v,
        crosswalk_edge2_m=e2,
        crosswalk_edge2_valid=e2v,
    )


def map_to_json(lanes: LaneGraph, areas: MapAreas) -> dict:
    """The AV2 map-archive dict of a lane graph and its areas (inverse of :func:`read_map`)."""

    def pts(a: np.ndarray) -> list[dict]:
        return [{"x": float(p[0]), "y": float(p[1]), "z": float(p[2]) if len(p) > 2 else 0.0} for p in a]

    lane_segments = {}
    lb = unpad(lanes.left_boundary_m, lanes.left_boundary_valid)
    rb = unpad(lanes.right_boundary_m, lanes.right_boundary_valid)
    for i, lid in enumerate(lanes.lane_id):
        lid = int(lid)
        ln, rn = int(lanes.left_neighbor_id[i]), int(lanes.right_neighbor_id[i])
        lane_segments[str(lid)] = {
            "id": lid,
            "is_intersection": bool(lanes.is_intersection[i]),
            "lane_type": str(lanes.lane_type[i]),
            "left_lane_boundary": pts(lb[i]),
            "right_lane_boundary": pts(rb[i]),
            "centerline": [{"x": float(x), "y": float(y), "z": 0.0} for x, y in lanes.centerline_m[i]],
            "left_lane_mark_type": str(lanes.left_mark_type[i]),
            "right_lane_mark_type": str(lanes.right_mark_type[i]),
            "successors": [int(s) for s in lanes.successors[i][lanes.successors_valid[i]]],
            "predecessors": [int(s) for s in lanes.predecessors[i][lanes.predecessors_valid[i]]],
            "left_neighbor_id": None if ln == NO_LANE else ln,
            "right_neighbor_id": None if rn == NO_LANE else rn,
        }
    drivable = {
        str(int(i)): {"id": int(i), "area_boundary": pts(b)}
        for i, b in zip(areas.drivable_area_id, unpad(areas.drivable_area_m, areas.drivable_area_valid))
    }
    cross = {
        str(int(i)): {"id": int(i), "edge1": pts(e1), "edge2": pts(e2)}
        for i, e1, e2 in zip(
            areas.crosswalk_id,
            unpad(areas.crosswalk_edge1_m, areas.crosswalk_edge1_valid),
            unpad(areas.crosswalk_edge2_m, areas.crosswalk_edge2_valid),
        )
    }
    return {"drivable_areas": drivable, "lane_segments": lane_segments, "pedestrian_crossings": cross}


# -------------------------------------------------------------------------------- scenarios


def scenario_files(folder: Path | str) -> tuple[Path, Path]:
    """(parquet, map json) of a scenario folder, with a one-line error if either is missing."""
    folder = Path(folder)
    try:
        names = sorted(os.listdir(folder))  # one listing, not two globs (nor a stat before it)
    except OSError:
        if not folder.is_dir():
            raise DataFormatError(folder, "not a directory") from None
        raise
    parquets = [folder / n for n in names if n.startswith("scenario_") and n.endswith(".parquet")]
    maps = [folder / n for n in names if n.startswith("log_map_archive_") and n.endswith(".json")]
    if not parquets:
        raise DataFormatError(folder, "no scenario_*.parquet file in the folder")
    if not maps:
        raise DataFormatError(folder, "no log_map_archive_*.json file in the folder")
    if len(parquets) > 1 or len(maps) > 1:
        raise DataFormatError(folder, "more than one scenario or map file in the folder")
    return parquets[0], maps[0]


def is_scenario_dir(folder: Path) -> bool:
    """Whether ``folder`` is a folder holding a ``scenario_*.parquet`` entry (one listing: what
    ``folder.is_dir() and any(folder.glob("scenario_*.parquet"))`` says)."""
    try:
        names = os.listdir(folder)
    except OSError:  # not a folder, or not readable (glob finds nothing there either)
        return False
    return any(n.startswith("scenario_") and n.endswith(".parquet") for n in names)


def find_scenario_dirs(root: Path | str) -> list[Path]:
    """Every scenario folder at or below ``root`` (sorted), or [root] if it is one itself."""
    root = Path(root)
    if not root.exists():
        raise DataFormatError(root, "no such file or directory")
    if is_scenario_dir(root):
        return [root]
    return sorted({p.parent for p in root.rglob("scenario_*.parquet")})


def _is_text(col) -> bool:
    import pyarrow as pa

    return pa.types.is_string(col.type) or pa.types.is_large_string(col.type)


#: The motion columns of a scenario file, in the order of the finite check's errors.
_MOTION_COLUMNS = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")
#: The text columns of a scenario file; the fast read takes them as the dictionaries parquet stores.
_TEXT_COLUMNS = ("track_id", "object_type", "scenario_id", "focal_track_id", "city", "slice_id")


@dataclass(frozen=True)
class _Dict:
    """A text column as its dictionary: each present value once (no null, nothing unused), and the
    row codes into it. What :func:`_num_distinct`, :func:`_first` and :func:`_str_codes` need,
    without a per-row string or a dictionary_encode."""

    values: list
    codes: np.ndarray


def _clean_dict(col) -> _Dict | None:
    """A one-chunk dictionary text column as a :class:`_Dict`; None for anything else (nulls,
    unused or repeated dictionary values, several chunks), which the plain read then handles."""
    import pyarrow as pa

    if col.num_chunks != 1:
        return None
    arr = col.chunk(0)
    if not pa.types.is_dictionary(arr.type) or arr.null_count:
        return None
    dictionary = arr.dictionary  # a new wrapper on every access: taken once
    if not _is_text(dictionary) or dictionary.null_count:
        return None
    values = dictionary.to_pylist()
    codes = arr.indices.to_numpy(zero_copy_only=False)
    if len(set(values)) != len(values) or len(codes) == 0:
        return None
    if len(values) > 1 and not np.bincount(codes, minlength=len(values)).all():  # one value: every row has it
        return None
    return _Dict(values, codes)


def _num_distinct(col) -> int:
    """How many distinct values a column holds (a null counts as one value), as ``set(values)``."""
    import pyarrow.compute as pc

    if isinstance(col, _Dict):
        return len(col.values)
    if _is_text(col):
        return int(pc.count_distinct(col, mode="all").as_py())
    return len(set(col.to_numpy(zero_copy_only=False).tolist()))


def _first(col):
    """Row 0 of a column as the numpy conversion of the whole column gives it (str or None for text)."""
    if isinstance(col, _Dict):
        return col.values[col.codes[0]]
    return col[0].as_py() if _is_text(col) else col.to_numpy(zero_copy_only=False)[0]


def _str_codes(col) -> tuple[np.ndarray, np.ndarray]:
    """(sorted distinct values [U] as numpy str, code of each row [rows]) of a column: what
    ``np.unique(values.astype(str), return_inverse=True)`` gives, with a text column's strings
    converted once per distinct value instead of once per row."""
    import pyarrow.compute as pc

    if isinstance(col, _Dict):
        uniq, inverse = _unique_inverse(np.asarray(col.values, dtype=object).astype(str))
        return uniq, np.take(inverse, col.codes)
    if not _is_text(col):
        return np.unique(col.to_numpy(zero_copy_only=False).astype(str), return_inverse=True)
    enc = pc.dictionary_encode(col.combine_chunks(), null_encoding="encode")
    values = np.asarray(enc.dictionary.to_pylist(), dtype=object).astype(str)  # None -> "None", as numpy does
    uniq, inverse = _unique_inverse(values)
    return uniq, np.take(inverse, enc.indices.to_numpy(zero_copy_only=False))


def _unique_inverse(strs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(strs, return_inverse=True)`` of a 1-D numpy str array of a few distinct values,
    by a Python sort (numpy's order: by code point; ``tolist`` gives each value as numpy compares
    it, without trailing NULs) instead of numpy's argsort-and-mask steps."""
    vals = strs.tolist()
    uniq = sorted(set(vals))
    where = {v: i for i, v in enumerate(uniq)}
    inverse = np.fromiter(map(where.__getitem__, vals), np.intp, count=len(vals))
    return np.array(uniq, dtype=strs.dtype), inverse


def _as_number(x: np.ndarray, name: str, path: Path, whole: bool = False) -> np.ndarray:
    """Column ``name`` as float64, or int64 when ``whole``: a one-line DataFormatError when it is
    not numeric (numeric text converts, as lane ids do) or, ``whole``, holds a fraction (a
    timestep of 3.5 was cut to 3 before: a silently wrong scene)."""
    if x.dtype == np.float64 and not whole:
        return x
    if whole and x.dtype.kind in "iu":
        return x.astype(np.int64)
    try:
        f = x.astype(np.float64)
    except (TypeError, ValueError, OverflowError):
        example = next((v for v in x.tolist() if not _is_number_like(v)), x[0] if len(x) else None)
        raise DataFormatError(path, f"column {name} is not numeric (e.g. {str(example)[:40]!r})") from None
    if whole:
        bad = ~np.isfinite(f) | (f != np.round(f)) | (np.abs(f) >= 2.0**63)  # int64 holds it exactly
        if bad.any():
            raise DataFormatError(
                path, f"column {name} must hold whole numbers, not {float(f[np.flatnonzero(bad)[0]])!r}"
            )
        return f.astype(np.int64)
    return f


def _is_number_like(v: object) -> bool:
    try:
        float(v)  # type: ignore[arg-type]
        return True
    except (TypeError, ValueError, OverflowError):
        return False


def _check_column_types(col: dict, path: Path) -> None:
    """Every scenario column holds text, numbers or booleans (a list or struct column is named here
    instead of failing later with numpy's message)."""
    import pyarrow as pa

    for name in (*SCENARIO_COLUMNS, *SIZE_COLUMNS):
        c = col.get(name)
        if c is None or isinstance(c, _Dict):
            continue
        t = c.type.value_type if pa.types.is_dictionary(c.type) else c.type
        if not (
            pa.types.is_string(t)
            or pa.types.is_large_string(t)
            or pa.types.is_integer(t)
            or pa.types.is_floating(t)
            or pa.types.is_boolean(t)
            or pa.types.is_null(t)
        ):
            raise DataFormatError(path, f"column {name} holds {t}, not text or numbers")


def _read_scenario_table(path: Path) -> tuple:
    """(table, columns by name) of a scenario file. The fast read (the file's bytes in one call,
    text columns as the dictionaries parquet stores) serves a well-formed file; anything else
    (a missing file or column, nulls, several row groups) takes the plain read and its errors."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        source = pa.BufferReader(path.read_bytes())
        table = pq.ParquetFile(source, pre_buffer=False, read_dictionary=_TEXT_COLUMNS).read(use_threads=False)
        names = table.column_names
        col: dict = dict(zip(names, table.columns))
        if len(col) != len(names):
            raise ValueError("a column name repeats")  # the plain read raises table.column's error
        for c in _TEXT_COLUMNS:
            col[c] = _clean_dict(col[c])
            if col[c] is None:
                raise ValueError(c)
        return table, col
    except Exception:  # noqa: BLE001 - anything unusual: the plain read says what is wrong
        table = _read_table(path, "parquet")
        return table, {c: table.column(c) for c in table.column_names}


def read_scenario(folder: Path | str) -> Scene:
    """Read one AV2 motion-forecasting scenario folder into a Scene."""
    parquet, map_path = scenario_files(folder)
    table, col = _read_scenario_table(parquet)
    _require_columns(col, parquet, SCENARIO_COLUMNS)  # col: the table's columns by name
    _check_column_types(col, parquet)
    if table.num_rows == 0:
        raise DataFormatError(parquet, "scenario has no rows")
    # Text columns stay Arrow columns (or their dictionaries): a numpy copy of them is one Python str per row.
    text = set(_TEXT_COLUMNS)
    df = {
        c: col[c].to_numpy(zero_copy_only=False)
        for c in (*SCENARIO_COLUMNS, *SIZE_COLUMNS)
        if c in col and c not in text
    }
    description = ""
    meta = table.schema.metadata or {}
    if DESCRIPTION_KEY in meta:
        description = meta[DESCRIPTION_KEY].decode()
    extras: dict = {}
    if EXTRAS_KEY in meta:
        try:
            extras = dict(json.loads(meta[EXTRAS_KEY].decode()))
        except (ValueError, TypeError):
            raise DataFormatError(parquet, "pih_extras metadata is not a JSON object") from None

    for c in ("scenario_id", "focal_track_id", "city", "num_timestamps"):
        if _num_distinct(col[c]) != 1:
            raise DataFormatError(parquet, f"column {c} is not constant over the rows")
    try:
        num_t = int(df["num_timestamps"][0])
    except (TypeError, ValueError):
        raise DataFormatError(parquet, f"num_timestamps {df['num_timestamps'][0]!r} is not a whole number") from None
    if not 1 <= num_t <= MAX_TIMESTEPS:  # bounds the [agents, timesteps] arrays allocated below
        raise DataFormatError(parquet, f"num_timestamps {num_t} is outside 1..{MAX_TIMESTEPS}")
    ts = _as_number(df["timestep"], "timestep", parquet, whole=True)
    if ts.min() < 0 or ts.max() >= num_t:
        raise DataFormatError(parquet, f"timestep outside 0..{num_t - 1}")
    uniq, agent_idx = _str_codes(col["track_id"])
    a = len(uniq)
    key = agent_idx * num_t + ts  # [rows] flat (track, timestep) index of each row
    valid = np.zeros((a, num_t), dtype=bool)
    valid.reshape(-1)[key] = True
    if int(np.count_nonzero(valid)) != len(ts):  # two rows share a (track, timestep)
        dup = key[np.argsort(key)][np.flatnonzero(np.diff(np.sort(key)) == 0)[0]]
        raise DataFormatError(parquet, f"duplicate rows for track {uniq[dup // num_t]} at timestep {dup % num_t}")
    motion = [_as_number(df[c], c, parquet) for c in _MOTION_COLUMNS]  # float64 columns as they are
    df.update(zip(_MOTION_COLUMNS, motion))
    # The common case (every column float64 and finite) in one test; anything else: column by column.
    stacked = np.stack(motion, -1) if all(x.dtype == np.float64 for x in motion) else None  # [rows, 5]
    if stacked is None or not np.isfinite(stacked).all():
        stacked = None
        for c, x in zip(_MOTION_COLUMNS, motion):
            bad = ~np.isfinite(x.astype(np.float64))
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise DataFormatError(parquet, f"{c} is not finite (track {uniq[agent_idx[i]]}, timestep {ts[i]})")
    pos = np.zeros((a, num_t, 2))
    vel = np.zeros((a, num_t, 2))
    head = np.zeros((a, num_t))
    if stacked is not None:
        pos.reshape(-1, 2)[key] = stacked[:, 0:2]
        head.reshape(-1)[key] = stacked[:, 2]
        vel.reshape(-1, 2)[key] = stacked[:, 3:5]
    else:
        pos[agent_idx, ts] = np.stack([df["position_x"], df["position_y"]], -1)
        vel[agent_idx, ts] = np.stack([df["velocity_x"], df["velocity_y"]], -1)
        head[agent_idx, ts] = df["heading"]
    # Each agent's type is that of its last row (a later row overwrites an earlier one).
    type_values, type_code = _str_codes(col["object_type"])
    agent_type_code = np.zeros(a, dtype=np.int64)
    agent_type_code[agent_idx] = type_code
    obj_type = np.array(type_values[agent_type_code].tolist(), dtype=str)  # [A], as narrow as its values
    bad_types = set(obj_type.tolist()) - set(AGENT_TYPES)
    if bad_types:
        raise DataFormatError(parquet, f"unknown object_type {sorted(bad_types)}")
    category = np.zeros(a, dtype=np.int64)
    category[agent_idx] = _as_number(df["object_category"], "object_category", parquet, whole=True)
    size = np.full((a, 2), np.nan)
    if all(c in df for c in SIZE_COLUMNS):
        size[agent_idx] = np.stack([_as_number(df[c], c, parquet) for c in SIZE_COLUMNS], -1)

    observed = df["observed"]
    if observed.dtype != bool:  # 0/1 numbers are booleans too; text such as "False" is not
        observed = _as_number(observed, "observed", parquet, whole=True)
        if not np.isin(observed, (0, 1)).all():
            raise DataFormatError(parquet, "column observed must hold booleans (or 0/1)")
        observed = observed.astype(bool)
    observed_steps = ts[observed]
    num_observed = int(observed_steps.max()) + 1 if len(observed_steps) else 0
    if num_observed == 0:
        raise DataFormatError(parquet, "no row is marked observed")
    focal = str(_first(col["focal_track_id"]))
    hits = np.flatnonzero(uniq == focal)
    if len(hits) == 0:
        raise DataFormatError(parquet, f"focal track {focal} has no rows")
    start_ns = float(_as_number(df["start_timestamp"][:1], "start_timestamp", parquet)[0])
    end_ns = float(_as_number(df["end_timestamp"][:1], "end_timestamp", parquet)[0])
    timestamps = (
        np.round(np.linspace(start_ns, end_ns, num_t)).astype(np.int64) if num_t > 1 else np.array([int(start_ns)])
    )

    map_data = read_map(map_path)
    try:
        agents = AgentTracks(
            track_id=uniq.astype(str),
            object_type=obj_type,
            object_category=category,
            position_m=pos,
            heading_rad=head,
            velocity_mps=vel,
            valid=valid,
            size_m=size,
        )
        return Scene(
            scenario_id=str(_first(col["scenario_id"])),
            city=str(_first(col["city"])),
            timestamps_ns=timestamps,
            num_observed=num_observed,
            focal_index=int(hits[0]),
            agents=agents,
            lanes=map_data.lanes,
            areas=map_data.areas,
            description=description,
            extras={
                **extras,
                "map_id": int(_as_number(df["map_id"][:1], "map_id", parquet, whole=True)[0]),
                "slice_id": str(_first(col["slice_id"])),
            },
        )
    except SceneError as e:
        raise DataFormatError(parquet, str(e)) from None


def write_scenario(scene: Scene, out_root: Path | str) -> Path:
    """Write ``scene`` as an AV2 scenario folder ``out_root/<scenario_id>/``; returns the folder."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from pih.paths import is_safe_name

    if not is_safe_name(scene.scenario_id):  # the id names the folder and files: it must not move them
        raise DataFormatError(
            out_root,
            f"scenario id {scene.scenario_id!r} is not a safe file name "
            "(only A-Z a-z 0-9 _ . - allowed; pih.paths.safe_name makes one)",
        )
    folder = Path(out_root) / scene.scenario_id
    folder.mkdir(parents=True, exist_ok=True)
    ag = scene.agents
    a_idx, t_idx = np.nonzero(ag.valid)  # row order: track, then timestep
    n = len(a_idx)
    size = ag.size_m[a_idx]
    columns = {
        "observed": t_idx < scene.num_observed,
        "track_id": ag.track_id[a_idx].astype(str),
        "object_type": ag.object_type[a_idx].astype(str),
        "object_category": ag.object_category[a_idx].astype(np.int64),
        "timestep": t_idx.astype(np.int64),
        "position_x": ag.position_m[a_idx, t_idx, 0],
        "position_y": ag.position_m[a_idx, t_idx, 1],
        "heading": ag.heading_rad[a_idx, t_idx],
        "velocity_x": ag.velocity_mps[a_idx, t_idx, 0],
        "velocity_y": ag.velocity_mps[a_idx, t_idx, 1],
        "scenario_id": np.full(n, scene.scenario_id),
        "start_timestamp": np.full(n, float(scene.timestamps_ns[0])),
        "end_timestamp": np.full(n, float(scene.timestamps_ns[-1])),
        "num_timestamps": np.full(n, scene.num_timesteps, dtype=np.int64),
        "focal_track_id": np.full(n, scene.focal_track_id),
        "city": np.full(n, scene.city),
        "map_id": np.full(n, int(scene.extras.get("map_id", 0)), dtype=np.uint64),
        "slice_id": np.full(n, str(scene.extras.get("slice_id", ""))),
    }
    if np.isfinite(ag.size_m).all():
        columns["length_m"] = size[:, 0]
        columns["width_m"] = size[:, 1]
    table = pa.table(columns)
    meta = {EXTRAS_KEY: json.dumps(scene.extras, sort_keys=True).encode()}
    if scene.description:
        meta[DESCRIPTION_KEY] = scene.description.encode()
    table = table.replace_schema_metadata(meta)
    pq.write_table(table, folder / f"scenario_{scene.scenario_id}.parquet")
    # json.dumps (C encoder) then one write: json.dump streams through the slow Python encoder.
    (folder / f"log_map_archive_{scene.scenario_id}.json").write_text(json.dumps(map_to_json(scene.lanes, scene.areas)))
    return folder


# ------------------------------------------------------------------------------ sensor logs

#: Sensor-log cuboid categories and the forecasting object type they become.
SENSOR_CATEGORY_TYPES: dict[str, str] = {
    "REGULAR_VEHICLE": "vehicle",
    "LARGE_VEHICLE": "vehicle",
    "BOX_TRUCK": "vehicle",
    "TRUCK": "vehicle",
    "TRUCK_CAB": "vehicle",
    "VEHICULAR_TRAILER": "vehicle",
    "ARTICULATED_BUS": "bus",
    "BUS": "bus",
    "SCHOOL_BUS": "bus",
    "PEDESTRIAN": "pedestrian",
    "STROLLER": "pedestrian",
    "WHEELCHAIR": "pedestrian",
    "OFFICIAL_SIGNALER": "pedestrian",
    "BICYCLIST": "cyclist",
    "BICYCLE": "riderless_bicycle",
    "MOTORCYCLIST": "motorcyclist",
    "MOTORCYCLE": "motorcyclist",
    "WHEELED_RIDER": "cyclist",
    "WHEELED_DEVICE": "cyclist",
    "BOLLARD": "static",
    "CONSTRUCTION_CONE": "construction",
    "CONSTRUCTION_BARREL": "construction",
    "SIGN": "static",
    "STOP_SIGN": "static",
    "MESSAGE_BOARD_TRAILER": "static",
    "MOBILE_PEDESTRIAN_CROSSING_SIGN": "static",
    "TRAFFIC_LIGHT_TRAILER": "static",
    "DOG": "unknown",
    "ANIMAL": "unknown",
    "RAILED_VEHICLE": "vehicle",
}
EGO_TRACK_ID = "ego"


def _rotmat_from_quat(qw, qx, qy, qz) -> np.ndarray:
    """[..., 3, 3] rotation matrices of unit quaternions."""
    n = np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
    return np.stack(
        [
            np.stack([1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)], -1),
            np.stack([2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)], -1),
            np.stack([2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)], -1),
        ],
        -2,
    )


@dataclass(frozen=True)
class SensorLog:
    """A sensor log as city-frame tracks over its annotated sweeps (the ego vehicle included).

    timestamps_ns [T]; agents: AgentTracks over those T sweeps (velocities by backward
    differences of positions: past samples only); map: the log's map.
    """

    log_id: str
    city: str
    timestamps_ns: np.ndarray
    agents: AgentTracks
    map: MapData


def read_sensor_log(log_dir: Path | str) -> SensorLog:
    """Read an AV2 sensor log: cuboids moved from each sweep's ego frame to the city frame."""
    log_dir = Path(log_dir)
    if not log_dir.is_dir():
        raise DataFormatError(log_dir, "not a directory")
    ann_path = log_dir / "annotations.feather"
    pose_path = log_dir / "city_SE3_egovehicle.feather"
    ann = _read_table(ann_path, "feather")
    poses = _read_table(pose_path, "feather")
    _require_columns(
        ann,
        ann_path,
        (
            "timestamp_ns",
            "track_uuid",
            "category",
            "length_m",
            "width_m",
            "qw",
            "qx",
            "qy",
            "qz",
            "tx_m",
            "ty_m",
            "tz_m",
        ),
    )
    _require_columns(poses, pose_path, ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"))
    maps = sorted((log_dir / "map").glob("log_map_archive_*.json"))
    if not maps:
        raise DataFormatError(log_dir / "map", "no log_map_archive_*.json in the log's map folder")
    city = "unknown"
    if "____" in maps[0].stem:
        city = maps[0].stem.split("____")[1].split("_city")[0].lower()
    a = {c: ann.column(c).to_numpy(zero_copy_only=False) for c in ann.column_names}
    p = {c: poses.column(c).to_numpy(zero_copy_only=False) for c in poses.column_names}
    for _name, cols, path in ((ann_path, a, ann_path), (pose_path, p, pose_path)):
        for c in ("qw", "qx", "qy", "qz", "tx_m", "ty_m"):
            if not np.isfinite(cols[c].astype(np.float64)).all():
                raise DataFormatError(path, f"column {c} has non-finite values")

    timestamps = np.unique(a["timestamp_ns"].astype(np.int64))
    pose_ts = p["timestamp_ns"].astype(np.int64)
    order = np.argsort(pose_ts)
    pose_ts = pose_ts[order]
    pos_idx = np.searchsorted(pose_ts, timestamps)
    hit = (pos_idx < len(pose_ts)) & (pose_ts[np.minimum(pos_idx, len(pose_ts) - 1)] == timestamps)
    if not hit.all():
        miss = timestamps[~hit]
        raise DataFormatError(pose_path, f"no ego pose at {len(miss)} annotation timestamps (first {miss[0]})")
    pi = order[pos_idx]
    rot_city_ego = _rotmat_from_quat(*(p[c][pi].astype(np.float64) for c in ("qw", "qx", "qy", "qz")))  # [T,3,3]
    t_city_ego = np.stack([p[c][pi].astype(np.float64) for c in ("tx_m", "ty_m", "tz_m")], -1)  # [T,3]
    ego_yaw = np.arctan2(rot_city_ego[:, 1, 0], rot_city_ego[:, 0, 0])

    ts_index = np.searchsorted(timestamps, a["timestamp_ns"].astype(np.int64))
    uuids, track_idx = np.unique(a["track_uuid"].astype(str), return_inverse=True)
    n_t, n_a = len(timestamps), len(uuids)
    centre_ego = np.stack([a[c].astype(np.float64) for c in ("tx_m", "ty_m", "tz_m")], -1)
    centre_city = np.einsum("nij,nj->ni", rot_city_ego[ts_index], centre_ego) + t_city_ego[ts_index]
    rot_ego_obj = _rotmat_from_quat(*(a[c].astype(np.float64) for c in ("qw", "qx", "qy", "qz")))
    rot_city_obj = rot_city_ego[ts_index] @ rot_ego_obj  # [n, 3, 3]
    yaw_city = np.arctan2(rot_city_obj[:, 1, 0], rot_city_obj[:, 0, 0])

    pos = np.zeros((n_a + 1, n_t, 2))
    head = np.zeros((n_a + 1, n_t))
    valid = np.zeros((n_a + 1, n_t), dtype=bool)
    pos[track_idx, ts_index] = centre_city[:, :2]
    head[track_idx, ts_index] = yaw_city
    valid[track_idx, ts_index] = True
    pos[n_a] = t_city_ego[:, :2]
    head[n_a] = ego_yaw
    valid[n_a] = True
    size = np.full((n_a + 1, 2), np.nan)
    size[track_idx] = np.stack([a["length_m"], a["width_m"]], -1).astype(np.float64)
    size[n_a] = (4.9, 2.0)  # the Argo ego vehicle (Ford Fusion Hybrid)
    cat = np.empty(n_a, dtype=object)
    cat[track_idx] = a["category"].astype(str)
    types = np.array([SENSOR_CATEGORY_TYPES.get(c, "unknown") for c in cat] + ["vehicle"], dtype=str)
    vel = backward_velocity(pos, valid, timestamps)
    agents = AgentTracks(
        track_id=np.array(list(uuids) + [EGO_TRACK_ID], dtype=str),
        object_type=types,
        object_category=np.ones(n_a + 1, dtype=np.int64),
        position_m=pos,
        heading_rad=head,
        velocity_mps=vel,
        valid=valid,
        size_m=size,
    )
    return SensorLog(log_id=log_dir.name, city=city, timestamps_ns=timestamps, agents=agents, map=read_map(maps[0]))


@dataclass(frozen=True)
class WindowConfig:
    """How a sensor log is cut into forecasting windows (one per moving vehicle and start)."""

    num_observed: int = 20
    num_future: int = 30
    stride: int = 10
    min_travel_m: float = 5.0
    max_agents_radius_m: float = 100.0


def cut_windows(log: SensorLog, cfg: WindowConfig = WindowConfig()) -> list[Scene]:
    """Forecasting windows of a sensor log: every vehicle fully tracked over a window that
    travels at least ``min_travel_m`` becomes the focal agent of one Scene
    (:func:`pih.data.windows.cut_track_windows`, shared with the other readers of long logs)."""
    from pih.data.windows import cut_track_windows

    return cut_track_windows(
        log.log_id[:8],
        log.city,
        log.timestamps_ns,
        log.agents,
        log.map.lanes,
        log.map.areas,
        cfg,
        description=f"AV2 sensor log {log.log_id}",
        extras={"map_id": 0, "slice_id": log.log_id},
        step_word="sweeps",
    )


def convert_sensor_log(log_dir: Path | str, out_dir: Path | str, cfg: WindowConfig = WindowConfig()) -> list[Path]:
    """Cut a sensor log into windows and write each as an AV2 scenario folder under ``out_dir``."""
    scenes = cut_windows(read_sensor_log(log_dir), cfg)
    return [write_scenario(s, out_dir) for s in scenes]
