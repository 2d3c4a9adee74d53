"""Argoverse 1 forecasting reader (pih/data/av1.py).

No real Argoverse 1 sample is reachable here: every file is written by these tests from the
documented schema (argoverse-api: forecasting CSV columns; ``vector_map_loader.py`` XML).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from pih.data import av1, detect_format, find_scenes, read_scene
from pih.errors import DataFormatError, DataRepairWarning
from tests.helpers import assert_same_model_inputs

AV_ID = "00000000-0000-0000-0000-000000000000"
AGENT_ID = "00000000-0000-0000-0000-000000012345"
PARKED_ID = "00000000-0000-0000-0000-000000000777"
LATE_ID = "00000000-0000-0000-0000-000000000888"
T0 = 315968387.0
HEADER = "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME"


# ------------------------------------------------------------------------------ file writers


def _arc(n: int = 9) -> list[tuple[float, float]]:
    """Lane 2: a left turn, quarter circle of radius 20 about (30, 20), from (30, 0) to (50, 20)."""
    th = np.linspace(-math.pi / 2, 0.0, n)
    return [(30 + 20 * math.cos(a), 20 + 20 * math.sin(a)) for a in th]


LANES: dict[int, dict] = {
    1: {"pts": [(float(x), 0.0) for x in range(0, 31, 5)], "succ": [2], "l": 4, "r": None},
    2: {"pts": _arc(), "pred": [1], "succ": [3], "inter": True, "turn": "LEFT", "control": True},
    3: {"pts": [(50.0, float(y)) for y in range(20, 81, 10)], "pred": [2]},
    4: {"pts": [(float(x), 3.5) for x in range(0, 31, 10)], "r": 1},
    5: {"pts": [(1000.0, 1000.0), (1030.0, 1000.0)]},  # far away: cropped
}


def write_map(
    folder: Path,
    lanes: dict[int, dict] = LANES,
    city: str = "PIT",
    map_id: int = 10314,
    root: str = "ArgoverseVectorMap",
    prefix: str = "",
) -> Path:
    """A vector map in the layout of argoverse-api's vector_map_loader.py."""
    folder.mkdir(parents=True, exist_ok=True)
    nodes, ways, nid = [], [], 0
    for lid, lane in lanes.items():
        refs = []
        for x, y in lane["pts"]:
            nodes.append(f'  <node id="{nid}" x="{x!r}" y="{y!r}" />')
            refs.append(nid)
            nid += 1
        body = [
            f'    <tag k="has_traffic_control" v="{lane.get("control", False)}" />',
            f'    <tag k="turn_direction" v="{lane.get("turn", "NONE")}" />',
            f'    <tag k="is_intersection" v="{lane.get("inter", False)}" />',
            f'    <tag k="l_neighbor_id" v="{lane.get("l")}" />',
            f'    <tag k="r_neighbor_id" v="{lane.get("r")}" />',
        ]
        body += [f'    <nd ref="{r}" />' for r in refs]
        body += [f'    <tag k="predecessor" v="{p}" />' for p in lane.get("pred", [])]
        body += [f'    <tag k="successor" v="{s}" />' for s in lane.get("succ", [])]
        ways.append(f'  <way lane_id="{lid}">\n' + "\n".join(body) + "\n  </way>")
    text = prefix + f"<{root}>\n" + "\n".join(nodes + ways) + f"\n</{root}>\n"
    path = folder / f"pruned_argoverse_{city}_{map_id}_vector_map.xml"
    path.write_text(text)
    return path


def _route(s: float) -> tuple[float, float]:
    """The point at arc length ``s`` along lanes 1 -> 2 -> 3."""
    if s <= 30:
        return s, 0.0
    s -= 30
    if s <= 10 * math.pi:
        a = -math.pi / 2 + s / 20
        return 30 + 20 * math.cos(a), 20 + 20 * math.sin(a)
    return 50.0, 20 + (s - 10 * math.pi)


def tracks(num_steps: int = 50) -> dict[str, tuple[str, dict[int, tuple[float, float]]]]:
    """track id -> (OBJECT_TYPE, {step: (x, y)})."""
    return {
        AV_ID: ("AV", {t: (0.8 * t, 3.5) for t in range(num_steps)}),
        AGENT_ID: ("AGENT", {t: _route(1.0 * t) for t in range(num_steps)}),  # 10 m/s, turns left
        PARKED_ID: ("OTHERS", {t: (10.0, -6.0) for t in range(num_steps)}),
        LATE_ID: ("OTHERS", {t: (50.0, 30 + 0.5 * t) for t in range(5, min(31, num_steps))}),
    }


def csv_rows(tr: dict, city: str = "PIT") -> list[str]:
    steps = sorted({t for _, st in tr.values() for t in st})
    rows = []
    for t in steps:  # grouped by timestamp, as the Argoverse 1 files
        for tid, (otype, st) in tr.items():
            if t in st:
                x, y = st[t]
                rows.append(f"{T0 + 0.1 * t:.6f},{tid},{otype},{x!r},{y!r},{city}")
    return rows


def write_csv(path: Path, tr: dict | None = None, rows: list[str] | None = None, header: str = HEADER) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = csv_rows(tracks() if tr is None else tr) if rows is None else rows
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    return path


@pytest.fixture()
def dataset(tmp_path, monkeypatch):
    """(csv, map folder) with PIH_AV1_MAP_DIR pointing at the maps."""
    maps = tmp_path / "map_files"
    write_map(maps)
    write_map(maps, {7: {"pts": [(0.0, 0.0), (10.0, 0.0)]}}, city="MIA", map_id=10316)
    csv = write_csv(tmp_path / "forecasting" / "train" / "data" / "2645.csv")
    monkeypatch.setattr(av1, "map_dir", None)
    monkeypatch.setenv(av1.MAP_DIR_ENV, str(maps))
    return csv, maps


def read_strict(path):
    """Read with every DataRepairWarning an error (a clean file warns about nothing)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataRepairWarning)
        return read_scene(path)


# ------------------------------------------------------------------------------------ reading


def test_sequence_reads_through_the_registry(dataset):
    csv, maps = dataset
    root = csv.parents[2]
    (root / "notes.csv").write_text("a,b\n1,2\n")  # a CSV of another kind is not a sequence
    assert detect_format(csv) == "av1" and detect_format(csv.parent) == "av1"
    assert find_scenes(root) == [csv] and find_scenes(csv) == [csv]
    s = read_strict(csv)
    assert s.extras["format"] == "av1" and s.extras["city_name"] == "PIT" and s.city == "pittsburgh"
    assert s.extras["map"] == "pruned_argoverse_PIT_10314_vector_map.xml" and s.extras["av_id"] == AV_ID
    assert s.scenario_id == "2645" and s.num_timesteps == 50 and s.num_observed == 20 and s.current_step == 19
    assert s.focal_track_id == AGENT_ID
    ag = s.agents
    cat = dict(zip(ag.track_id.tolist(), ag.object_category.tolist()))
    assert cat == {AGENT_ID: 3, AV_ID: 2, PARKED_ID: 2, LATE_ID: 1}
    assert set(ag.object_type.tolist()) == {"vehicle"}
    assert np.allclose(np.diff(s.timestamps_ns), 1e8, atol=2e3)
    for tid, (_, st) in tracks().items():  # positions round-trip, validity as written
        i = ag.index_of(tid)
        assert ag.valid[i].sum() == len(st)
        for t, xy in st.items():
            assert ag.valid[i, t] and np.allclose(ag.position_m[i, t], xy, atol=1e-9)
    # Lanes: the far lane 5 is cropped; topology and attributes as written.
    ln = s.lanes
    assert sorted(ln.lane_id.tolist()) == [1, 2, 3, 4]
    idx = ln.index_by_id
    succ = {int(ln.lane_id[i]): ln.successors[i][ln.successors_valid[i]].tolist() for i in range(ln.num_lanes)}
    assert succ == {1: [2], 2: [3], 3: [], 4: []}
    assert ln.predecessors[idx[3]][ln.predecessors_valid[idx[3]]].tolist() == [2]
    assert ln.left_neighbor_id[idx[1]] == 4 and ln.right_neighbor_id[idx[4]] == 1 and ln.right_neighbor_id[idx[1]] == -1
    assert ln.is_intersection.tolist() == [i == idx[2] for i in range(ln.num_lanes)]
    assert s.extras["lane_turn_direction"] == {2: "LEFT"} and s.extras["lane_traffic_control"] == [2]
    # LaneGraph's centreline lies on the map's (boundaries at +- 1.75 m).
    assert np.allclose(ln.centerline_m[idx[1], :, 1], 0.0, atol=1e-9)
    assert np.allclose(ln.centerline_m[idx[3], :, 0], 50.0, atol=1e-9)
    r = np.linalg.norm(ln.centerline_m[idx[2]] - (30.0, 20.0), axis=-1)
    assert np.allclose(r, 20.0, atol=0.15)
    lb = ln.left_boundary_m[idx[1]][ln.left_boundary_valid[idx[1]]]
    assert np.allclose(lb[:, 1], 1.75)


def test_velocities_and_headings_come_from_past_positions(dataset):
    csv, _ = dataset
    s = read_strict(csv)
    ag = s.agents
    f = s.focal_index
    assert np.allclose(ag.velocity_mps[f, 0], 0.0)  # no previous step: 0, not a later sample
    assert np.allclose(ag.velocity_mps[f, 19], (10.0, 0.0), atol=1e-6)
    assert np.allclose(ag.heading_rad[f, :20], 0.0, atol=1e-9)
    # On the turn the heading is the direction of the last step's displacement.
    d = ag.position_m[f, 45] - ag.position_m[f, 44]
    assert ag.heading_rad[f, 45] == pytest.approx(math.atan2(d[1], d[0]))
    assert 0.3 < ag.heading_rad[f, 49] < math.pi / 2
    # The parked car never moves: heading 0. The AV's first step takes the direction of its first
    # movement (steps 0 and 1 are 0.8 m apart: inside the observed part).
    assert np.allclose(ag.heading_rad[ag.index_of(PARKED_ID)], 0.0)
    assert ag.heading_rad[ag.index_of(AV_ID), 0] == pytest.approx(0.0)
    late = ag.index_of(LATE_ID)
    assert ag.heading_rad[late, 5] == pytest.approx(math.pi / 2)  # first movement at step 6 <= 19


def test_past_headings_never_read_past_the_current_step():
    pos = np.zeros((2, 6, 2))
    valid = np.ones((2, 6), dtype=bool)
    pos[0, 4:] = [[0.0, 1.0], [0.0, 2.0]]  # track 0 first moves (north) at step 4, after step 2
    pos[1] = np.stack([np.arange(6) * 0.05, np.zeros(6)], -1)  # 5 cm a step: moves > 0.2 m over 5 steps
    h = av1.past_headings(pos, valid, current_step=2)
    assert np.allclose(h[0, :3], 0.0)  # observed steps do not borrow the later movement
    assert np.allclose(h[0, 3:], math.pi / 2)  # future steps may
    assert np.allclose(h[1, 5], 0.0) and np.isfinite(h).all()
    pos[1, :, 1] = np.arange(6) * 0.05  # now north-east, 7 cm a step
    h = av1.past_headings(pos, valid, current_step=2)
    assert h[1, 4] == pytest.approx(math.pi / 4)  # 3 steps back is the first lag over 0.2 m
    assert np.allclose(h[1, :3], 0.0)  # the first lag over 0.2 m ends at step 3, after step 2


def _assert_same_inputs(a, b):
    from pih.features import scene_features

    assert_same_model_inputs(a, b)
    fa, fb = scene_features(a), scene_features(b)
    assert not np.allclose(fa.future_xy, fb.future_xy), "the perturbation did not reach the future"


def test_future_perturbation_changes_no_model_input(dataset, tmp_path):
    csv, _ = dataset
    base = read_strict(csv)
    moved_tracks = {
        tid: (ot, {t: ((x + 5.0, y) if t >= 20 else (x, y)) for t, (x, y) in st.items()})
        for tid, (ot, st) in tracks().items()
    }
    moved = read_strict(write_csv(tmp_path / "moved" / "2645.csv", moved_tracks))
    assert moved.current_step == base.current_step == 19
    _assert_same_inputs(base, moved)


def test_road_following_candidates_follow_the_successor_lanes(dataset):
    from pih.features import scene_features
    from pih.geometry import Frame2D

    csv, _ = dataset
    s = read_strict(csv)
    f = scene_features(s)
    assert f.road_paths_valid.any() and not f.road_fallback
    assert f.road_path_lane_ids[0][:3].tolist() == [1, 2, 3]
    end = Frame2D(f.origin_m, f.yaw_rad).world_from_agent(f.road_paths[0, -1].astype(np.float64))
    # 60 m from (19, 0): 11 m of lane 1, the 31.4 m turn, then 17.6 m up lane 3 -> (50, 37.6).
    assert abs(end[0] - 50.0) < 0.5 and abs(end[1] - 37.6) < 1.0


def test_missing_map_gives_a_scene_without_lanes_and_one_warning(dataset, monkeypatch, tmp_path):
    csv, maps = dataset
    monkeypatch.delenv(av1.MAP_DIR_ENV)
    with pytest.warns(DataRepairWarning, match="no Argoverse 1 map folder") as rec:
        s = read_scene(csv)
    assert len([w for w in rec if issubclass(w.category, DataRepairWarning)]) == 1
    assert s.lanes.num_lanes == 0 and s.extras["map"] is None
    from pih.predictor import Predictor

    pred = Predictor.from_checkpoint(None, "full").predict(s)
    traj = pred.world_trajectories()
    assert traj.shape[-1] == 2 and np.isfinite(traj).all()
    # A map folder without this city's file: the same, one warning naming the file looked for.
    other = tmp_path / "other_maps"
    write_map(other, city="MIA", map_id=10316)
    with pytest.warns(DataRepairWarning, match=r"no map pruned_argoverse_PIT_\*_vector_map.xml") as rec:
        s = av1.read(csv, map_dir=other)
    assert len(rec) == 1 and s.lanes.num_lanes == 0
    # The module setting beats the environment; the argument beats both.
    monkeypatch.setattr(av1, "map_dir", maps)
    assert read_strict(csv).lanes.num_lanes == 4


def test_map_is_parsed_once_per_process(dataset):
    _, maps = dataset
    path = maps / "pruned_argoverse_PIT_10314_vector_map.xml"
    a = av1.read_city_map(path)
    assert av1.read_city_map(path) is a and a.num_lanes == 5
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a newer file is parsed again
    assert av1.read_city_map(path) is not a


def test_short_sequences(dataset, tmp_path):
    from pih.features import scene_features

    csv, _ = dataset
    s = read_strict(write_csv(tmp_path / "test" / "1.csv", tracks(20)))  # the test split: observed only
    assert s.num_timesteps == 20 and s.current_step == 19 and not scene_features(s).has_future
    s = read_strict(write_csv(tmp_path / "test" / "2.csv", tracks(35)))
    assert s.num_timesteps == 35 and not scene_features(s).has_future
    with pytest.raises(DataFormatError, match="19 timestamps, fewer than the 20 observed"):
        read_scene(write_csv(tmp_path / "test" / "3.csv", tracks(19)))


def test_duplicate_rows_keep_the_first_with_a_warning(dataset, tmp_path):
    rows = csv_rows(tracks())
    dup = rows[10].rsplit(",", 3)
    rows.insert(11, f"{dup[0]},999.0,999.0,{dup[3]}")
    with pytest.warns(DataRepairWarning, match="dropped 1 duplicate"):
        s = read_scene(write_csv(tmp_path / "d" / "1.csv", rows=rows))
    assert (np.abs(s.agents.position_m) < 999).all()


def _agent_rows(pred) -> list[str]:
    return [
        r for r in csv_rows(tracks()) if not (",AGENT," in r and pred(int(round((float(r.split(",")[0]) - T0) * 10))))
    ]


BAD_CSVS = {
    "empty": ("", "file is empty"),
    "header only": (HEADER + "\n", "no rows after the header"),
    "truncated": (
        HEADER + "\n" + "\n".join(csv_rows(tracks())) + "\n315968391.9,abc,AGENT,1.0",
        r"has 4 fields, the header 6 \(truncated",
    ),
    "missing column": ("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,CITY_NAME\n1.0,a,AGENT,1.0,PIT\n", r"missing columns \['Y'\]"),
    "non-numeric X": (
        HEADER + "\n" + "\n".join(csv_rows(tracks())).replace("AGENT,0.0,0.0,PIT", "AGENT,abc,0.0,PIT", 1),
        "X is not numeric at line",
    ),
    "NaN Y": (
        HEADER + "\n" + "\n".join(r.replace(",3.5,PIT", ",nan,PIT") for r in csv_rows(tracks())),
        "Y is not finite at line",
    ),
    "inf X": (
        HEADER + "\n" + "\n".join(r.replace("10.0,-6.0", "inf,-6.0") for r in csv_rows(tracks())),
        "X is not finite",
    ),
    "no AGENT": (HEADER + "\n" + "\n".join(r for r in csv_rows(tracks()) if ",AGENT," not in r), "no AGENT row"),
    "one observed step": (
        HEADER + "\n" + "\n".join(_agent_rows(lambda t: t < 19)),
        r"has 1 observed step\(s\), needs at least 2",
    ),
    "absent at step 19": (HEADER + "\n" + "\n".join(_agent_rows(lambda t: t == 19)), "absent at the current step 19"),
    "unknown type": (
        HEADER + "\n" + "\n".join(csv_rows(tracks())).replace(",OTHERS,", ",CAR,", 1),
        r"unknown OBJECT_TYPE \['CAR'\]",
    ),
    "two cities": (
        HEADER + "\n" + "\n".join(csv_rows(tracks())) + "\n" + f"{T0:.6f},x,OTHERS,1.0,1.0,MIA",
        "CITY_NAME is not constant",
    ),
    "too long": (HEADER + "\n" + "\n".join(csv_rows(tracks(51))), "51 timestamps, more than the 50"),
}


@pytest.mark.parametrize("case", list(BAD_CSVS))
def test_bad_csvs_are_one_line_errors(dataset, tmp_path, case):
    text, pattern = BAD_CSVS[case]
    path = tmp_path / "bad" / "1.csv"
    path.parent.mkdir()
    path.write_text(text)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DataRepairWarning)
        with pytest.raises(DataFormatError, match=pattern) as e:
            av1.read(path)
    assert "\n" not in str(e.value) and str(e.value).startswith(str(path) + ": ")


def test_bad_maps(dataset, tmp_path):
    csv, _ = dataset

    def attempt(maps: Path):
        with pytest.raises(DataFormatError) as e:
            av1.read(csv, map_dir=maps)
        assert "\n" not in str(e.value)
        return str(e.value)

    m = tmp_path / "m1"
    m.mkdir()
    (m / "pruned_argoverse_PIT_10314_vector_map.xml").write_text("<ArgoverseVectorMap><node id=")
    assert "not well-formed XML" in attempt(m)
    write_map(tmp_path / "m2", {}, root="osm")
    assert "not an Argoverse vector map (root <osm>" in attempt(tmp_path / "m2")
    bomb = '<?xml version="1.0"?>\n<!DOCTYPE m [<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;&a;">]>\n'
    write_map(tmp_path / "m3", prefix=bomb)
    assert "refused" in attempt(tmp_path / "m3")
    with pytest.MonkeyPatch.context() as mp:  # without defusedxml: ElementTree, DTDs refused first
        mp.setitem(sys.modules, "defusedxml", None)
        mp.setitem(sys.modules, "defusedxml.ElementTree", None)
        write_map(tmp_path / "m3b", prefix=bomb)
        assert "XML declares a DTD or entities (refused)" in attempt(tmp_path / "m3b")
        write_map(tmp_path / "m3c")  # a clean map still parses
        assert av1.read(csv, map_dir=tmp_path / "m3c").lanes.num_lanes == 4
    p = write_map(tmp_path / "m4")
    p.write_text(p.read_text().replace('<nd ref="0" />', '<nd ref="4242" />'))
    assert "lane 1 references node 4242, absent from the map" in attempt(tmp_path / "m4")
    p = write_map(tmp_path / "m5")
    p.write_text(p.read_text().replace('x="0.0" y="0.0"', 'x="nan" y="0.0"', 1))
    assert "non-finite coordinates" in attempt(tmp_path / "m5")


def test_dangling_lane_references_are_dropped_with_a_warning(dataset, tmp_path):
    csv, _ = dataset
    lanes = {k: dict(v) for k, v in LANES.items()}
    lanes[3] = {**lanes[3], "succ": [99], "l": 98}
    lanes[1] = {**lanes[1], "pred": ["None"]}  # "None" is no reference
    write_map(tmp_path / "m", lanes)
    with pytest.warns(DataRepairWarning, match="dropped 2 lane references to lanes absent from the map"):
        s = av1.read(csv, map_dir=tmp_path / "m")
    idx = s.lanes.index_by_id
    assert not s.lanes.successors_valid[idx[3]].any() and s.lanes.left_neighbor_id[idx[3]] == -1


def test_registry_lists_av1():
    from pih.data.formats import format_names

    assert "av1" in format_names()


def test_scenes_info_json_shows_av1(dataset):
    csv, maps = dataset
    env = {**os.environ, av1.MAP_DIR_ENV: str(maps)}
    r = subprocess.run(
        [sys.executable, "-m", "pih.cli", "scenes", "info", "--json", str(csv)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert r.returncode == 0, r.stderr
    row = json.loads(r.stdout.strip().splitlines()[0])
    assert row["format"] == "av1" and row["focal_id"] == AGENT_ID and row["num_lanes"] == 4
    assert row["num_timesteps"] == 50 and row["num_observed"] == 20 and row["city"] == "pittsburgh"
