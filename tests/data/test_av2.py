"""AV2 reader and writer on the real samples, round trips, and every bad input of the issue."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.feather as feather
import pyarrow.parquet as pq
import pytest

from pih.data.av2 import (
    WindowConfig,
    cut_windows,
    find_scenario_dirs,
    read_map,
    read_scenario,
    read_sensor_log,
    write_scenario,
)
from pih.errors import DataFormatError, DataRepairWarning
from pih.geometry import point_to_polylines
from tests.conftest import FORECASTING, SENSOR_LOGS, read_quiet

pytestmark = pytest.mark.skipif(not FORECASTING.is_dir(), reason="real AV2 data not found")


def assert_scenes_equal(a, b, atol=1e-6):
    assert a.scenario_id == b.scenario_id and a.city == b.city and a.num_observed == b.num_observed
    assert a.focal_track_id == b.focal_track_id and a.description == b.description
    order = np.argsort(b.agents.track_id)
    assert np.array_equal(np.sort(a.agents.track_id), b.agents.track_id[order])
    ia = np.argsort(a.agents.track_id)
    for name in ("position_m", "heading_rad", "velocity_mps"):
        np.testing.assert_allclose(getattr(a.agents, name)[ia], getattr(b.agents, name)[order], atol=atol)
    assert np.array_equal(a.agents.valid[ia], b.agents.valid[order])
    assert np.array_equal(a.agents.object_type[ia], b.agents.object_type[order])
    np.testing.assert_allclose(a.agents.size_m[ia], b.agents.size_m[order], atol=atol, equal_nan=True)
    assert np.array_equal(a.lanes.lane_id, b.lanes.lane_id)
    np.testing.assert_allclose(a.lanes.centerline_m, b.lanes.centerline_m, atol=atol)
    np.testing.assert_allclose(a.lanes.left_boundary_m, b.lanes.left_boundary_m, atol=atol)
    for name in ("successors", "predecessors", "left_neighbor_id", "right_neighbor_id", "is_intersection", "lane_type"):
        assert np.array_equal(getattr(a.lanes, name), getattr(b.lanes, name)), name
    assert np.array_equal(a.areas.crosswalk_id, b.areas.crosswalk_id)
    np.testing.assert_allclose(a.areas.drivable_area_m, b.areas.drivable_area_m, atol=atol)
    # AV2 stores only start and end timestamps: steps read back evenly spaced (sweep jitter: a few ms).
    np.testing.assert_allclose(a.timestamps_ns, b.timestamps_ns, rtol=0, atol=1e7)


def test_real_forecasting_scenario_loads(real_scene):
    s = real_scene
    raw = json.loads(next(FORECASTING.glob("log_map_archive_*.json")).read_text())
    assert s.agents.num_agents == 58
    assert s.focal_track_id == "138951"
    assert s.num_timesteps == 110 and s.num_observed == 50
    assert s.lanes.num_lanes == len(raw["lane_segments"])
    assert s.city == "austin"
    # Derived centrelines agree with the centrelines the archive happens to store (<= 0.5 m).
    lane = raw["lane_segments"][str(int(s.lanes.lane_id[0]))]
    stored = np.array([[p["x"], p["y"]] for p in lane["centerline"]])
    for p in s.lanes.centerline_m[0]:
        d, _, _ = point_to_polylines(stored[None], p)
        assert d[0] < 0.5


def test_dangling_lane_references_are_repaired_with_a_warning():
    with pytest.warns(DataRepairWarning, match="dropped .* lane references"):
        read_map(next(FORECASTING.glob("log_map_archive_*.json")))


def test_round_trip_of_the_real_scenario(tmp_path, real_scene):
    folder = write_scenario(real_scene, tmp_path)
    assert_scenes_equal(real_scene, read_quiet(folder))


@pytest.mark.parametrize("log", SENSOR_LOGS, ids=lambda p: p.name[:8])
def test_sensor_log_windows(tmp_path, log):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sensor = read_sensor_log(log)
    windows = cut_windows(sensor, WindowConfig())
    assert len(windows) >= 10
    ego = sensor.agents.index_of("ego")
    assert sensor.agents.valid[ego].all()
    for w in windows:
        f = w.focal_index
        assert w.num_timesteps == 50 and w.num_observed == 20
        assert w.agents.valid[f].all()
        travel = np.linalg.norm(w.agents.position_m[f, -1] - w.agents.position_m[f, 0])
        assert travel >= 5.0
        assert w.agents.object_type[f] in ("vehicle", "bus")
    for w in windows[:: max(1, len(windows) // 10)]:
        assert_scenes_equal(w, read_quiet(write_scenario(w, tmp_path)))


def test_sensor_cuboids_are_in_the_city_frame(tmp_path):
    """A cuboid annotated in the ego frame lands at R * p + t in the city frame."""
    log = SENSOR_LOGS[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sensor = read_sensor_log(log)
    ann = feather.read_table(log / "annotations.feather")
    poses = feather.read_table(log / "city_SE3_egovehicle.feather")
    row = SimpleNamespace(**{k: v[0] for k, v in ann.slice(123, 1).to_pydict().items()})
    hit = pc.equal(poses.column("timestamp_ns"), pa.scalar(row.timestamp_ns, poses.schema.field("timestamp_ns").type))
    pose = SimpleNamespace(**{k: v[0] for k, v in poses.filter(hit).to_pydict().items()})
    qw, qx, qy, qz = pose.qw, pose.qx, pose.qy, pose.qz
    rot = np.array(
        [
            [1 - 2 * (qy**2 + qz**2), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
            [2 * (qx * qy + qz * qw), 1 - 2 * (qx**2 + qz**2), 2 * (qy * qz - qx * qw)],
            [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx**2 + qy**2)],
        ]
    )
    expected = rot @ np.array([row.tx_m, row.ty_m, row.tz_m]) + np.array([pose.tx_m, pose.ty_m, pose.tz_m])
    a = sensor.agents.index_of(row.track_uuid)
    t = int(np.searchsorted(sensor.timestamps_ns, row.timestamp_ns))
    np.testing.assert_allclose(sensor.agents.position_m[a, t], expected[:2], atol=1e-6)


# ----------------------------------------------------------------------------- bad inputs


def _copy_scenario(tmp_path: Path) -> tuple[Path, Path, Path]:
    d = tmp_path / "scen"
    shutil.copytree(FORECASTING, d)
    return d, next(d.glob("scenario_*.parquet")), next(d.glob("log_map_archive_*.json"))


def _rewrite(parquet: Path, fn) -> None:
    """Rewrite a scenario parquet through ``fn(table) -> table`` (pyarrow only, keeps metadata)."""
    table = pq.read_table(parquet)
    pq.write_table(fn(table).replace_schema_metadata(table.schema.metadata), parquet)


def test_missing_folder_and_files(tmp_path):
    with pytest.raises(DataFormatError, match="not a directory"):
        read_scenario(tmp_path / "nope")
    d, parquet, map_json = _copy_scenario(tmp_path)
    map_json.unlink()
    with pytest.raises(DataFormatError, match="no log_map_archive"):
        read_scenario(d)
    parquet.unlink()
    with pytest.raises(DataFormatError, match="no scenario_.*parquet"):
        read_scenario(d)


def test_truncated_and_non_parquet_files(tmp_path):
    d, parquet, _ = _copy_scenario(tmp_path)
    data = parquet.read_bytes()
    parquet.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataFormatError, match=r"scenario_.*\.parquet: not a readable parquet file"):
        read_scenario(d)
    parquet.write_text("track_id,timestep\n1,2\n")
    with pytest.raises(DataFormatError, match="not a readable parquet file"):
        read_scenario(d)


def test_missing_columns(tmp_path):
    d, parquet, _ = _copy_scenario(tmp_path)
    _rewrite(parquet, lambda t: t.drop_columns(["heading"]))
    with pytest.raises(DataFormatError, match=r"missing columns \['heading'\]"):
        read_scenario(d)


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_positions(tmp_path, value):
    d, parquet, _ = _copy_scenario(tmp_path)

    def poison(t):
        x = t.column("position_x").to_numpy().copy()
        x[7] = value
        i = t.schema.get_field_index("position_x")
        return t.set_column(i, t.schema.field(i), pa.array(x, t.schema.field(i).type))

    _rewrite(parquet, poison)
    with pytest.raises(DataFormatError, match="position_x is not finite"):
        read_scenario(d)


@pytest.mark.parametrize(
    ("value", "message"), [(10**12, "outside 1..100000"), (0, "outside 1..100000"), ("many", "not a whole number")]
)
def test_bad_num_timestamps_is_a_one_line_error(tmp_path, value, message):
    """A declared length beyond any scenario's is refused before the [agents, timesteps] arrays are made."""
    d, parquet, _ = _copy_scenario(tmp_path)

    def declare(t):
        i = t.schema.get_field_index("num_timestamps")
        col = pa.array([value] * len(t), pa.string() if isinstance(value, str) else pa.int64())
        return t.set_column(i, pa.field("num_timestamps", col.type), col)

    _rewrite(parquet, declare)
    with pytest.raises(DataFormatError, match=message):
        read_scenario(d)


def test_absent_focal_track(tmp_path):
    d, parquet, _ = _copy_scenario(tmp_path)
    _rewrite(parquet, lambda t: t.filter(pc.not_equal(t.column("track_id"), "138951")))
    with pytest.raises(DataFormatError, match="focal track 138951 has no rows"):
        read_scenario(d)


def test_duplicate_track_timestep_rows(tmp_path):
    d, parquet, _ = _copy_scenario(tmp_path)
    _rewrite(parquet, lambda t: pa.concat_tables([t, t.slice(3, 1)]))
    with pytest.raises(DataFormatError, match="duplicate rows for track"):
        read_scenario(d)


def test_map_without_lanes_and_broken_json(tmp_path):
    d, _, map_json = _copy_scenario(tmp_path)
    raw = json.loads(map_json.read_text())
    raw["lane_segments"] = {}
    map_json.write_text(json.dumps(raw))
    with pytest.raises(DataFormatError, match="map has no lane segments"):
        read_scenario(d)
    map_json.write_text("{not json")
    with pytest.raises(DataFormatError, match="not valid JSON"):
        read_scenario(d)


def _column_as(name: str, fn, typ=None):
    """A _rewrite function replacing column ``name`` by ``fn(its values)``."""

    def rewrite(t):
        i = t.schema.get_field_index(name)
        arr = pa.array(fn(t.column(name).to_pylist()), typ)
        return t.set_column(i, pa.field(name, arr.type), arr)

    return rewrite


@pytest.mark.parametrize(
    ("name", "fn", "message"),
    [
        ("position_x", lambda v: ["abc"] * len(v), "column position_x is not numeric \\(e.g. 'abc'\\)"),
        ("heading", lambda v: [None if i == 3 else "x" for i in range(len(v))], "column heading is not numeric"),
        ("object_category", lambda v: ["cat"] * len(v), "column object_category is not numeric"),
        ("object_category", lambda v: [1.5] * len(v), "object_category must hold whole numbers, not 1.5"),
        ("object_category", lambda v: [1e30] * len(v), "object_category must hold whole numbers, not 1e\\+30"),
        ("timestep", lambda v: [x + 0.5 for x in v], "timestep must hold whole numbers, not 0.5"),
        ("timestep", lambda v: ["t"] * len(v), "column timestep is not numeric"),
        ("track_id", lambda v: [[x] for x in v], "column track_id holds list<element: string>, not text or numbers"),
        ("observed", lambda v: ["False"] * len(v), "column observed is not numeric"),
        ("observed", lambda v: [2] * len(v), "observed must hold booleans"),
        ("start_timestamp", lambda v: ["soon"] * len(v), "column start_timestamp is not numeric"),
    ],
)
def test_a_malformed_column_is_a_one_line_error_naming_it(tmp_path, name, fn, message):
    """Text where numbers belong, fractions in whole-number columns (a timestep of 3.5 was cut to 3
    before: a silently wrong scene) and list columns: one line naming the column."""
    d, parquet, _ = _copy_scenario(tmp_path)
    _rewrite(parquet, _column_as(name, fn))
    with pytest.raises(DataFormatError, match=message) as e:
        read_scenario(d)
    assert "\n" not in str(e.value) and str(e.value).startswith(str(parquet))


def test_numeric_text_and_whole_floats_still_read_as_numbers(tmp_path, real_scene):
    d, parquet, _ = _copy_scenario(tmp_path)
    _rewrite(parquet, _column_as("position_x", lambda v: [repr(x) for x in v]))
    _rewrite(parquet, _column_as("timestep", lambda v: [float(x) for x in v]))
    _rewrite(parquet, _column_as("observed", lambda v: [int(x) for x in v]))
    assert_scenes_equal(read_quiet(d), real_scene, atol=0.0)


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("lane_segments", [1], "lane_segments is a JSON array, not an object"),
        ("drivable_areas", [1, 2], "drivable_areas is a JSON array, not an object"),
        ("pedestrian_crossings", "x", "pedestrian_crossings is a JSON string, not an object"),
    ],
)
@pytest.mark.filterwarnings("ignore::pih.errors.DataRepairWarning")  # the real map's dangling references
def test_a_map_section_of_the_wrong_kind_is_named(tmp_path, key, value, message):
    d, _, map_json = _copy_scenario(tmp_path)
    raw = json.loads(map_json.read_text())
    raw[key] = value
    map_json.write_text(json.dumps(raw))
    with pytest.raises(DataFormatError, match=message):
        read_scenario(d)


def test_successors_pointing_at_absent_lanes_are_dropped(tmp_path):
    d, _, map_json = _copy_scenario(tmp_path)
    raw = json.loads(map_json.read_text())
    first = next(iter(raw["lane_segments"].values()))
    first["successors"] = [123456789]
    first["left_neighbor_id"] = 987654321
    map_json.write_text(json.dumps(raw))
    with pytest.warns(DataRepairWarning):
        s = read_scenario(d)
    row = s.lanes.index_by_id[int(first["id"])]
    assert 123456789 not in s.lanes.successors[row] and s.lanes.left_neighbor_id[row] == -1


@pytest.mark.parametrize(
    ("value", "shown"),
    [("false", '"false"'), ("true", '"true"'), (0, "0"), (1, "1"), (None, "null"), ([], "[]")],
    ids=["text-false", "text-true", "zero", "one", "null", "list"],
)
def test_a_non_boolean_is_intersection_names_the_lane(tmp_path, value, shown):
    """Only JSON true / false (or no key: false) is read: bool("false") was True."""
    d, _, map_json = _copy_scenario(tmp_path)
    raw = json.loads(map_json.read_text())
    lanes = list(raw["lane_segments"].values())
    lanes[3]["is_intersection"] = value
    map_json.write_text(json.dumps(raw))
    with pytest.raises(DataFormatError) as got:
        read_quiet(d)
    msg = f"lane {lanes[3]['id']} is_intersection must be true or false, not {shown}"
    assert str(got.value).endswith(msg) and "\n" not in str(got.value)


def test_boolean_and_missing_is_intersection_read_as_given(tmp_path):
    d, _, map_json = _copy_scenario(tmp_path)
    raw = json.loads(map_json.read_text())
    lanes = list(raw["lane_segments"].values())
    lanes[0]["is_intersection"], lanes[1]["is_intersection"] = True, False
    del lanes[2]["is_intersection"]
    map_json.write_text(json.dumps(raw))
    got = read_quiet(d).lanes
    rows = [got.index_by_id[int(v["id"])] for v in lanes[:3]]
    assert got.is_intersection[rows].tolist() == [True, False, False]


def test_sensor_log_pose_missing_for_an_annotation(tmp_path):
    src = SENSOR_LOGS[0]
    d = tmp_path / src.name
    shutil.copytree(src, d)
    poses = feather.read_table(d / "city_SE3_egovehicle.feather")
    first_ann_ts = feather.read_table(d / "annotations.feather").column("timestamp_ns")[0]
    poses = poses.filter(pc.not_equal(poses.column("timestamp_ns"), first_ann_ts))
    feather.write_feather(poses, d / "city_SE3_egovehicle.feather")
    with pytest.raises(DataFormatError, match=r"city_SE3_egovehicle.feather: no ego pose at 1 annotation timestamps"):
        read_sensor_log(d)


def test_find_scenario_dirs(tmp_path):
    assert find_scenario_dirs(FORECASTING) == [FORECASTING]
    with pytest.raises(DataFormatError, match="no such file"):
        find_scenario_dirs(tmp_path / "missing")
