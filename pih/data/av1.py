"""Argoverse 1 motion-forecasting reader: one CSV sequence per file, city vector maps in XML.

Sequences (the Argoverse 1 forecasting dataset): a ``.csv`` with the columns
``TIMESTAMP, TRACK_ID, OBJECT_TYPE, X, Y, CITY_NAME`` (any order, more columns ignored), one row
per track and timestamp; 50 timestamps at 10 Hz (the test split: the 20 observed only), the first
:data:`NUM_OBSERVED` observed. ``OBJECT_TYPE`` is ``AGENT`` (the focal track, exactly one),
``AV`` (the ego vehicle) or ``OTHERS``; all three are vehicles in Argoverse 1.

What becomes of a file (:func:`read_sequence`):

* Time axis: the sorted unique ``TIMESTAMP`` values (seconds, floats) -> ``timestamps_ns``.
  Fewer than 20 is an error; 20..49 opens with the future that exists (``has_future`` False in
  the features); more than 50 is an error. Duplicate (TIMESTAMP, TRACK_ID) rows: the first is
  kept, one DataRepairWarning counts the rest.
* Tracks: positions as given (city frame, metres); size unknown (NaN). Categories: AGENT ->
  focal (3), AV -> scored (2), OTHERS -> scored (2) when tracked at every timestamp, else 1.
  The current step is 19 (``num_observed`` 20): the AGENT must be present there and at >= 2
  observed steps.
* Velocities (the file has none): backward differences of positions
  (:func:`pih.kinematics.backward_velocity`), never a later sample.
* Headings (the file has none), :func:`past_headings`: at step t the direction of
  ``p_t - p_{t-k}`` for the smallest lag k in 1..:data:`HEADING_LOOKBACK` (both steps valid)
  whose displacement exceeds :data:`HEADING_MIN_MOVE_M`; where there is none the heading of the
  track's previous step is carried forward. Steps before a track's first such movement take the
  direction of that first movement only when it happens at or before the current step (an
  observed step never looks past the current step; a future step may look into the future);
  otherwise 0. So every heading at an observed step is built from positions at or before the
  current step.
* Map: ``CITY_NAME`` (``PIT`` / ``MIA``) picks ``pruned_argoverse_<CITY>_<ID>_vector_map.xml``
  in the map folder: the ``map_dir`` argument, else the module setting :data:`map_dir`, else the
  environment variable ``PIH_AV1_MAP_DIR`` (:func:`resolve_map_dir`). Without a map folder or
  city file the scene opens WITHOUT lanes and one DataRepairWarning says so (the free-move
  anchors still predict). A city map is parsed once per process (:func:`read_city_map`, cached
  by resolved path, mtime and size) and cropped to the lanes with a centreline node within
  :data:`CROP_RADIUS_M` of any observed position of any agent (:func:`crop_lanes`, numpy over
  node coordinates; observed positions only, so the lane set does not depend on the future).
* Lanes (:func:`read_city_map`): the way's ``<nd ref>`` nodes are the centreline in driving
  direction; LaneGraph wants boundaries, so they are the centreline offset by
  +-:data:`LANE_HALF_WIDTH_M` (:func:`pih.data.scenarionet.offset_boundaries`), which keeps
  LaneGraph's centreline on the map's. ``is_intersection`` is read; ``successor`` /
  ``predecessor`` tags (several per lane, or ``None``) and ``l_neighbor_id`` / ``r_neighbor_id``
  become the topology; references to lanes absent from the city map are dropped (one
  DataRepairWarning with the count per scene read). ``turn_direction`` (NONE / LEFT / RIGHT) and
  ``has_traffic_control`` have no place in LaneGraph: the kept lanes' non-NONE turn directions
  and traffic-controlled lane ids go to ``extras``. Every lane is a VEHICLE lane; Argoverse 1's
  drivable-area and ground-height rasters are not read (no MapAreas).

Map schema followed: argoverse/argoverse-api, ``argoverse/data_loading/vector_map_loader.py``
(``load_lane_segments_from_xml``, ``extract_node_from_ET_element``,
``extract_lane_segment_from_ET_element``: root ``<ArgoverseVectorMap>`` holding ``<node id x y
[height]>`` and ``<way lane_id>`` children; a way holds ``<nd ref>`` centreline nodes and
``<tag k v>`` pairs, ``predecessor`` / ``successor`` repeatable, the rest once, booleans
``True`` / ``False``, absent neighbours ``None``) and ``argoverse/map_representation/map_api.py``
(the file name ``pruned_argoverse_<CITY>_<ID>_vector_map.xml``, PIT 10314 / MIA 10316).

Untrusted XML: parsed with ``defusedxml`` (no DTDs, entities or external references: no
billion-laughs or external-entity tricks); should it be missing, ElementTree parses a file only
after refusing any that contains ``<!DOCTYPE`` or ``<!ENTITY``.

No real Argoverse 1 sample is reachable from this project: the tests write small files from the
documented schema (tests/data/test_av1.py).
"""

from __future__ import annotations

import csv
import functools
import io
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pih.data.scenarionet import offset_boundaries
from pih.data.windows import safe_id
from pih.errors import DataFormatError, DataRepairWarning, SceneError
from pih.kinematics import backward_velocity
from pih.scene import CATEGORY_FOCAL, CATEGORY_SCORED, NO_LANE, AgentTracks, LaneGraph, MapAreas, Scene

name = "av1"

COLUMNS: tuple[str, ...] = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME")
OBJECT_TYPES: tuple[str, ...] = ("AGENT", "AV", "OTHERS")
NUM_OBSERVED = 20  # 2 s at 10 Hz
NUM_TIMESTEPS = 50  # 5 s
LANE_HALF_WIDTH_M = 1.75
CROP_RADIUS_M = 150.0
HEADING_MIN_MOVE_M = 0.2
HEADING_LOOKBACK = 10  # steps (1 s)
MAP_DIR_ENV = "PIH_AV1_MAP_DIR"
#: Map folder setting of this process (overrides ``PIH_AV1_MAP_DIR``; None: use the variable).
map_dir: Path | str | None = None
#: Argoverse 1 city codes -> the city names the AV2 data uses.
CITY_NAMES: dict[str, str] = {"PIT": "pittsburgh", "MIA": "miami"}
_CITY_CODE = re.compile(r"[A-Za-z0-9_]{1,32}")


def _warn(path: object, msg: str) -> None:
    warnings.warn(f"{path}: {msg}", DataRepairWarning, stacklevel=3)


# -------------------------------------------------------------------------------- detection


def _header(path: Path) -> list[str] | None:
    """The column names of the first line of ``path`` (None when unreadable)."""
    try:
        with open(path, "rb") as f:
            first = f.readline(65536)
    except OSError:
        return None
    try:
        line = first.decode("utf-8-sig")
    except UnicodeDecodeError:
        return None
    return [c.strip() for c in line.strip().split(",")]


def is_sequence_csv(path: Path | str) -> bool:
    """A ``.csv`` file whose first line names every column of :data:`COLUMNS`."""
    path = Path(path)
    if not (path.suffix.lower() == ".csv" and path.is_file()):
        return False
    cols = _header(path)
    return cols is not None and all(c in cols for c in COLUMNS)


def detect(path: Path | str) -> bool:
    """An Argoverse 1 sequence CSV, or a folder holding some directly."""
    path = Path(path)
    if path.is_file():
        return is_sequence_csv(path)
    return path.is_dir() and any(is_sequence_csv(p) for p in path.glob("*.csv"))


def find(root: Path | str) -> list[Path]:
    """Every Argoverse 1 sequence CSV at or below ``root`` (sorted)."""
    root = Path(root)
    if root.is_file():
        return [root] if is_sequence_csv(root) else []
    if not root.is_dir():
        return []
    return sorted(p for p in root.rglob("*.csv") if is_sequence_csv(p))


def select(files: list[str]) -> list[str]:
    """The Argoverse 1 sequence CSVs among ``files`` (one walk of a tree, see pih.data.formats)."""
    return [p for p in files if p.endswith(".csv") and is_sequence_csv(p)]


# ------------------------------------------------------------------------------- city maps


@dataclass(frozen=True, eq=False)
class CityMap:
    """A parsed city vector map, lanes only (read-only arrays, shared by the cache).

    lane_id [N]; points_m [Q, 2] every lane's centreline nodes concatenated, lane i holding
    ``points_m[lane_start[i]:lane_start[i] + lane_count[i]]`` (driving direction, >= 2 points);
    is_intersection / has_traffic_control [N]; turn_direction [N] str; successors /
    predecessors: one tuple of lane ids per lane; left / right_neighbor_id [N] (NO_LANE = none).
    References to lanes absent from the map are already dropped; ``dangling`` counts them.
    """

    path: Path
    lane_id: np.ndarray
    points_m: np.ndarray
    lane_start: np.ndarray
    lane_count: np.ndarray
    is_intersection: np.ndarray
    has_traffic_control: np.ndarray
    turn_direction: np.ndarray
    successors: tuple[tuple[int, ...], ...]
    predecessors: tuple[tuple[int, ...], ...]
    left_neighbor_id: np.ndarray
    right_neighbor_id: np.ndarray
    dangling: int

    @property
    def num_lanes(self) -> int:
        return len(self.lane_id)


def find_city_map(folder: Path | str, city: str) -> Path | None:
    """``folder/pruned_argoverse_<city>_*_vector_map.xml`` (the first, sorted), or None."""
    folder = Path(folder)
    if not _CITY_CODE.fullmatch(city) or not folder.is_dir():
        return None
    hits = sorted(folder.glob(f"pruned_argoverse_{city}_*_vector_map.xml"))
    return hits[0] if hits else None


def resolve_map_dir(explicit: Path | str | None = None) -> Path | None:
    """The map folder: ``explicit``, else :data:`map_dir`, else ``$PIH_AV1_MAP_DIR``, else None."""
    for value in (explicit, map_dir, os.environ.get(MAP_DIR_ENV)):
        if value not in (None, ""):
            return Path(value).expanduser()
    return None


def _parse_xml(path: Path):
    """The root element of ``path``, parsed without DTDs / entities / external references."""
    import xml.etree.ElementTree as ET

    try:
        import defusedxml.ElementTree as DET
        from defusedxml import DefusedXmlException
    except ImportError:  # not installed: refuse anything that could declare entities
        DET = None
        DefusedXmlException = ValueError
    try:
        if DET is not None:
            return DET.parse(str(path), forbid_dtd=True).getroot()
        data = path.read_bytes()
        if b"<!DOCTYPE" in data or b"<!ENTITY" in data:
            raise DataFormatError(path, "XML declares a DTD or entities (refused)")
        return ET.fromstring(data)
    except DefusedXmlException as e:
        raise DataFormatError(
            path, f"XML declares a DTD, entities or external references (refused: {e.__class__.__name__})"
        ) from None
    except ET.ParseError as e:
        raise DataFormatError(path, f"not well-formed XML ({e})") from None
    except OSError as e:
        raise DataFormatError(path, f"cannot read the file ({e.__class__.__name__})") from None


def _int(value: str | None, path: Path, what: str) -> int:
    try:
        return int(str(value).strip())
    except (TypeError, ValueError):
        raise DataFormatError(path, f"{what} {value!r} is not an integer") from None


def _bool(value: str | None) -> bool:
    return str(value).strip().lower() == "true"


def read_city_map(path: Path | str) -> CityMap:
    """Parse an Argoverse 1 city vector map (cached per process by resolved path, mtime, size)."""
    path = Path(path)
    try:
        resolved = path.resolve()
        st = resolved.stat()
    except OSError:
        raise DataFormatError(path, "file is missing") from None
    if not resolved.is_file():
        raise DataFormatError(path, "not a file")
    return _load_city_map(str(resolved), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=4)
def _load_city_map(resolved: str, mtime_ns: int, size: int) -> CityMap:
    path = Path(resolved)
    root = _parse_xml(path)
    node_ids: list[int] = []
    node_xy: list[tuple[float, float]] = []
    ways = []
    for child in root:
        if child.tag == "node":
            a = child.attrib
            try:
                node_ids.append(int(a["id"]))
                node_xy.append((float(a["x"]), float(a["y"])))
            except (KeyError, ValueError):
                raise DataFormatError(path, f"a <node> lacks a valid id / x / y ({dict(a)})") from None
        elif child.tag == "way":
            ways.append(child)
    if not ways or not any("lane_id" in w.attrib for w in ways):
        raise DataFormatError(path, f"not an Argoverse vector map (root <{root.tag}> holds no <way lane_id> lanes)")
    xy = np.asarray(node_xy, dtype=np.float64).reshape(-1, 2)
    if not np.isfinite(xy).all():
        bad = int(np.flatnonzero(~np.isfinite(xy).all(-1))[0])
        raise DataFormatError(path, f"node {node_ids[bad]} has non-finite coordinates")
    index = {nid: i for i, nid in enumerate(node_ids)}
    if len(index) != len(node_ids):
        raise DataFormatError(path, "node ids are not unique")

    lane_ids: list[int] = []
    rows: list[np.ndarray] = []
    inter: list[bool] = []
    control: list[bool] = []
    turn: list[str] = []
    succ_raw: list[list[int]] = []
    pred_raw: list[list[int]] = []
    ln_raw: list[int | None] = []
    rn_raw: list[int | None] = []
    for w in ways:
        lid = _int(w.attrib.get("lane_id"), path, "way lane_id")
        refs: list[int] = []
        tags: dict[str, str] = {}
        succ: list[int] = []
        pred: list[int] = []
        for el in w:
            if el.tag == "nd":
                ref = _int(el.attrib.get("ref"), path, f"lane {lid} <nd ref>")
                if ref not in index:
                    raise DataFormatError(path, f"lane {lid} references node {ref}, absent from the map")
                refs.append(index[ref])
            elif el.tag == "tag":
                k, v = el.attrib.get("k", ""), str(el.attrib.get("v", "")).strip()
                if k in ("successor", "predecessor"):
                    if v and v != "None":
                        (succ if k == "successor" else pred).append(_int(v, path, f"lane {lid} {k}"))
                else:
                    tags[k] = v
        pts = xy[refs]
        if len(pts):
            keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=-1) > 1e-6])
            refs = [r for r, k in zip(refs, keep) if k]
        if len(refs) < 2:
            raise DataFormatError(path, f"lane {lid} has fewer than 2 distinct centreline nodes")

        # Called only within this iteration (below), so the loop's current tags / lid are meant.
        def neighbour(key: str) -> int | None:
            v = tags.get(key, "None")  # noqa: B023
            return None if v in ("", "None") else _int(v, path, f"lane {lid} {key}")  # noqa: B023

        lane_ids.append(lid)
        rows.append(np.asarray(refs, dtype=np.int64))
        inter.append(_bool(tags.get("is_intersection")))
        control.append(_bool(tags.get("has_traffic_control")))
        turn.append(tags.get("turn_direction", "NONE") or "NONE")
        succ_raw.append(succ)
        pred_raw.append(pred)
        ln_raw.append(neighbour("l_neighbor_id"))
        rn_raw.append(neighbour("r_neighbor_id"))
    if len(set(lane_ids)) != len(lane_ids):
        raise DataFormatError(path, "lane ids are not unique")
    known = set(lane_ids)
    dangling = 0

    def keep_known(ids: list[int], own: int) -> tuple[int, ...]:
        nonlocal dangling
        out = []
        for x in ids:
            if x not in known:
                dangling += 1
            elif x != own and x not in out:
                out.append(x)
        return tuple(out)

    def one(x: int | None) -> int:
        nonlocal dangling
        if x is None:
            return NO_LANE
        if x not in known:
            dangling += 1
            return NO_LANE
        return x

    count = np.array([len(r) for r in rows], dtype=np.int64)
    start = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    out = CityMap(
        path=path,
        lane_id=np.asarray(lane_ids, dtype=np.int64),
        points_m=xy[np.concatenate(rows)],
        lane_start=start,
        lane_count=count,
        is_intersection=np.asarray(inter, dtype=bool),
        has_traffic_control=np.asarray(control, dtype=bool),
        turn_direction=np.asarray(turn, dtype=str),
        successors=tuple(keep_known(s, lid) for s, lid in zip(succ_raw, lane_ids)),
        predecessors=tuple(keep_known(p, lid) for p, lid in zip(pred_raw, lane_ids)),
        left_neighbor_id=np.asarray([one(x) for x in ln_raw], dtype=np.int64),
        right_neighbor_id=np.asarray([one(x) for x in rn_raw], dtype=np.int64),
        dangling=dangling,
    )
    for arr in (
        out.lane_id,
        out.points_m,
        out.lane_start,
        out.lane_count,
        out.is_intersection,
        out.has_traffic_control,
        out.turn_direction,
        out.left_neighbor_id,
        out.right_neighbor_id,
    ):
        arr.flags.writeable = False
    return out


def lanes_near(city: CityMap, points_m: np.ndarray, radius_m: float = CROP_RADIUS_M) -> np.ndarray:
    """[N] bool: lanes with a centreline node within ``radius_m`` of any of ``points_m`` [Q, 2]
    (vectorised: a bounding-box prefilter over every node, then exact distances in chunks to the
    points coarsened to a 5 m grid)."""
    keep = np.zeros(city.num_lanes, dtype=bool)
    pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 2)
    if city.num_lanes == 0 or len(pts) == 0:
        return keep
    grid = 5.0
    cells = np.unique(np.round(pts / grid), axis=0) * grid
    r = radius_m + grid  # the grid moves a point by at most grid / sqrt(2)
    nodes = city.points_m
    lo, hi = cells.min(0) - r, cells.max(0) + r
    cand = np.flatnonzero(((nodes >= lo) & (nodes <= hi)).all(-1))
    near_node = np.zeros(len(nodes), dtype=bool)
    for a in range(0, len(cand), 4096):
        c = cand[a : a + 4096]
        d2 = ((nodes[c, None, :] - cells[None]) ** 2).sum(-1)  # [n, cells]
        near_node[c] = (d2 <= r * r).any(-1)
    return np.logical_or.reduceat(near_node, city.lane_start)


def crop_lanes(city: CityMap, keep: np.ndarray) -> tuple[LaneGraph, dict]:
    """The LaneGraph of the kept lanes (references to lanes outside the crop vanish) and the
    extras of their attributes that LaneGraph cannot hold (non-NONE turn directions, lanes with
    traffic control)."""
    rows = np.flatnonzero(keep)
    kept = set(city.lane_id[rows].tolist())
    ids, lefts, rights, succ, pred, ln, rn = [], [], [], [], [], [], []
    for i in rows:
        lid = int(city.lane_id[i])
        s, n = int(city.lane_start[i]), int(city.lane_count[i])
        left, right = offset_boundaries(city.points_m[s : s + n], LANE_HALF_WIDTH_M)
        ids.append(lid)
        lefts.append(left)
        rights.append(right)
        succ.append([x for x in city.successors[i] if x in kept])
        pred.append([x for x in city.predecessors[i] if x in kept])
        a, b = int(city.left_neighbor_id[i]), int(city.right_neighbor_id[i])
        ln.append(a if a in kept else None)
        rn.append(b if b in kept else None)
    try:
        lanes = LaneGraph.build(
            ids, lefts, rights, city.is_intersection[rows].tolist(), ["VEHICLE"] * len(ids), succ, pred, ln, rn
        )
    except SceneError as e:
        raise DataFormatError(city.path, str(e)) from None
    turns = {
        int(city.lane_id[i]): str(city.turn_direction[i])
        for i in rows
        if str(city.turn_direction[i]) not in ("NONE", "")
    }
    control = [int(city.lane_id[i]) for i in rows if city.has_traffic_control[i]]
    return lanes, {"lane_turn_direction": turns, "lane_traffic_control": control}


def _no_lanes() -> LaneGraph:
    return LaneGraph.build([], [], [], [], [], [], [], [], [])


# ---------------------------------------------------------------------------------- headings


def past_headings(
    pos: np.ndarray,
    valid: np.ndarray,
    current_step: int,
    min_move_m: float = HEADING_MIN_MOVE_M,
    lookback: int = HEADING_LOOKBACK,
) -> np.ndarray:
    """[A, T] headings from positions only, no observed step reading a sample after
    ``current_step`` (the rule: module docstring, "Headings"). ``pos`` [A, T, 2], ``valid`` [A, T]."""
    pos = np.asarray(pos, dtype=np.float64)
    a, t = valid.shape
    head = np.full((a, t), np.nan)
    for k in range(min(lookback, t - 1), 0, -1):  # the smallest lag wins: it is written last
        d = pos[:, k:] - pos[:, :-k]
        ok = valid[:, k:] & valid[:, :-k] & (np.hypot(d[..., 0], d[..., 1]) > min_move_m)
        head[:, k:] = np.where(ok, np.arctan2(d[..., 1], d[..., 0]), head[:, k:])
    known = ~np.isnan(head)
    steps = np.arange(t)
    # Carry the last known heading forward.
    last = np.maximum.accumulate(np.where(known, steps[None], -1), axis=1)
    rows = np.arange(a)[:, None]
    carried = np.where(last >= 0, head[rows, np.maximum(last, 0)], np.nan)
    # Before the first movement: its direction, when that lies on the same side of the current step.
    first = np.where(known.any(1), known.argmax(1), t)  # [A]
    first_head = head[np.arange(a), np.minimum(first, t - 1)]
    allowed = (first[:, None] <= current_step) | (steps[None] > current_step)
    before = (last < 0) & allowed & (first[:, None] < t)
    out = np.where(before, first_head[:, None], carried)
    return np.where(valid & np.isfinite(out), out, 0.0)


# ---------------------------------------------------------------------------------- the CSV


def _column(values: list[str], rows: list[int], path: Path, col: str) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=np.float64)
    except ValueError:
        for v, r in zip(values, rows):
            try:
                float(v)
            except ValueError:
                raise DataFormatError(path, f"{col} is not numeric at line {r} ({v!r})") from None
        raise DataFormatError(path, f"{col} is not numeric") from None  # pragma: no cover
    bad = ~np.isfinite(arr)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DataFormatError(path, f"{col} is not finite at line {rows[i]} ({values[i]!r})")
    return arr


def _read_rows(path: Path) -> tuple[dict[str, list[str]], list[int]]:
    """The CSV's required columns as strings, and each row's line number."""
    if not path.is_file():
        raise DataFormatError(path, "file is missing" if not path.exists() else "not a file")
    data = path.read_bytes()
    if not data.strip():
        raise DataFormatError(path, "file is empty")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise DataFormatError(path, "not UTF-8 text") from None
    reader = csv.reader(io.StringIO(text))
    try:
        header = [c.strip() for c in next(reader)]
        missing = [c for c in COLUMNS if c not in header]
        if missing:
            raise DataFormatError(path, f"missing columns {missing} (an Argoverse 1 sequence has {', '.join(COLUMNS)})")
        where = {c: header.index(c) for c in COLUMNS}
        cols: dict[str, list[str]] = {c: [] for c in COLUMNS}
        lines: list[int] = []
        for row in reader:
            if not row or all(not x.strip() for x in row):
                continue
            if len(row) != len(header):
                raise DataFormatError(
                    path, f"line {reader.line_num} has {len(row)} fields, the header {len(header)} (truncated file?)"
                )
            for c, j in where.items():
                cols[c].append(row[j].strip())
            lines.append(reader.line_num)
    except csv.Error as e:
        raise DataFormatError(path, f"not a readable CSV ({e})") from None
    if not lines:
        raise DataFormatError(path, "no rows after the header")
    return cols, lines


def read_sequence(path: Path | str, map_dir: Path | str | None = None) -> Scene:
    """Read one Argoverse 1 forecasting CSV into a Scene (what is read: the module docstring).

    ``map_dir``: the folder of the city vector maps (default: :func:`resolve_map_dir`).
    """
    path = Path(path)
    cols, lines = _read_rows(path)
    t_sec = _column(cols["TIMESTAMP"], lines, path, "TIMESTAMP")
    x = _column(cols["X"], lines, path, "X")
    y = _column(cols["Y"], lines, path, "Y")
    track = np.asarray(cols["TRACK_ID"], dtype=str)
    otype = np.asarray(cols["OBJECT_TYPE"], dtype=str)
    if (track == "").any():
        raise DataFormatError(path, f"empty TRACK_ID at line {lines[int(np.flatnonzero(track == '')[0])]}")
    bad_types = sorted(set(otype.tolist()) - set(OBJECT_TYPES))
    if bad_types:
        raise DataFormatError(path, f"unknown OBJECT_TYPE {bad_types} (Argoverse 1 has {', '.join(OBJECT_TYPES)})")
    cities = sorted(set(cols["CITY_NAME"]))
    if len(cities) != 1:
        raise DataFormatError(path, f"CITY_NAME is not constant over the rows ({cities})")
    city_code = cities[0]

    times = np.unique(t_sec)
    n_t = len(times)
    if n_t < NUM_OBSERVED:
        raise DataFormatError(
            path,
            f"{n_t} timestamps, fewer than the {NUM_OBSERVED} observed steps "
            f"(an Argoverse 1 sequence has {NUM_TIMESTEPS})",
        )
    if n_t > NUM_TIMESTEPS:
        raise DataFormatError(path, f"{n_t} timestamps, more than the {NUM_TIMESTEPS} of an Argoverse 1 sequence")
    step = np.searchsorted(times, t_sec)
    ids, agent = np.unique(track, return_inverse=True)
    key = agent * n_t + step
    _, first_row = np.unique(key, return_index=True)
    if len(first_row) != len(key):
        _warn(path, f"dropped {len(key) - len(first_row)} duplicate (TIMESTAMP, TRACK_ID) rows (kept the first)")
        keep = np.sort(first_row)
        step, agent, x, y, otype = step[keep], agent[keep], x[keep], y[keep], otype[keep]

    a = len(ids)
    pos = np.zeros((a, n_t, 2))
    valid = np.zeros((a, n_t), dtype=bool)
    pos[agent, step] = np.stack([x, y], -1)
    valid[agent, step] = True
    types = np.empty(a, dtype=object)
    types[agent] = otype
    mixed = np.flatnonzero(
        np.bincount(agent, minlength=a) != np.bincount(agent, weights=(otype == types[agent]), minlength=a)
    )
    if len(mixed):
        raise DataFormatError(path, f"track {ids[mixed[0]]} has more than one OBJECT_TYPE")
    agents_ = np.flatnonzero(types == "AGENT")
    if len(agents_) == 0:
        raise DataFormatError(path, "no AGENT row (the focal track)")
    if len(agents_) > 1:
        raise DataFormatError(path, f"{len(agents_)} AGENT tracks ({', '.join(ids[agents_][:3])}), expected one")
    focal = int(agents_[0])
    cur = NUM_OBSERVED - 1
    n_obs = int(valid[focal, :NUM_OBSERVED].sum())
    if n_obs < 2:
        raise DataFormatError(path, f"AGENT track {ids[focal]} has {n_obs} observed step(s), needs at least 2")
    if not valid[focal, cur]:
        raise DataFormatError(path, f"AGENT track {ids[focal]} is absent at the current step {cur}")

    timestamps = np.round(times * 1e9).astype(np.int64)
    category = np.where(valid.all(1), CATEGORY_SCORED, 1).astype(np.int64)
    category[types == "AV"] = CATEGORY_SCORED
    category[focal] = CATEGORY_FOCAL
    agents = AgentTracks(
        track_id=ids.astype(str),
        object_type=np.full(a, "vehicle"),
        object_category=category,
        position_m=pos,
        heading_rad=past_headings(pos, valid, cur),
        velocity_mps=backward_velocity(pos, valid, timestamps),
        valid=valid,
        size_m=np.full((a, 2), np.nan),
    )

    extras: dict = {
        "format": name,
        "city_name": city_code,
        "map": None,
        "map_id": 0,
        "slice_id": path.stem,
        "av_id": next((str(ids[i]) for i in range(a) if types[i] == "AV"), None),
    }
    lanes = _no_lanes()
    folder = resolve_map_dir(map_dir)
    map_path = find_city_map(folder, city_code) if folder is not None else None
    if folder is None:
        _warn(path, f"no Argoverse 1 map folder given (set {MAP_DIR_ENV} or pass map_dir): the scene has no lanes")
    elif map_path is None:
        _warn(path, f"no map pruned_argoverse_{city_code}_*_vector_map.xml in {folder}: the scene has no lanes")
    else:
        city = read_city_map(map_path)
        if city.dangling:
            _warn(map_path, f"dropped {city.dangling} lane references to lanes absent from the map")
        observed = pos[:, :NUM_OBSERVED][valid[:, :NUM_OBSERVED]]
        lanes, lane_extras = crop_lanes(city, lanes_near(city, observed, CROP_RADIUS_M))
        extras.update(lane_extras, map=map_path.name)
    try:
        return Scene(
            scenario_id=safe_id(path.stem),
            city=CITY_NAMES.get(city_code.upper(), city_code.lower()),
            timestamps_ns=timestamps,
            num_observed=NUM_OBSERVED,
            focal_index=focal,
            agents=agents,
            lanes=lanes,
            areas=MapAreas.build(),
            description=f"Argoverse 1 sequence {path.stem}",
            extras=extras,
        )
    except SceneError as e:
        raise DataFormatError(path, str(e)) from None


def read(path: Path | str, map_dir: Path | str | None = None) -> Scene:
    """The registry's reader: one sequence CSV (a folder of them is an error: read one file)."""
    path = Path(path)
    if path.is_dir():
        raise DataFormatError(path, "a folder of Argoverse 1 CSVs: read one file (see pih.data.find_scenes)")
    return read_sequence(path, map_dir)


__all__ = [
    "name",
    "detect",
    "find",
    "read",
    "read_sequence",
    "read_city_map",
    "find_city_map",
    "resolve_map_dir",
    "lanes_near",
    "crop_lanes",
    "past_headings",
    "is_sequence_csv",
    "CityMap",
]
