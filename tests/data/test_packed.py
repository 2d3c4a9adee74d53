"""Packed scenes (.pihscene): exact round trips for every reader, one-line errors for every defect."""

from __future__ import annotations

import dataclasses
import json
import math
import struct
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest

from pih.data import detect_format, find_scenes, packed, read_scene
from pih.data.av2 import write_scenario
from pih.errors import DataFormatError
from pih.features import scene_features
from pih.scene import MapAreas, Scene
from tests.conftest import FORECASTING, SAMPLE_SCENES, read_quiet
from tests.helpers import straight_scene

SN = FORECASTING.parents[2] / "scenarionet"
SN_FILES = [
    p
    for p in (
        SN / "nuscenes-mini" / "sd_nuscenes_v1.0-mini_scene-0061.pkl",
        SN / "waymo" / "sd_waymo_training_20s_6f85f27e0243fc10.pkl",
    )
    if p.is_file()
]


# ------------------------------------------------------------------------------------- helpers


def assert_strictly_equal(a, b, where: str = "") -> None:
    """Equal values of equal types all the way down (1 != 1.0 != True; NaN == NaN; -0.0 != 0.0)."""
    assert type(a) is type(b), f"{where}: {type(a).__name__} != {type(b).__name__}"
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), where
    elif isinstance(a, np.generic):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), where
    elif isinstance(a, float):
        assert struct.pack("<d", a) == struct.pack("<d", b) or (math.isnan(a) and math.isnan(b)), where
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_strictly_equal(x, y, f"{where}[{i}]")
    elif isinstance(a, dict):
        assert list(a) == list(b) and [type(k) for k in a] == [type(k) for k in b], where
        for k in a:
            assert_strictly_equal(a[k], b[k], f"{where}[{k!r}]")
    else:
        assert a == b, where


def assert_same_scene(a: Scene, b: Scene) -> None:
    """Every field of two scenes equal: arrays bit for bit with their dtype, shape and writability."""
    for obj_a, obj_b, prefix in (
        (a, b, ""),
        (a.agents, b.agents, "agents."),
        (a.lanes, b.lanes, "lanes."),
        (a.areas, b.areas, "areas."),
    ):
        for f in dataclasses.fields(obj_a):
            x, y = getattr(obj_a, f.name), getattr(obj_b, f.name)
            if dataclasses.is_dataclass(x):
                continue
            assert_strictly_equal(x, y, prefix + f.name)
            if isinstance(x, np.ndarray):
                assert x.flags.writeable == y.flags.writeable, f"{prefix}{f.name} writeable"


def assert_same_features(a: Scene, b: Scene) -> None:
    """Every SceneFeatures field (model inputs and ground truth) identical."""
    fa, fb = scene_features(a), scene_features(b)
    for f in dataclasses.fields(fa):
        assert_strictly_equal(getattr(fa, f.name), getattr(fb, f.name), f.name)


def round_trip(scene: Scene, tmp_path: Path, name: str = "s") -> Scene:
    out = packed.write(scene, tmp_path / f"{name}.pihscene")
    return packed.read(out)


def craft(scene: Scene, header_fn=None, data_fn=None) -> bytes:
    """The packed bytes of ``scene`` after ``header_fn(header)`` and ``data_fn(data, header)`` edit
    them in place, with both checksums recomputed (a well-formed file that lies)."""
    buf = packed.to_bytes(scene)
    _magic, _version, hlen, _hcrc, _dcrc = packed.PREAMBLE.unpack_from(buf, 0)
    header = json.loads(buf[packed.PREAMBLE.size : packed.PREAMBLE.size + hlen])
    start = packed._align(packed.PREAMBLE.size + hlen)
    new_start = start + 1024  # room for a longer header
    for entry in header["arrays"]:
        entry[3] += new_start - start
    data = bytearray(buf[start:])
    if header_fn:
        header_fn(header)
    if data_fn:
        data_fn(data, header, new_start)
    text = json.dumps(header, separators=(",", ":")).encode()
    assert packed.PREAMBLE.size + len(text) <= new_start
    text = text.ljust(new_start - packed.PREAMBLE.size)  # JSON allows trailing spaces
    pre = packed.PREAMBLE.pack(packed.MAGIC, packed.VERSION, len(text), zlib.crc32(text), zlib.crc32(data))
    return pre + text + bytes(data)


def entry(header: dict, key: str) -> list:
    return next(e for e in header["arrays"] if e[0] == key)


def read_bytes(b: bytes, tmp_path: Path) -> Scene:
    p = tmp_path / "bad.pihscene"
    p.write_bytes(b)
    return packed.read(p)


def one_line_error(b: bytes, tmp_path: Path, match: str) -> None:
    with pytest.raises(DataFormatError, match=match) as e:
        read_bytes(b, tmp_path)
    assert "\n" not in str(e.value) and str(e.value).startswith(str(tmp_path / "bad.pihscene"))


# --------------------------------------------------------------------------------- round trips


def test_sample_scenes_round_trip_exactly(sample_scenes, tmp_path):
    for i, scene in enumerate(sample_scenes):
        back = round_trip(scene, tmp_path, str(i))
        assert_same_scene(scene, back)
        assert_same_features(scene, back)


@pytest.mark.parametrize("behaviour", ["lane_keep", "left_turn", "lane_change", "u_turn", "no_successor", "pull_off"])
def test_synthetic_scenes_round_trip_exactly(behaviour, tmp_path):
    from pih.data import synth

    scene = synth.generate_scene(7, 0, behaviour=behaviour)
    back = round_trip(scene, tmp_path)
    assert_same_scene(scene, back)
    assert_same_features(scene, back)


def test_hand_built_scene_and_empty_map_round_trip(tmp_path):
    from pih.data.av1 import _no_lanes

    for scene in (straight_scene(), straight_scene().replace(lanes=_no_lanes(), areas=MapAreas.build())):
        back = round_trip(scene, tmp_path)
        assert_same_scene(scene, back)
        assert_same_features(scene, back)


@pytest.mark.skipif(not FORECASTING.is_dir(), reason="real AV2 data not found")
def test_real_av2_scenario_round_trips_exactly(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = read_scene(FORECASTING)
    back = round_trip(scene, tmp_path)
    assert_same_scene(scene, back)
    assert_same_features(scene, back)
    assert back.extras["format"] == "av2"  # what the source was read as; read_scene says "packed"
    assert read_scene(tmp_path / "s.pihscene").extras["format"] == "packed"


@pytest.mark.skipif(not SN_FILES, reason="ScenarioNet samples not found")
def test_real_scenarionet_files_round_trip_exactly(tmp_path):
    for i, src in enumerate(SN_FILES):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            scene = read_scene(src)
        assert any(type(k) is int for k in scene.extras["lane_ids"])  # int keys survive JSON
        back = round_trip(scene, tmp_path, str(i))
        assert_same_scene(scene, back)
        assert_same_features(scene, back)


def test_extras_keep_their_exact_types(tmp_path):
    extras = {
        "ints": {1: "a", -2: "b"},
        "mixed": {None: 1, True: 2.0, 3.5: [1, (2, 3)], "s": {"nested": ()}, (1, "x"): False},
        "floats": [float("nan"), float("inf"), -0.0, 0.1, 1e308],
        "big": 2**80,
        "text": "Zürich \u2013 \U0001f697",
        "np_scalar": np.int64(7),
        "np_float": np.float32(0.1),
        "np_array": np.arange(6, dtype=np.uint16).reshape(2, 3),
        "np_text": np.array(["ab", "c"]),
        "empty": [],
    }
    scene = straight_scene().replace(extras=extras, description="free\ntext")
    back = round_trip(scene, tmp_path)
    assert_same_scene(scene, back)


def test_writable_flags_match_the_av2_reader(sample_scenes, tmp_path):
    back = round_trip(sample_scenes[0], tmp_path)
    assert back.agents.track_id.flags.writeable and not back.agents.position_m.flags.writeable
    assert not back.lanes.centerline_m.flags.writeable and back.lanes.lane_id.flags.writeable


def test_values_that_cannot_be_packed_are_refused(tmp_path):
    with pytest.raises(DataFormatError, match="cannot pack a value of type object"):
        packed.write(straight_scene().replace(extras={"x": object()}), tmp_path / "a.pihscene")
    sc = straight_scene()
    agents = dataclasses.replace(sc.agents, track_id=sc.agents.track_id.astype(object))
    with pytest.raises(DataFormatError, match="cannot pack agents.track_id: dtype \\|O"):
        packed.write(sc.replace(agents=agents), tmp_path / "b.pihscene")
    half = dataclasses.replace(sc.agents, position_m=sc.agents.position_m.astype(np.float16))
    with pytest.raises(DataFormatError, match="cannot pack agents.position_m: dtype <f2"):
        packed.write(sc.replace(agents=half), tmp_path / "c.pihscene")
    assert not list(tmp_path.iterdir())  # nothing half-written


# ---------------------------------------------------------------------------- bad files refused


def test_truncated_files_are_one_line_errors(tmp_path):
    good = packed.to_bytes(straight_scene())
    for cut in (0, 7, 20, 30, packed._align(packed.PREAMBLE.size + 10), len(good) // 2, len(good) - 1):
        one_line_error(good[:cut], tmp_path, "truncated")


def test_wrong_magic_version_and_corrupted_bytes(tmp_path):
    good = bytearray(packed.to_bytes(straight_scene()))
    one_line_error(b"PIHSCENX" + good[8:], tmp_path, "not a packed scene")
    one_line_error(good[:8] + struct.pack("<I", 99) + good[12:], tmp_path, "version 99")
    flipped = bytearray(good)
    flipped[packed.PREAMBLE.size + 5] ^= 1
    one_line_error(bytes(flipped), tmp_path, "header is corrupted")
    flipped = bytearray(good)
    flipped[-3] ^= 0x10
    one_line_error(bytes(flipped), tmp_path, "data is truncated or corrupted")
    one_line_error(bytes(good) + b"\0" * 64, tmp_path, "corrupted")


def _set(key: str, pos: int, value):
    def fn(h):
        entry(h, key)[pos] = value

    return fn


@pytest.mark.parametrize(
    ("header_fn", "match"),
    [
        (_set("agents.position_m", 3, 10**9), "lies outside"),
        (_set("agents.position_m", 3, -64), "lies outside"),
        (_set("agents.position_m", 3, 65), "lies outside"),  # unaligned
        (_set("agents.position_m", 1, "|O"), "dtype '\\|O'"),
        (_set("agents.position_m", 1, "float64"), "dtype 'float64'"),
        (_set("agents.position_m", 1, ">f8"), "dtype '>f8'"),
        (_set("agents.track_id", 1, "<f8"), "dtype '<f8'"),  # whitelisted, wrong kind for the field
        (_set("agents.position_m", 1, "<f2"), "dtype '<f2'"),  # half floats: metres lost far out
        (_set("lanes.centerline_m", 1, "<f2"), "dtype '<f2'"),
        (_set("agents.position_m", 2, [3, 50, 2, 1000]), "lies outside"),
        (_set("agents.position_m", 2, [3, 49, 2]), "position_m has shape|heading_rad has shape"),
        (_set("agents.position_m", 2, [3, -50, 2]), "bad shape"),
        (_set("agents.position_m", 2, "3x50"), "bad shape"),
        (_set("lanes.lane_id", 3, None), "lies outside"),
        (lambda h: h["arrays"].pop(), "missing arrays"),
        (lambda h: h["arrays"].append(list(h["arrays"][0])), "repeated array"),
        (lambda h: h["arrays"].append(["agents.secret", "<f8", [0], 0]), "unexpected"),
        (lambda h: h.update(more=1), "not \\{arrays, values\\}"),
        (lambda h: entry(h, "agents.heading_rad").__setitem__(3, entry(h, "agents.position_m")[3]), "overlap"),
        (lambda h: h["values"].pop("city"), "values are not the Scene's fields"),
        (lambda h: h["values"].update(num_observed=5.0), "num_observed is a float, not int"),
        (lambda h: h["values"].update(num_observed=True), "num_observed is a bool, not int"),
        (lambda h: h["values"].update(num_observed=99), "num_observed=99 outside"),
        (lambda h: h["values"].update(focal_index=3), "focal index 3 out of range"),
        (lambda h: h["values"].update(extras={"eval": "x"}), "unknown tagged value"),
        (lambda h: h["values"].update(extras={"dict": [[[1], 2]]}), "unhashable"),
        (lambda h: h["values"].update(extras={"dict": [[1]]}), "not a \\[key, value\\] pair"),
        (lambda h: h["values"].update(extras={"array": ["<i8", [2], [1]]}), "do not match its shape"),
        (lambda h: h["values"].update(extras={"array": ["|O", [1], [1]]}), "unknown tagged value"),
        (lambda h: h["values"].update(extras=[]), "extras is a list, not dict"),
    ],
)
def test_lying_headers_are_one_line_errors(header_fn, match, tmp_path):
    one_line_error(craft(straight_scene(), header_fn), tmp_path, match)


def _poke(key: str, index: int, raw: bytes):
    def fn(data, header, start):
        at = entry(header, key)[3] - start + index
        data[at : at + len(raw)] = raw

    return fn


@pytest.mark.parametrize(
    ("data_fn", "match"),
    [
        (_poke("agents.position_m", 8 * 10, struct.pack("<d", float("nan"))), "position_m is not finite for track a0"),
        (_poke("agents.heading_rad", 0, struct.pack("<d", float("inf"))), "heading_rad is not finite"),
        (_poke("agents.valid", 3, b"\x02"), "not booleans"),
        (_poke("agents.valid", 19, b"\x00"), "focal track a0 is not valid at the current step"),
        (_poke("lanes.successors", 0, struct.pack("<q", 999)), "successor ids \\[999\\] point at lanes absent"),
        (_poke("lanes.lane_id", 0, struct.pack("<q", 101)), "lane ids are not unique"),
        (_poke("lanes.centerline_m", 0, struct.pack("<d", float("nan"))), "centreline is not finite"),
        (_poke("lanes.left_boundary_valid", 1, b"\x00" * 5), "boundary has < 2 points"),
        (_poke("agents.track_id", 0, struct.pack("<I", 0x110000)), "outside Unicode"),
        (_poke("agents.track_id", 4, b"1\0\0\0"), "track ids are not unique"),
        (_poke("agents.object_type", 0, b"x\0\0\0"), "unknown object types"),
        (_poke("lanes.lane_type", 0, b"X\0\0\0"), "unknown lane types"),
    ],
)
def test_inconsistent_data_is_a_one_line_error(data_fn, match, tmp_path):
    one_line_error(craft(straight_scene(), data_fn=data_fn), tmp_path, match)


def test_crafted_file_without_edits_reads_back(tmp_path):
    assert_same_scene(straight_scene(), read_bytes(craft(straight_scene()), tmp_path))


def test_not_json_header_and_folder_are_errors(tmp_path):
    text = b"{not json"
    pre = packed.PREAMBLE.pack(packed.MAGIC, packed.VERSION, len(text), zlib.crc32(text), zlib.crc32(b""))
    data_start = packed._align(len(pre) + len(text))
    blob = (pre + text).ljust(data_start, b"\0")
    one_line_error(blob, tmp_path, "not valid JSON")
    with pytest.raises(DataFormatError, match="read one file"):
        packed.read(tmp_path)
    with pytest.raises(DataFormatError, match="cannot read"):
        packed.read(tmp_path / "missing.pihscene")


# ------------------------------------------------------------------------------ the registry


def test_find_scenes_and_read_scene_know_packed_files(tmp_path):
    root = tmp_path / "data"
    av2_dir = write_scenario(straight_scene(), root / "av2")
    (root / "deep").mkdir()
    p = packed.write(straight_scene().replace(scenario_id="p1"), root / "deep" / "p1.pihscene")
    (root / "deep" / ".p1.pihscene.123.tmp").write_bytes(b"half written")
    assert find_scenes(root) == sorted([av2_dir, p])
    assert find_scenes(p) == [p] and find_scenes(root / "deep") == [p]
    assert packed.find(root) == [p]
    assert detect_format(p) == "packed" and detect_format(root / "deep") == "packed"
    scene = read_scene(p)
    assert scene.scenario_id == "p1" and scene.extras["format"] == "packed"
    with pytest.raises(DataFormatError, match="read one file"):
        read_scene(root / "deep")


@pytest.mark.skipif(not SAMPLE_SCENES.is_dir(), reason="no sample scenes")
def test_packed_folder_reads_like_its_source(tmp_path):
    from pih.data.av2 import find_scenario_dirs

    for d in find_scenario_dirs(SAMPLE_SCENES)[:3]:
        scene = read_quiet(d)
        p = packed.write(scene, tmp_path / f"{scene.scenario_id}.pihscene")
        assert_same_features(read_scene(d), read_scene(p))


# ------------------------------------------------------------------------------------ pih pack


@pytest.fixture()
def small_tree(tmp_path):
    """An AV2 scene, a packed scene whose id is not a safe name (nested), and an unreadable AV2 folder."""
    root = tmp_path / "src"
    a = write_scenario(straight_scene().replace(scenario_id="one"), root / "a")
    (root / "deep").mkdir(parents=True)
    b = packed.write(straight_scene(speed_mps=5.0).replace(scenario_id="../two"), root / "deep" / "b.pihscene")
    bad = root / "bad" / "scen"
    bad.mkdir(parents=True)
    (bad / "scenario_x.parquet").write_text("garbage")
    (bad / "log_map_archive_x.json").write_text("{}")
    return root, a, b, bad


def invoke(*args: str):
    from typer.testing import CliRunner

    from pih.cli import app

    return CliRunner().invoke(app, list(args))


def test_pack_cli_packs_a_folder_and_skips_bad_scenes(small_tree, tmp_path):
    root, a, b, bad = small_tree
    out = tmp_path / "packed"
    r = invoke("pack", "--data", str(root), "--out", str(out))
    assert r.exit_code == 0, r.output
    assert "packed 2 of 3 scenes" in r.output and "skipped 1 unreadable" in r.output
    assert str(bad) in r.output
    files = sorted(p.name for p in out.iterdir())
    assert files == ["_two.pihscene", "one.pihscene"]  # "../two" made safe, no temporary files left
    assert find_scenes(out) == [out / "_two.pihscene", out / "one.pihscene"]
    for src, dst in ((a, "one"), (b, "_two")):
        assert_same_scene(read_scene(src), packed.read(out / f"{dst}.pihscene"))  # extras["format"] included
    # A non-empty --out is refused, then replaced with --overwrite (stale packed files go, others stay).
    r = invoke("pack", "--data", str(a), "--out", str(out))
    assert r.exit_code != 0 and "not empty" in str(r.exception)
    (out / "notes.txt").write_text("mine")
    r = invoke("pack", "--data", str(a), "--out", str(out), "--overwrite", "--workers", "1")
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "one.pihscene"]
    assert "removed 1 stale" in r.output


def test_pack_numbers_repeated_ids_and_refuses_nested_data_and_out(small_tree, tmp_path):
    root, a, _b, _bad = small_tree
    write_scenario(straight_scene().replace(scenario_id="one"), root / "z")  # the same id again
    out = tmp_path / "packed"
    res = packed.pack_scenes(root, out, workers=2, progress=False)
    assert sorted(p.name for p in res.written) == ["_two.pihscene", "one.pihscene", "one_2.pihscene"]
    assert len(res.skipped) == 1 and "scenario_x.parquet" in res.skipped[0]
    with pytest.raises(DataFormatError, match="lies inside --data"):
        packed.pack_scenes(root, root / "packed", progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataFormatError, match="no scenes found"):
        packed.pack_scenes(tmp_path / "empty", tmp_path / "again", progress=False)
    again = packed.pack_scenes(out, tmp_path / "again", progress=False)  # a packed folder re-packs
    assert sorted(p.name for p in again.written) == sorted(p.name for p in res.written) and not again.skipped
    # A source inside --out would be swept away as stale by --overwrite: refused, and kept.
    inner = out / "one_2.pihscene"
    with pytest.raises(DataFormatError, match="lies inside --out"):
        packed.pack_scenes(inner, out, overwrite=True, progress=False)
    assert inner.is_file()


def test_pack_errors_are_one_line_with_exit_code_2(small_tree, tmp_path):
    import subprocess
    import sys

    root, a, _b, _bad = small_tree
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x.txt").write_text("x")
    for args in (("--data", str(a), "--out", str(tmp_path / "full")), ("--data", str(root / "bad"), "--out", "o")):
        r = subprocess.run(
            [sys.executable, "-m", "pih.cli", "pack", *args], capture_output=True, text=True, timeout=300, cwd=tmp_path
        )
        lines = [x for x in r.stderr.strip().splitlines() if not x.startswith(("pih: warning", "skipped", "  "))]
        assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("pih: error: "), r.stderr


def test_pack_help_says_what_it_is_for():
    r = invoke("pack", "--help")
    assert r.exit_code == 0
    text = " ".join(r.output.split())
    assert "fast re-readable copy" in text and "source of truth" in text and "--overwrite" in text
