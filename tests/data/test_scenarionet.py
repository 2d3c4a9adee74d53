"""ScenarioNet reader: the real nuScenes / Waymo files, windows, no peeking, the safe unpickler,
every bad input of issue 9 (synthetic pickles written into tmp_path), and the CLI conversion."""

from __future__ import annotations

import copy
import json
import pickle
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from pih.data import find_scenes, read_scene
from pih.data.av2 import WindowConfig
from pih.data.scenarionet import (
    SafeUnpickler,
    crosswalk_edges,
    read_scenarionet,
    rebuild_successors,
    safe_load,
    scenarionet_windows,
)
from pih.data.windows import safe_id, window_starts
from pih.errors import DataFormatError, DataRepairWarning
from pih.features import scene_features
from tests.conftest import ROOT
from tests.helpers import assert_same_model_inputs

SN = ROOT.parent / "shared" / "data" / "scenarionet"
BOSTON = sorted((SN / "nuscenes-boston").glob("*.pkl")) if (SN / "nuscenes-boston").is_dir() else []
MINI = sorted((SN / "nuscenes-mini").glob("*.pkl")) if (SN / "nuscenes-mini").is_dir() else []
WAYMO = sorted((SN / "waymo").glob("*.pkl")) if (SN / "waymo").is_dir() else []
WAYMO_OLD = SN / "waymo" / "sd_waymo_training_20s_6f85f27e0243fc10.pkl"
SINGAPORE = SN / "nuscenes-mini" / "sd_nuscenes_v1.0-mini_scene-0061.pkl"
real = pytest.mark.skipif(
    not (BOSTON and MINI and WAYMO), reason="ScenarioNet samples not found at ../shared/data/scenarionet"
)
PIH = [sys.executable, "-m", "pih.cli"]


def quiet(fn, *args):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn(*args)


# ------------------------------------------------------------------- synthetic ScenarioNet dicts


def synthetic(steps: int = 60, n_cars: int = 3, dataset: str = "waymo") -> dict:
    """A plain dict + numpy ScenarioNet scenario: cars driving east on two chained lanes."""
    t = np.arange(steps) * 0.1
    tracks = {}
    for i in range(n_cars):
        pos = np.zeros((steps, 3))
        pos[:, 0] = -30.0 + 10.0 * i + 8.0 * t
        pos[:, 1] = 0.0
        tracks[str(10 + i)] = {
            "type": "VEHICLE",
            "state": {
                "position": pos,
                "heading": np.zeros(steps),
                "velocity": np.full((steps, 2), 99.0),
                "valid": np.ones(steps),
                "length": np.full((steps, 1), 4.5),
                "width": np.full((steps, 1), 2.0),
            },
            "metadata": {},
        }
    xs = np.linspace(-60, 20, 17)
    xs2 = np.linspace(20, 100, 17)
    features = {
        "100": {
            "type": "LANE_SURFACE_STREET",
            "polyline": np.stack([xs, np.zeros(17)], -1),
            "entry_lanes": [],
            "exit_lanes": ["101"],
            "left_neighbor": [],
            "right_neighbor": [],
        },
        "101": {
            "type": "LANE_SURFACE_STREET",
            "polyline": np.stack([xs2, np.zeros(17)], -1),
            "entry_lanes": ["100"],
            "exit_lanes": [],
            "left_neighbor": [],
            "right_neighbor": [],
        },
        "cw": {"type": "CROSSWALK", "polygon": np.array([[0, -5], [3, -5], [3, 5], [0, 5], [0, -5]], float)},
    }
    return {
        "id": "synthetic_1",
        "version": "test",
        "length": steps,
        "metadata": {
            "dataset": dataset,
            "map": "testville",
            "ts": t,
            "sample_rate": 0.1,
            "sdc_id": "10",
            "tracks_to_predict": {"11": {"track_id": "11", "object_type": "VEHICLE"}},
        },
        "tracks": tracks,
        "map_features": features,
        "dynamic_map_states": {},
    }


def dump(data: object, path: Path) -> Path:
    path.write_bytes(pickle.dumps(data, protocol=4))
    return path


def test_synthetic_scenario_reads(tmp_path):
    s = read_scene(dump(synthetic(), tmp_path / "sd_test.pkl"))
    assert s.extras["format"] == "scenarionet" and s.extras["dataset"] == "waymo" and s.city == "testville"
    assert s.focal_track_id == "11" and s.current_step == 19
    assert s.extras["tracks_to_predict"] == ["11"] and s.extras["sdc_id"] == "10"
    assert s.extras["lane_ids"] == {100: "100", 101: "101"}
    assert s.lanes.lane_id.tolist() == [100, 101]
    assert s.lanes.successors[0][s.lanes.successors_valid[0]].tolist() == [101]
    # Velocity from positions (8 m/s east), not from the file's 99 m/s; step 0 has no past sample.
    np.testing.assert_allclose(s.agents.velocity_mps[:, 1:], np.broadcast_to([8.0, 0.0], (3, 59, 2)), atol=1e-9)
    assert np.all(s.agents.velocity_mps[:, 0] == 0)
    np.testing.assert_allclose(s.agents.size_m, np.tile([4.5, 2.0], (3, 1)))
    # Boundaries are the centreline +- 1.75 m: LaneGraph's centreline is the file's.
    np.testing.assert_allclose(s.lanes.centerline_m[0, :, 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(s.lanes.left_boundary_m[0, :17, 1], 1.75)
    assert len(s.areas.crosswalk_id) == 1


def test_backward_velocity_reads_no_later_sample():
    from pih.data.kinematics import backward_velocity

    rng = np.random.default_rng(0)
    pos = rng.normal(size=(3, 12, 2))
    valid = np.ones((3, 12), bool)
    valid[1, :4] = False
    ts = np.arange(12) * 100_000_000
    v = backward_velocity(pos, valid, ts)
    for t in range(12):
        moved = pos.copy()
        moved[:, t + 1 :] += 5.0
        np.testing.assert_array_equal(backward_velocity(moved, valid, ts)[:, : t + 1], v[:, : t + 1])


def test_rebuild_successors_links_end_to_start_with_agreeing_heading():
    east = np.stack([np.linspace(0, 10, 20), np.zeros(20)], -1)
    after = east + [10.5, 0.0]  # starts 0.5 m after east's end, same heading
    against = east[::-1] + [0.3, 0.0]  # starts near east's end but drives back west
    turn = np.stack([np.full(20, 10.4), np.linspace(0, 10, 20)], -1)  # starts there, heads north (90 deg)
    far = east + [14.0, 0.0]
    rows = rebuild_successors(np.stack([east, after, against, turn, far]))
    assert rows[0] == [1]  # not 'against' (opposite heading), not 'turn' (90 deg), not 'far' (4 m)
    assert rows[1] == [] and rows[2] == [] and rows[3] == []


def test_crosswalk_edges_are_the_long_sides():
    e1, e2 = crosswalk_edges(np.array([[0, 0], [10, 0], [10, 3], [0, 3], [0, 0]], float))
    lengths = [np.linalg.norm(e[1, :2] - e[0, :2]) for e in (e1, e2)]
    np.testing.assert_allclose(lengths, [10, 10], atol=1e-6)
    assert abs(abs(e1[0, 1] - e2[0, 1]) - 3.0) < 1e-6


# ------------------------------------------------------------------------- the safe unpickler


class _Evil:
    def __init__(self, cmd: str) -> None:
        self.cmd = cmd

    def __reduce__(self):
        import os

        return (os.system, (self.cmd,))


def test_safe_unpickler_refuses_os_system_and_runs_nothing(tmp_path):
    marker = tmp_path / "ran"
    data = synthetic()
    data["metadata"]["evil"] = _Evil(f"touch {marker}")
    path = dump(data, tmp_path / "evil.pkl")
    with pytest.raises(DataFormatError, match=r"refusing to unpickle class (posix|nt|os)\.system"):
        read_scenarionet(path)
    assert not marker.exists()


def test_safe_unpickler_refuses_converter_classes_and_builtins_eval(tmp_path):
    # A pickle naming __main__.AgentType (old converters), written by hand: no such class here.
    p = tmp_path / "agent_type.pkl"
    p.write_bytes(b"\x80\x02}q\x00X\x04\x00\x00\x00typeq\x01c__main__\nAgentType\n)\x81sb.")
    with pytest.raises(DataFormatError, match=r"refusing to unpickle class __main__\.AgentType"):
        safe_load(p)
    for module, name in (
        ("builtins", "eval"),
        ("builtins", "exec"),
        ("builtins", "getattr"),
        ("builtins", "__import__"),
        ("numpy", "load"),
        ("subprocess", "Popen"),
    ):
        with pytest.raises(DataFormatError, match="refusing to unpickle"):
            SafeUnpickler(__import__("io").BytesIO(b""), "x").find_class(module, name)
    # What real files use is allowed.
    import collections

    ok = {
        "a": np.arange(3, dtype=np.float32),
        "b": np.float64(2.5),
        "c": collections.defaultdict(list),
        "d": collections.OrderedDict(x=1),
        "e": (1, {2}, frozenset([3])),
        "f": np.array(["u"]),
        "g": True,
    }
    for proto in (2, 4, 5):
        back = (
            safe_load(dump(ok, tmp_path / f"ok{proto}.pkl"))
            if proto == 4
            else SafeUnpickler(__import__("io").BytesIO(pickle.dumps(ok, protocol=proto)), "x").load()
        )
        assert back["b"] == 2.5 and back["a"].dtype == np.float32 and back["d"]["x"] == 1


def test_truncated_and_empty_files_are_one_line_errors(tmp_path):
    empty = tmp_path / "empty.pkl"
    empty.write_bytes(b"")
    full = pickle.dumps(synthetic(), protocol=4)
    trunc = tmp_path / "trunc.pkl"
    trunc.write_bytes(full[: len(full) // 2])
    garbage = tmp_path / "garbage.pkl"
    garbage.write_bytes(b"not a pickle at all")
    for p, pattern in (
        (empty, "empty"),
        (trunc, "truncated|not a readable pickle"),
        (garbage, "not a readable pickle"),
        (tmp_path / "missing.pkl", "missing"),
    ):
        with pytest.raises(DataFormatError, match=pattern) as ex:
            read_scenarionet(p)
        assert "\n" not in str(ex.value) and str(ex.value).startswith(str(p))


# --------------------------------------------------------------------------------- bad inputs


def _bad(tmp_path, mutate) -> Path:
    data = synthetic()
    mutate(data)
    return dump(data, tmp_path / "bad.pkl")


@pytest.mark.parametrize(
    "mutate, pattern",
    [
        (lambda d: d.pop("tracks"), "missing key 'tracks'"),
        (lambda d: d.update(tracks={}), "no tracks"),
        (lambda d: d["tracks"]["10"]["state"].update(position=np.array([["a", "b"]] * 60)), "not numeric"),
        (lambda d: d["tracks"]["10"]["state"].update(position=np.zeros((59, 3))), "has 59 steps"),
        (lambda d: d["tracks"]["10"].pop("state"), "no state"),
        (lambda d: d["metadata"].update(tracks_to_predict={"nope": {}}, sdc_id="gone"), "no target"),
        (lambda d: d.update(map_features=[1, 2]), "map_features"),
        (lambda d: d.update(length="long"), "not an integer"),
    ],
    ids=[
        "no-tracks-key",
        "empty-tracks",
        "string-positions",
        "wrong-length",
        "no-state",
        "target-absent",
        "map-not-dict",
        "bad-length",
    ],
)
def test_bad_inputs_are_one_line_errors(tmp_path, mutate, pattern):
    with pytest.raises(DataFormatError, match=pattern) as ex:
        quiet(read_scenarionet, _bad(tmp_path, mutate))
    assert "\n" not in str(ex.value)


def test_not_a_dict_is_an_error(tmp_path):
    with pytest.raises(DataFormatError, match="holds a dict"):
        read_scenarionet(dump([1, 2, 3], tmp_path / "list.pkl"))


def test_target_with_one_observed_step_is_an_error(tmp_path):
    def one_step(d):
        for tid in ("10", "11", "12"):
            v = np.zeros(60)
            v[30] = 1
            d["tracks"][tid]["state"]["valid"] = v

    with pytest.raises(DataFormatError, match="fewer than 2 valid steps"):
        read_scenarionet(_bad(tmp_path, one_step))


def test_nan_positions_become_invalid_with_a_warning(tmp_path):
    def nan(d):
        d["tracks"]["12"]["state"]["position"][[3, 40], 0] = np.nan
        d["tracks"]["12"]["state"]["heading"][5] = np.inf

    with pytest.warns(DataRepairWarning, match="marked 3 track steps .* invalid"):
        s = read_scenarionet(_bad(tmp_path, nan))
    row = s.agents.index_of("12")
    assert not s.agents.valid[row, [3, 5, 40]].any() and s.agents.valid[row].sum() == 57
    assert np.isfinite(s.agents.position_m).all()


def test_dangling_lane_references_are_dropped_with_a_warning(tmp_path):
    def dangle(d):
        d["map_features"]["100"]["exit_lanes"] = ["101", "999"]
        d["map_features"]["101"]["left_neighbor"] = [{"feature_id": "888"}]

    with pytest.warns(DataRepairWarning, match="dropped 2 lane references"):
        s = read_scenarionet(_bad(tmp_path, dangle))
    assert s.lanes.successors[0][s.lanes.successors_valid[0]].tolist() == [101]


def test_missing_topology_is_rebuilt_from_geometry(tmp_path):
    def strip(d):
        for f in d["map_features"].values():
            for k in ("entry_lanes", "exit_lanes", "left_neighbor", "right_neighbor"):
                f.pop(k, None)

    s = read_scenarionet(_bad(tmp_path, strip))
    assert s.extras["lanes_rebuilt"]
    assert s.lanes.successors[0][s.lanes.successors_valid[0]].tolist() == [101]
    assert s.lanes.predecessors[1][s.lanes.predecessors_valid[1]].tolist() == [100]


def test_short_clip_gives_a_scene_but_no_window(tmp_path):
    path = dump(synthetic(steps=30), tmp_path / "short.pkl")
    s = read_scenarionet(path)
    assert s.num_observed >= 2 and s.focal_track_id == "11"
    assert scenarionet_windows(path, WindowConfig()) == []


def test_ids_from_data_become_safe_folder_names():
    for evil in ("../../etc/passwd", "/abs/path", "..", "a\x00b", "..hidden", "", "ok-id_1.2"):
        s = safe_id(evil)
        assert s and ".." not in s and "/" not in s and "\\" not in s and not s.startswith(".")
        assert all(c.isalnum() or c in "_.-" for c in s)
    assert safe_id("ok-id_1.2") == "ok-id_1.2"


def test_window_starts_align_current_step_on_keyframes():
    starts = window_starts(200, 50, 10, 20, keyframe_period=5)
    assert starts and all((s + 19) % 5 == 0 for s in starts) and starts[0] == 1
    assert np.all(np.diff(starts) == 10)
    assert window_starts(200, 50, 10, 20) == list(range(0, 151, 10))
    assert window_starts(40, 50, 10, 20) == []


# ------------------------------------------------------------------------------- real files


@real
def test_every_real_file_reads():
    files = find_scenes(SN)
    assert len(files) == len(BOSTON) + len(MINI) + len(WAYMO) == 51
    for f in files:
        s = quiet(read_scene, f)
        assert s.extras["format"] == "scenarionet" and s.lanes.num_lanes > 20, f
        assert s.agents.valid[s.focal_index, : s.num_observed].sum() >= 2
        assert s.extras["dataset"] in ("nuscenes", "waymo")
        # Lanes lie under the agents: the target's current position is within 5 m of a centreline.
        here = s.agents.position_m[s.focal_index, s.current_step]
        d = np.linalg.norm(s.lanes.centerline_m - here, axis=-1).min()
        assert d < 6.0, (f.name, d)


@real
def test_boston_clips_target_their_tracks_to_predict_agent():
    for f in BOSTON:
        s = quiet(read_scenarionet, f)
        assert s.focal_track_id == s.extras["tracks_to_predict"][0], f.name
        assert s.city == "boston-seaport" and not s.extras["drives_on_left"]
        assert s.current_step == 19 and s.num_timesteps >= 66


@real
def test_boston_centrelines_follow_the_file_and_connectors_are_intersections():
    f = BOSTON[0]
    s = quiet(read_scenarionet, f)
    raw = safe_load(f)["map_features"]
    for i in range(0, s.lanes.num_lanes, 7):
        src = np.asarray(raw[s.extras["lane_ids"][int(s.lanes.lane_id[i])]]["polyline"])[:, :2]
        for p in s.lanes.centerline_m[i]:
            assert np.linalg.norm(src - p, axis=-1).min() < 0.6
    types = [raw[s.extras["lane_ids"][int(i)]]["type"] for i in s.lanes.lane_id]
    assert [t == "LANE_SURFACE_UNSTRUCTURE" for t in types] == s.lanes.is_intersection.tolist()


@real
def test_nuscenes_mini_scenes_get_a_rebuilt_lane_graph():
    for f in MINI:
        s = quiet(read_scenarionet, f)
        assert s.extras["lanes_rebuilt"] and s.focal_track_id == "ego"
        has_succ = s.lanes.successors_valid.any(1)
        assert has_succ.mean() > 0.7, (f.name, has_succ.mean())
        idx = s.lanes.index_by_id
        gaps = [
            np.linalg.norm(s.lanes.centerline_m[idx[int(b)], 0] - s.lanes.centerline_m[a, -1])
            for a in range(s.lanes.num_lanes)
            for b in s.lanes.successors[a][s.lanes.successors_valid[a]]
        ]
        assert max(gaps) <= 1.5 and np.median(gaps) < 0.2
    sg = quiet(read_scenarionet, SINGAPORE)
    assert sg.city == "singapore-onenorth" and sg.extras["drives_on_left"]


@real
def test_nuscenes_positions_are_interpolated_between_keyframes_at_step_mod_5():
    """The assumption behind keyframe-aligned windows: kinks (2nd differences) only at step % 5 == 0."""
    data = safe_load(MINI[0])
    kink = np.zeros(5)
    for tid, tr in data["tracks"].items():
        if tid == "ego":
            continue
        p, v = np.asarray(tr["state"]["position"])[:, :2], np.asarray(tr["state"]["valid"]) > 0
        dd = np.linalg.norm(np.diff(p, 2, axis=0), axis=-1) * (v[2:] & v[1:-1] & v[:-2])
        for ph in range(5):
            kink[ph] += dd[(np.arange(len(dd)) + 1) % 5 == ph].sum()
    assert kink[0] > 0.99 * kink.sum()


@real
def test_old_waymo_converter_file_reads():
    s = quiet(read_scenarionet, WAYMO_OLD)
    assert s.extras["dataset"] == "waymo" and s.focal_track_id == s.extras["sdc_id"] == "4624"
    assert np.isfinite(s.agents.size_m).all() and len(s.areas.crosswalk_id) == 7
    assert "BIKE" in s.lanes.lane_type.tolist()


@real
def test_waymo_current_time_index_is_the_current_step():
    for f in WAYMO:
        if f == WAYMO_OLD:
            continue
        s = quiet(read_scenarionet, f)
        assert s.current_step == 10 and s.focal_track_id == s.extras["tracks_to_predict"][0]


@real
@pytest.mark.parametrize(
    "path",
    [BOSTON[0] if BOSTON else None, MINI[-1] if MINI else None, WAYMO[1] if WAYMO else None, WAYMO_OLD],
    ids=["boston", "mini", "waymo", "waymo-old"],
)
def test_windows_pass_the_feature_builder(path):
    windows = quiet(scenarionet_windows, path, WindowConfig())
    assert windows
    nuscenes = "nuscenes" in path.name
    for w in windows[:: max(1, len(windows) // 8)]:
        f = scene_features(w)
        assert f.has_future and w.num_observed == 20 and w.num_timesteps == 50
        assert w.agents.object_type[w.focal_index] in ("vehicle", "bus")
        start = int(w.description.split("steps ")[1].split("..")[0])
        if nuscenes:
            assert (start + 19) % 5 == 0


def _perturbed_copy(src: Path, after_step: int, tmp_path: Path) -> Path:
    data = copy.deepcopy(safe_load(src))
    for tr in data["tracks"].values():
        pos = np.array(tr["state"]["position"], dtype=np.float64)
        pos[after_step + 1 :, :2] += 1.0
        tr["state"]["position"] = pos
    return dump(data, tmp_path / src.name)


def _assert_same_inputs(a, b):
    assert_same_model_inputs(a, b)
    fa, fb = scene_features(a), scene_features(b)
    assert not np.allclose(fa.future_xy, fb.future_xy), "the perturbation did not reach the future"


@real
@pytest.mark.parametrize("path", [BOSTON[0] if BOSTON else None, WAYMO[1] if WAYMO else None], ids=["boston", "waymo"])
def test_future_perturbation_changes_no_model_input(path, tmp_path):
    # The whole-file scene.
    base = quiet(read_scenarionet, path)
    moved = quiet(read_scenarionet, _perturbed_copy(path, base.current_step, tmp_path))
    assert moved.current_step == base.current_step
    _assert_same_inputs(base, moved)
    # A window: perturb every track after its current step (absolute step in the file).
    windows = quiet(scenarionet_windows, path, WindowConfig())
    w = windows[len(windows) // 2]
    start = int(w.description.split("steps ")[1].split("..")[0])
    (tmp_path / "w").mkdir()
    again = quiet(scenarionet_windows, _perturbed_copy(path, start + w.current_step, tmp_path / "w"), WindowConfig())
    twin = [x for x in again if x.scenario_id == w.scenario_id]
    assert len(twin) == 1
    _assert_same_inputs(w, twin[0])


# ------------------------------------------------------------------------------------ the CLI


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(PIH + list(args), capture_output=True, text=True, timeout=300)


@real
def test_convert_scenarionet_round_trip(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    # Two clips cut at the same start sample of scene-0103 for different targets: one log.
    same_start = [f for f in BOSTON if f.stem.endswith("6832e717621341568c759151b5974512")][:2]
    assert len(same_start) == 2
    for f in same_start:
        (src / f.name).symlink_to(f)
    (src / "dataset_summary.pkl").write_bytes(pickle.dumps({}))
    r = run("convert-scenarionet", str(src), "--out", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    n = int(r.stdout.split("wrote ")[1].split()[0])
    assert n > 0 and "from 2 of 2 files" in r.stdout
    assert "skipped" in r.stdout and "duplicate" in r.stdout  # the two clips overlap in time
    dirs = find_scenes(tmp_path / "out")
    assert len(dirs) == n
    for d in dirs[:5]:
        s = quiet(read_scene, d)
        assert s.extras["format"] == "av2" and s.extras["dataset"] == "nuscenes" and s.city == "boston-seaport"
        assert scene_features(s).has_future
        assert d.parent == tmp_path / "out"
    r = run("scenes", "info", str(dirs[0]), "--json")
    assert r.returncode == 0 and json.loads(r.stdout.splitlines()[0])["format"] == "av2"


def test_convert_scenarionet_bad_file_is_one_line_error(tmp_path):
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(b"\x80\x04garbage")
    r = run("convert-scenarionet", str(bad), "--out", str(tmp_path / "out"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    errors = [x for x in r.stderr.splitlines() if x.startswith("pih: error: ")]
    assert len(errors) == 1 and str(bad) in errors[0]
    r = run("convert-scenarionet", str(tmp_path / "nope"), "--out", str(tmp_path / "out"))
    assert r.returncode == 2 and r.stderr.strip().startswith("pih: error: ") and "Traceback" not in r.stderr


def test_convert_scenarionet_counts_short_clips_and_sanitises_ids(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    dump(synthetic(steps=30), src / "short.pkl")
    evil = synthetic(steps=80)
    evil["id"] = "../../escape"
    dump(evil, src / "evil.pkl")
    r = run("convert-scenarionet", str(src), "--out", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    assert "skipped 1: file shorter than 20+30 steps" in r.stdout
    assert not (tmp_path / "escape").exists() and not any(tmp_path.parent.glob("escape*"))
    written = list((tmp_path / "out").iterdir())
    assert written and all(".." not in p.name for p in written)
