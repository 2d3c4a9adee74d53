"""The AV2 reader's whole-map fast paths give exactly what the per-lane (checked) paths give, and
hand every unusual or broken input to the checked path, which raises the same one-line errors."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pih.data import av2
from pih.errors import DataFormatError
from tests.conftest import FORECASTING, SAMPLE_SCENES, SENSOR_LOGS


def _map_files() -> list[Path]:
    files = sorted(SAMPLE_SCENES.glob("*/log_map_archive_*.json"))[:6]
    files += sorted(FORECASTING.glob("log_map_archive_*.json")) if FORECASTING.is_dir() else []
    for log in SENSOR_LOGS[:1]:
        files += sorted((log / "map").glob("log_map_archive_*.json"))
    return files


def _segments(path: Path) -> tuple[list, list[int]]:
    raw = json.loads(path.read_text())["lane_segments"]
    return list(raw.values()), [int(v["id"]) for v in raw.values()]


def _assert_columns_equal(a: av2._LaneColumns, b: av2._LaneColumns) -> None:
    for name in ("left_points", "right_points", "left_counts", "right_counts"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name
    for name in ("successors", "predecessors"):
        for x, y in zip(getattr(a, name), getattr(b, name)):
            assert x.dtype == y.dtype and np.array_equal(x, y), name
    for name in ("is_intersection", "lane_type", "left_neighbor_id", "right_neighbor_id"):
        assert getattr(a, name) == getattr(b, name), name
    assert (a.left_mark_type, a.right_mark_type, a.dangling) == (b.left_mark_type, b.right_mark_type, b.dangling)


@pytest.mark.parametrize("path", _map_files(), ids=lambda p: p.parent.name[:16])
def test_fast_lane_columns_equal_the_checked_ones(path):
    segs, ids = _segments(path)
    fast = av2._lane_columns_fast(segs, ids)
    assert fast is not None
    _assert_columns_equal(fast, av2._lane_columns_checked(segs, ids, path))


def test_fast_lane_columns_on_dangling_and_odd_references(tmp_path):
    segs, ids = _segments(_map_files()[0])
    segs[0]["successors"] = [ids[1], 123456789, str(ids[2])]  # a string id converts, as int() does
    segs[1]["predecessors"] = None
    segs[2]["left_neighbor_id"] = 987654321
    segs[3]["right_neighbor_id"] = str(ids[0])
    fast = av2._lane_columns_fast(segs, ids)
    checked = av2._lane_columns_checked(segs, ids, tmp_path / "m.json")
    assert fast is not None and fast.dangling == 2
    _assert_columns_equal(fast, checked)


def _write_map(src: Path, dst: Path, edit) -> Path:
    raw = json.loads(src.read_text())
    edit(raw)
    dst.write_text(json.dumps(raw))
    return dst


def _read(path: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return av2.read_map(path)


def _count_checked_lane_reads(monkeypatch) -> list[Path]:
    """The maps whose lanes :func:`av2._lane_columns_checked` (the fast path's fallback) reads."""
    calls: list[Path] = []
    checked = av2._lane_columns_checked

    def counting(segs, ids, path):
        calls.append(path)
        return checked(segs, ids, path)

    monkeypatch.setattr(av2, "_lane_columns_checked", counting)
    return calls


def test_points_without_z_or_as_strings_read_as_before(tmp_path, monkeypatch):
    """The fast path needs x, y and z on every point; other points go the checked way (z = 0)."""
    src = _map_files()[0]
    calls = _count_checked_lane_reads(monkeypatch)

    def zero_z(raw):
        for v in raw["lane_segments"].values():
            for side in ("left_lane_boundary", "right_lane_boundary"):
                for p in v[side]:
                    p["z"] = 0.0
        for v in raw["drivable_areas"].values():
            for p in v["area_boundary"]:
                p["z"] = 0.0

    def drop_z(raw):
        zero_z(raw)
        for v in raw["lane_segments"].values():
            for p in v["left_lane_boundary"]:
                del p["z"]
        for v in raw["drivable_areas"].values():
            for p in v["area_boundary"]:
                del p["z"]

    def as_strings(raw):
        zero_z(raw)
        first = next(iter(raw["lane_segments"].values()))
        first["right_lane_boundary"][0]["x"] = str(first["right_lane_boundary"][0]["x"])

    ref = _read(_write_map(src, tmp_path / "z.json", zero_z))
    assert not calls  # the reference is the fast path's
    # A point without z is the checked path's; a numeric string converts in the fast path, as there.
    for name, edit, checked in (("noz", drop_z, True), ("str", as_strings, False)):
        got = _read(_write_map(src, tmp_path / f"{name}.json", edit))
        assert calls == ([tmp_path / f"{name}.json"] if checked else [])
        calls.clear()
        if not checked:
            segs, ids = _segments(tmp_path / f"{name}.json")
            _assert_columns_equal(av2._lane_columns_fast(segs, ids), av2._lane_columns_checked(segs, ids, src))
        for field in ("centerline_m", "left_boundary_m", "right_boundary_m", "successors", "lane_id"):
            assert np.array_equal(getattr(got.lanes, field), getattr(ref.lanes, field)), (name, field)
        assert np.array_equal(got.areas.drivable_area_m, ref.areas.drivable_area_m), name


def _first_lane(raw) -> dict:
    return next(iter(raw["lane_segments"].values()))


@pytest.mark.parametrize(
    ("edit", "error"),
    [
        (lambda v: v.pop("right_lane_boundary"), DataFormatError),
        (lambda v: v["left_lane_boundary"][1].pop("x"), DataFormatError),
        (lambda v: v["left_lane_boundary"].__setitem__(0, [1.0, 2.0]), DataFormatError),
        (lambda v: v["left_lane_boundary"][0].__setitem__("y", "north"), DataFormatError),
        (lambda v: v["left_lane_boundary"][0].__setitem__("y", None), DataFormatError),
        (lambda v: v.__setitem__("right_lane_boundary", v["right_lane_boundary"][:1]), DataFormatError),
        (lambda v: v.__setitem__("lane_type", "TRAM"), DataFormatError),
        (lambda v: v.__setitem__("successors", ["abc"]), DataFormatError),
        (lambda v: v.__setitem__("successors", 7), DataFormatError),
        (lambda v: v.__setitem__("successors", "123"), DataFormatError),
        (lambda v: v.__setitem__("predecessors", [1.5]), DataFormatError),
        (lambda v: v.__setitem__("left_neighbor_id", "abc"), DataFormatError),
        (lambda v: v.__setitem__("right_neighbor_id", [1]), DataFormatError),
        (lambda v: v.__setitem__("id", 2**70), DataFormatError),
        (lambda v: v.__setitem__("is_intersection", "false"), DataFormatError),
        (lambda v: v.__setitem__("is_intersection", None), DataFormatError),
    ],
    ids=[
        "no-boundary",
        "no-x",
        "list-point",
        "text-y",
        "null-y",
        "one-point",
        "lane-type",
        "bad-id",
        "not-a-list",
        "text-list",
        "float-id",
        "text-neighbour",
        "list-neighbour",
        "huge-lane-id",
        "text-intersection",
        "null-intersection",
    ],
)
def test_bad_lanes_raise_the_checked_paths_errors(tmp_path, edit, error):
    src = _map_files()[0]
    path = _write_map(src, tmp_path / "bad.json", lambda raw: edit(_first_lane(raw)))
    with pytest.raises(error) as got:
        _read(path)
    segs, ids = _segments(path)
    map_level = ("fewer than 2", "non-finite", "64-bit")  # read_map's own checks, not the lane columns'
    if not any(m in str(got.value) for m in map_level):  # the lane columns' error: the fast path refused the map
        try:
            refused = av2._lane_columns_fast(segs, ids) is None
        except Exception:  # noqa: BLE001 - raising is the fast path's other way to refuse
            refused = True
        assert refused
    if error is DataFormatError and not any(m in str(got.value) for m in map_level):
        with pytest.raises(error) as expected:
            av2._lane_columns_checked(segs, ids, path)
        assert str(got.value) == str(expected.value)


# ---------------------------------------------------------------------------- scenario parquet


def _numpy_reference(table: pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """(track ids, object types) of the agents as the per-row numpy reader built them."""
    df = {c: table.column(c).to_numpy(zero_copy_only=False) for c in ("track_id", "object_type")}
    uniq, agent_idx = np.unique(df["track_id"].astype(str), return_inverse=True)
    obj_type = np.empty(len(uniq), dtype=object)
    obj_type[agent_idx] = df["object_type"].astype(str)
    return uniq.astype(str), obj_type.astype(str)


@pytest.mark.parametrize(
    "column",
    [
        pa.chunked_array([["b", None, "a", "None", "b"], ["é", "a", "", "zz"]]),
        pa.chunked_array([pa.array(["x", "y", "x"], type=pa.large_string())]),
        pa.chunked_array([[3, 1, 3, 22]]),
    ],
    ids=["text-with-nulls", "large-text", "integers"],
)
def test_str_codes_equal_numpy_unique(column):
    values, codes = av2._str_codes(column)
    ref_values, ref_codes = np.unique(column.to_numpy(zero_copy_only=False).astype(str), return_inverse=True)
    assert values.dtype == ref_values.dtype and np.array_equal(values, ref_values)
    assert np.array_equal(codes, ref_codes)


def test_agent_type_is_the_last_rows_and_ids_read_as_before(tmp_path):
    src = sorted(p for p in SAMPLE_SCENES.iterdir() if p.is_dir())[0]
    d = tmp_path / src.name
    shutil.copytree(src, d)
    parquet = next(d.glob("scenario_*.parquet"))
    table = pq.read_table(parquet)
    focal = table.column("focal_track_id")[0].as_py()
    tracks = table.column("track_id").to_pylist()
    other = next(t for t in tracks if t != focal)
    rows = [i for i, t in enumerate(tracks) if t == other]
    types = table.column("object_type").to_pylist()
    for i in rows[:-1]:
        types[i] = "riderless_bicycle"  # a longer name on every row but the agent's last
    tracks = [None if t == other else t for t in tracks]  # a null track id reads as "None"
    i_type, i_track = table.schema.get_field_index("object_type"), table.schema.get_field_index("track_id")
    table = table.set_column(i_type, "object_type", pa.array(types)).set_column(i_track, "track_id", pa.array(tracks))
    pq.write_table(table, parquet)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = av2.read_scenario(d)
    ids, obj_types = _numpy_reference(table)
    assert scene.agents.track_id.dtype == ids.dtype and np.array_equal(scene.agents.track_id, ids)
    assert scene.agents.object_type.dtype == obj_types.dtype and np.array_equal(scene.agents.object_type, obj_types)
    assert "None" in scene.agents.track_id.tolist()


def _scene_arrays(scene) -> dict:
    """Every array of a Scene (dtype and bytes) and its scalar fields, for byte-for-byte comparison."""
    out = {k: getattr(scene, k) for k in ("scenario_id", "city", "num_observed", "focal_index", "description")}
    out["extras"] = dict(scene.extras)
    for part in ("agents", "lanes", "areas"):
        obj = getattr(scene, part)
        for k, v in vars(obj).items():
            if isinstance(v, np.ndarray):
                out[f"{part}.{k}"] = (v.dtype.str, v.shape, v.tobytes())
    out["timestamps_ns"] = (scene.timestamps_ns.dtype.str, scene.timestamps_ns.tobytes())
    return out


def _count_plain_reads(monkeypatch) -> list[Path]:
    """The files :func:`av2._read_table` (the plain read, the fast read's fallback) is called on."""
    calls: list[Path] = []
    plain = av2._read_table

    def counting(path, kind):
        calls.append(path)
        return plain(path, kind)

    monkeypatch.setattr(av2, "_read_table", counting)
    return calls


def _read_both(folder: Path, monkeypatch) -> tuple:
    """(fast read, plain read, whether the fast read fell back to the plain one) of a scenario
    folder: the plain one with the dictionary read refused (and checked to have run)."""
    calls = _count_plain_reads(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fast = av2.read_scenario(folder)
        fell_back = bool(calls)
        calls.clear()
        with monkeypatch.context() as m:
            m.setattr(av2, "_clean_dict", lambda col: None)
            plain = av2.read_scenario(folder)
    assert calls, "the plain read did not run"
    return fast, plain, fell_back


def _scenario_folders() -> list[Path]:
    folders = sorted(p for p in SAMPLE_SCENES.iterdir() if p.is_dir())[:6]
    return folders + ([FORECASTING] if FORECASTING.is_dir() else [])


@pytest.mark.parametrize("folder", _scenario_folders(), ids=lambda p: p.name[:16])
def test_dictionary_read_equals_the_plain_read(folder, monkeypatch):
    parquet, _ = av2.scenario_files(folder)
    _, col = av2._read_scenario_table(parquet)
    assert all(isinstance(col[c], av2._Dict) for c in av2._TEXT_COLUMNS)  # the fast path serves these files
    fast, plain, fell_back = _read_both(folder, monkeypatch)
    assert not fell_back
    assert _scene_arrays(fast) == _scene_arrays(plain)


def _edited_scene(tmp_path: Path, name: str, edit, **write) -> Path:
    src = sorted(p for p in SAMPLE_SCENES.iterdir() if p.is_dir())[0]
    d = tmp_path / name
    shutil.copytree(src, d)
    parquet = next(d.glob("scenario_*.parquet"))
    pq.write_table(edit(pq.read_table(parquet)), parquet, **write)
    return d


def _set(name: str, values):
    return lambda t: t.set_column(t.schema.get_field_index(name), name, values(t.column(name)))


@pytest.mark.parametrize(
    ("edit", "write"),
    [
        (_set("track_id", lambda c: pa.array(c.to_pylist()).dictionary_encode()), {}),
        (_set("track_id", lambda c: pa.array(c.to_pylist(), pa.large_string())), {}),
        (_set("track_id", lambda c: pa.array([c[0].as_py() + "\x00", *c.to_pylist()[1:]])), {}),
        (lambda t: t.drop_columns(["length_m", "width_m"]), {}),
        (lambda t: t.replace_schema_metadata({}), {}),
    ],
    ids=["stored-dictionary", "large-string", "nul-char", "no-sizes", "no-metadata"],
)
def test_unusual_files_the_fast_read_serves_read_as_the_plain_read(tmp_path, monkeypatch, edit, write):
    fast, plain, fell_back = _read_both(_edited_scene(tmp_path, "s", edit, **write), monkeypatch)
    assert not fell_back  # the fast read served the file: the comparison below is fast vs plain
    assert _scene_arrays(fast) == _scene_arrays(plain)


def test_several_row_groups_take_the_plain_read_and_read_as_one(tmp_path, monkeypatch):
    """A file of several row groups (columns of several chunks) is the plain read's; it reads as
    the same rows in one row group do through the fast read."""
    one = _edited_scene(tmp_path, "one", lambda t: t)
    several = _edited_scene(tmp_path, "several", lambda t: t, row_group_size=100)
    assert pq.ParquetFile(next(several.glob("scenario_*.parquet"))).num_row_groups > 1
    calls = _count_plain_reads(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = av2.read_scenario(one)
        assert not calls  # the fast read
        got = av2.read_scenario(several)
    assert len(calls) == 1  # the plain read
    assert _scene_arrays(got) == _scene_arrays(ref)


def test_a_null_object_type_takes_the_plain_read_and_reads_as_numpy_does(tmp_path, monkeypatch):
    folder = _edited_scene(tmp_path, "s", _set("object_type", lambda c: pa.array([None, *c.to_pylist()[1:]])))
    ref = av2.read_scenario(_edited_scene(tmp_path, "ref", lambda t: t))  # the fast read of the unedited rows
    calls = _count_plain_reads(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = av2.read_scenario(folder)
    assert len(calls) == 1  # a null is not for the fast read
    ids, types = _numpy_reference(pq.read_table(next(folder.glob("scenario_*.parquet"))))
    assert np.array_equal(got.agents.track_id, ids) and np.array_equal(got.agents.object_type, types)
    got_arrays, ref_arrays = _scene_arrays(got), _scene_arrays(ref)
    del got_arrays["agents.object_type"], ref_arrays["agents.object_type"]
    assert got_arrays == ref_arrays


@pytest.mark.parametrize(
    ("edit", "fast_runs", "message"),
    [
        (lambda t: t.drop_columns(["track_id"]), False, "missing columns ['track_id']"),
        (lambda t: t.slice(0, 0), False, "scenario has no rows"),
        (_set("city", lambda c: pa.array(["a"] * (len(c) - 1) + ["b"])), True, "column city is not constant"),
        (_set("focal_track_id", lambda c: pa.array(["nobody"] * len(c))), True, "focal track nobody has no rows"),
        (lambda t: pa.concat_tables([t, t.slice(0, 1)]), True, "duplicate rows for track"),
        (_set("position_y", lambda c: pa.array([*c.to_pylist()[:-1], float("nan")])), True, "position_y is not finite"),
    ],
    ids=["no-track-id", "no-rows", "city-varies", "focal-absent", "duplicate-row", "nan-y"],
)
def test_bad_scenario_files_give_the_plain_reads_one_line_error(tmp_path, monkeypatch, edit, fast_runs, message):
    """Where the fast read serves a bad file, its error is the plain read's; a file it cannot
    serve (a column or every row missing) goes to the plain read, which names what is wrong."""
    folder = _edited_scene(tmp_path, "s", edit)
    calls = _count_plain_reads(monkeypatch)
    with pytest.raises(DataFormatError) as fast:
        av2.read_scenario(folder)
    assert bool(calls) is not fast_runs
    calls.clear()
    with monkeypatch.context() as m, pytest.raises(DataFormatError) as plain:
        m.setattr(av2, "_clean_dict", lambda col: None)
        av2.read_scenario(folder)
    assert calls  # the plain read ran
    assert str(fast.value) == str(plain.value) and "\n" not in str(fast.value)
    assert message in str(fast.value)


def test_garbage_parquet_gives_its_one_line_error(tmp_path):
    folder = _edited_scene(tmp_path, "s", lambda t: t)
    next(folder.glob("scenario_*.parquet")).write_bytes(b"PAR1 not parquet at all")
    with pytest.raises(DataFormatError, match="not a readable parquet file") as got:
        av2.read_scenario(folder)
    assert "\n" not in str(got.value)


@pytest.mark.parametrize("path", _map_files(), ids=lambda p: p.parent.name[:16])
def test_padded_boundaries_equal_pad_polylines(path):
    """read_map's mask-assigned boundaries and reference padding equal the per-lane padding."""
    from pih.scene import pad_ids, pad_polylines

    segs, ids = _segments(path)
    cols = av2._lane_columns_checked(segs, ids, path)
    lanes = _read(path).lanes
    width = max(int(cols.left_counts.max()), int(cols.right_counts.max()))  # both sides share the widest
    for points, counts, got, valid in (
        (cols.left_points, cols.left_counts, lanes.left_boundary_m, lanes.left_boundary_valid),
        (cols.right_points, cols.right_counts, lanes.right_boundary_m, lanes.right_boundary_valid),
    ):
        ref, ref_valid = pad_polylines(np.split(points, np.cumsum(counts)[:-1]), 3)
        assert got.shape == (len(ids), width, 3) and got.dtype == ref.dtype
        assert np.array_equal(got[:, : ref.shape[1]], ref) and not got[:, ref.shape[1] :].any()
        assert np.array_equal(valid[:, : ref.shape[1]], ref_valid) and not valid[:, ref.shape[1] :].any()
    known = set(ids)
    for key, got, valid in (
        ("successors", lanes.successors, lanes.successors_valid),
        ("predecessors", lanes.predecessors, lanes.predecessors_valid),
    ):
        ref, ref_valid = pad_ids([[int(x) for x in v.get(key) or [] if int(x) in known] for v in segs])
        assert got.dtype == ref.dtype and np.array_equal(got, ref) and np.array_equal(valid, ref_valid)


@pytest.mark.parametrize(
    "edit",
    [
        lambda t: t,
        _set("position_x", lambda c: pa.array(np.round(c.to_numpy()).astype(np.int64))),
        _set("heading", lambda c: pa.array(c.to_numpy().astype(np.float32))),
    ],
    ids=["float64", "integer-x", "float32-heading"],
)
def test_every_row_lands_at_its_track_and_timestep(tmp_path, edit):
    """The motion columns placed by one flat index (float64 columns) or column by column (others)."""
    folder = _edited_scene(tmp_path, "s", edit)
    table = pq.read_table(next(folder.glob("scenario_*.parquet")))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = av2.read_scenario(folder)
    ag = scene.agents
    row = {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names}
    a = np.searchsorted(ag.track_id, row["track_id"].astype(str))
    t = row["timestep"]
    assert np.array_equal(ag.track_id[a], row["track_id"].astype(str))
    expect = {
        "position_m": np.stack([row["position_x"], row["position_y"]], -1).astype(np.float64),
        "velocity_mps": np.stack([row["velocity_x"], row["velocity_y"]], -1).astype(np.float64),
        "heading_rad": row["heading"].astype(np.float64),
    }
    for name, want in expect.items():
        got = getattr(ag, name)
        assert got[a, t].tobytes() == want.tobytes(), name
        rest = np.ones(ag.valid.shape, bool)
        rest[a, t] = False
        assert not got[rest].any() and np.array_equal(ag.valid, ~rest), name


@pytest.mark.parametrize("path", _map_files(), ids=lambda p: p.parent.name[:16])
def test_fast_areas_equal_the_checked_build(path, monkeypatch):
    """read_map's one-pass areas equal those of the per-polygon path (MapAreas.build)."""
    from pih.scene import MapAreas

    data = json.loads(path.read_text())
    areas_raw, cross_raw = data.get("drivable_areas") or {}, data.get("pedestrian_crossings") or {}
    fast = av2._areas_fast(areas_raw, cross_raw)
    assert fast is not None
    ref = MapAreas.build(
        {int(v.get("id", k)): av2._points(v["area_boundary"], path, "") for k, v in areas_raw.items()},
        {
            int(v.get("id", k)): (av2._points(v["edge1"], path, ""), av2._points(v["edge2"], path, ""))
            for k, v in cross_raw.items()
        },
    )
    for k, v in vars(ref).items():
        assert v.dtype == getattr(fast, k).dtype and v.tobytes() == getattr(fast, k).tobytes(), k
        assert v.shape == getattr(fast, k).shape, k
    monkeypatch.setattr(av2, "_areas_fast", lambda *a: None)  # and read_map gives either one
    assert _read(path).areas.drivable_area_m.tobytes() == fast.drivable_area_m.tobytes()


@pytest.mark.parametrize(
    "edit",
    [
        lambda raw: raw.__setitem__("pedestrian_crossings", {"1": {"edge1": [], "edge2": []}}),
        lambda raw: next(iter(raw["drivable_areas"].values())).pop("area_boundary"),
        lambda raw: [p.pop("z") for v in raw["drivable_areas"].values() for p in v["area_boundary"]],
        lambda raw: raw.__setitem__(
            "drivable_areas",
            {
                "1": {"id": 5, "area_boundary": [{"x": 0, "y": 0, "z": 0}]},
                "2": {"id": 5, "area_boundary": [{"x": 1, "y": 1, "z": 1}]},
            },
        ),
    ],
    ids=["empty-crossing", "no-boundary", "no-z", "repeated-id"],
)
def test_unusual_areas_are_refused_by_the_fast_path(tmp_path, edit):
    path = _write_map(_map_files()[0], tmp_path / "m.json", edit)
    data = json.loads(path.read_text())
    try:
        refused = av2._areas_fast(data.get("drivable_areas") or {}, data.get("pedestrian_crossings") or {}) is None
    except Exception:  # noqa: BLE001 - raising is the fast path's other way to refuse
        refused = True
    assert refused


@pytest.mark.parametrize(
    "values",
    [
        ["b", "a", "b", "c", "a"],
        ["", "None", "none", "0", "00", "10", "9"],
        ["a\x00", "a", "a\x00b", "a\x00\x00", "ab", "\x00"],  # numpy drops trailing NULs
        ["é", "e", "z", "\U0001f600", "ß", "É", "\u00a0"],
        ["x"],
    ],
    ids=["letters", "digits-and-empty", "nul-chars", "unicode", "one"],
)
def test_unique_inverse_equals_numpy_unique(values):
    strs = np.asarray(values, dtype=object).astype(str)
    uniq, inverse = av2._unique_inverse(strs)
    ref_uniq, ref_inverse = np.unique(strs, return_inverse=True)
    assert uniq.dtype == ref_uniq.dtype and uniq.tobytes() == ref_uniq.tobytes()
    assert inverse.dtype == ref_inverse.dtype and np.array_equal(inverse, ref_inverse)
