"""The reader registry: find_scenes / read_scene / detect_format over a mixed tree of formats."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys

import pytest

from pih.data import detect_format, find_scenes, read_scene
from pih.data.av2 import write_scenario
from pih.data.formats import FORMATS
from pih.errors import DataFormatError
from tests.data.test_scenarionet import synthetic
from tests.helpers import straight_scene


@pytest.fixture()
def mixed_tree(tmp_path):
    root = tmp_path / "data"
    av2_dir = write_scenario(straight_scene(), root / "av2")
    sn = root / "sn" / "deeper"
    sn.mkdir(parents=True)
    pkl = sn / "sd_test_1.pkl"
    pkl.write_bytes(pickle.dumps(synthetic(), protocol=4))
    for name in ("dataset_summary.pkl", "dataset_mapping.pkl"):
        (root / "sn" / name).write_bytes(pickle.dumps({"sd_test_1.pkl": {}}))
    (root / "notes.txt").write_text("not a scene")
    return root, av2_dir, pkl


def test_registry_lists_formats():
    assert [f.name for f in FORMATS] == ["av2", "scenarionet", "av1", "packed"]


def test_find_scenes_in_a_mixed_tree(mixed_tree):
    root, av2_dir, pkl = mixed_tree
    assert find_scenes(root) == sorted([av2_dir, pkl])
    assert find_scenes(av2_dir) == [av2_dir]
    assert find_scenes(pkl) == [pkl]
    assert find_scenes(root / "notes.txt") == []
    assert detect_format(av2_dir) == "av2" and detect_format(pkl) == "scenarionet"
    assert detect_format(pkl.parent) == "scenarionet"  # a folder holding ScenarioNet files
    with pytest.raises(DataFormatError, match="no such file"):
        find_scenes(root / "missing")
    with pytest.raises(DataFormatError, match="not a scene of any known format"):
        detect_format(root / "notes.txt")


def test_read_scene_names_the_format(mixed_tree):
    root, av2_dir, pkl = mixed_tree
    a, b = read_scene(av2_dir), read_scene(pkl)
    assert a.extras["format"] == "av2" and a.scenario_id == "straight"
    assert b.extras["format"] == "scenarionet" and b.focal_track_id == "11"
    with pytest.raises(DataFormatError, match="not a scene of any known format"):
        read_scene(root / "notes.txt")
    with pytest.raises(DataFormatError, match="read one file"):
        read_scene(pkl.parent)
    # A folder of no known format: the AV2 reader says what it lacks (historical message).
    (root / "empty").mkdir()
    with pytest.raises(DataFormatError, match=r"no scenario_\*\.parquet"):
        read_scene(root / "empty")


def test_scenes_info_json_reports_the_format(mixed_tree):
    root, av2_dir, pkl = mixed_tree
    r = subprocess.run(
        [sys.executable, "-m", "pih.cli", "scenes", "info", str(root), "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    rows = [json.loads(x) for x in r.stdout.strip().splitlines()]
    assert {(row["path"], row["format"]) for row in rows} == {(str(av2_dir), "av2"), (str(pkl), "scenarionet")}


def test_one_walk_finds_what_each_formats_own_search_finds(mixed_tree, tmp_path):
    """find_scenes walks the tree once for every format: the same scenes, in the same order, as
    the union of each format's own ``find`` (rglob), including names that sort differently as
    strings and as paths, and a symlinked folder (listed by neither: rglob does not enter it)."""
    root, av2_dir, pkl = mixed_tree
    dash = write_scenario(straight_scene().replace(scenario_id="x1"), root / "a-b")
    slash = write_scenario(straight_scene().replace(scenario_id="x2"), root / "a")
    outside = write_scenario(straight_scene().replace(scenario_id="x3"), tmp_path / "elsewhere")
    (root / "linked").symlink_to(outside, target_is_directory=True)
    by_format = sorted({p for f in FORMATS for p in f.find(root)})
    got = find_scenes(root)
    assert got == by_format and len(got) == 4
    assert got.index(slash) < got.index(dash)  # path order ("a" < "a-b"), not string order ("/" > "-")


def test_walk_files_lists_what_os_walk_lists(tmp_path):
    """The listing of a tree, in one thread or split among threads at any point: the files
    os.walk gives, with symlinked folders listed but not entered, broken and file symlinks
    listed as files."""
    import os

    from pih.data.formats import walk_files

    root = tmp_path / "tree"
    for i in range(77):
        d = root / f"group_{i % 3}" / f"scene_{i:03d}"
        d.mkdir(parents=True)
        (d / "scenario.parquet").write_text("x")
        if i % 7 == 0:
            (d / "deeper").mkdir()
            (d / "deeper" / "map.json").write_text("{}")
    (root / "top.txt").write_text("top")
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "hidden.parquet").write_text("x")
    os.symlink(outside, root / "group_0" / "linked_dir")  # listed, not entered
    os.symlink(root / "top.txt", root / "group_1" / "file_link")  # a file
    os.symlink(tmp_path / "nowhere", root / "group_2" / "broken_link")  # a (broken) file
    want = sorted(os.path.join(dp, f) for dp, _, fs in os.walk(root) for f in fs)
    assert sorted(walk_files(root)) == want  # cached folders: read in this thread
    for threads in (1, 2, 4, 16):
        for probe in (1, 2, 5, 40):  # slow_dir_s 0: every listing counts as slow, split after `probe` folders
            got = walk_files(root, threads=threads, probe_dirs=probe, slow_dir_s=0.0)
            assert sorted(got) == want, (threads, probe)
    assert not any("hidden.parquet" in p for p in want) and any(p.endswith("broken_link") for p in want)
    assert walk_files(tmp_path / "missing") == []
