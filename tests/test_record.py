"""`pih record`, SceneRecorder and record_prediction_file: files read back with rerun's RrdReader.

Logging runs with rerun's strict mode on, so bad data raises instead of warning.
"""

from __future__ import annotations

import shutil
import threading
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

rr = pytest.importorskip("rerun")

from pih.errors import PiHError  # noqa: E402
from pih.evaluate import ROBUSTNESS_RATES  # noqa: E402
from pih.predictor import Predictor  # noqa: E402
from pih.record import (  # noqa: E402
    SceneRecorder,
    drop_rate_sequence,
    record_prediction_file,
    record_scenes,
    scene_origin,
    scene_root,
)
from pih.scene import drop_map, map_drop_lane_ids  # noqa: E402

from .conftest import SAMPLE_SCENES, read_quiet  # noqa: E402

STAGES = (
    "pih/anchors/road_following",
    "pih/anchors/free_move",
    "pih/lateral/paths",
    "pih/lateral/probabilities",
    "pih/longitudinal/goals",
    "pih/decoder/trajectories",
    "pih/selector/clusters",
    "pih/prediction",
)
SCENE_ENTITIES = (
    "map/lanes",
    "map/drivable_areas",
    "map/crosswalks",
    "map/lane_boundaries",
    "agents/boxes",
    "description",
    "metrics/K6/minFDE",
    "metrics/K1/minADE",
) + STAGES


@pytest.fixture(autouse=True)
def strict_rerun():
    before = rr.strict_mode()
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(before)


def _pydict(batch: pa.RecordBatch) -> dict:
    """``batch.to_pydict()`` with timestamp columns as int64 ns (pyarrow needs pandas for ns datetimes)."""
    cols = [c.cast(pa.int64()) if pa.types.is_timestamp(c.type) else c for c in batch.columns]
    return pa.RecordBatch.from_arrays(cols, names=batch.schema.names).to_pydict()


class Readback:
    """Rows of every entity of a .rrd's recording: [(timelines {name: value}, static, row dict)]."""

    def __init__(self, path: Path) -> None:
        reader = rr.chunk.RrdReader(path)
        self.recordings = reader.recordings()
        self.blueprints = reader.blueprints()
        self.rows: dict[str, list[tuple[dict, bool, dict]]] = defaultdict(list)
        self.timelines: set[str] = set()
        for chunk in reader.stream():
            self.timelines |= set(chunk.timeline_names)
            data = _pydict(chunk.to_record_batch())
            names = chunk.timeline_names
            for i in range(chunk.num_rows):
                times = {t: data[t][i] for t in names if data[t][i] is not None}
                self.rows[chunk.entity_path].append((times, chunk.is_static, {k: v[i] for k, v in data.items()}))
        self.views: list[dict] = []
        for bp in self.blueprints:
            for chunk in reader.stream(store=bp):
                d = _pydict(chunk.to_record_batch())
                if "ViewBlueprint:class_identifier" in d:
                    self.views.append(
                        {
                            "class": d["ViewBlueprint:class_identifier"][-1][0],
                            "origin": d["ViewBlueprint:space_origin"][-1][0],
                        }
                    )
                if "TimePanelBlueprint:timeline" in d:
                    self.time_panel = d["TimePanelBlueprint:timeline"][-1][0]

    def at(self, entity: str, **times: int) -> dict:
        """The last row of ``entity`` logged at exactly ``times``."""
        hits = [r for t, _, r in self.rows["/" + entity] if all(t.get(k) == v for k, v in times.items())]
        assert hits, f"{entity} has no row at {times}"
        return hits[-1]

    def values(self, entity: str, timeline: str) -> set[int]:
        return {t[timeline] for t, _, _ in self.rows["/" + entity] if timeline in t}


def strips(row: dict, component: str = "LineStrips2D:strips") -> list[np.ndarray]:
    return [np.asarray(s, dtype=np.float64) for s in row[component]]


@pytest.fixture(scope="module")
def scene_dirs():
    from pih.data.av2 import find_scenario_dirs

    dirs = find_scenario_dirs(SAMPLE_SCENES)
    if len(dirs) < 2:
        pytest.skip("needs two sample scenes in sample_scenes/")
    return dirs[:2]


@pytest.fixture(scope="module")
def predictor():
    return Predictor.from_checkpoint(None)


@pytest.fixture(scope="module")
def recordings(scene_dirs, tmp_path_factory):
    before = rr.strict_mode()
    rr.set_strict_mode(True)
    try:
        out = tmp_path_factory.mktemp("record")
        plain = record_scenes(scene_dirs, out / "plain.rrd", progress=False)
        sweep = record_scenes(scene_dirs, out / "sweep.rrd", drop_sweep=True, progress=False)
    finally:
        rr.set_strict_mode(before)
    return {"plain": (plain, Readback(plain)), "sweep": (sweep, Readback(sweep))}


def assert_prediction_logged(rb: Readback, root: str, pred, **times: int) -> None:
    """The strips at ``root/pih/prediction`` equal the model's final trajectories (recording frame)."""
    origin = scene_origin(pred.scene)
    valid = pred.output.trajectory_valid[0].numpy().astype(bool)
    expected = pred.world_trajectories()[valid] - origin
    row = rb.at(f"{root}/pih/prediction", **times)
    got = strips(row)
    assert len(got) == len(expected)
    for g, e in zip(got, expected):
        np.testing.assert_allclose(g, e, atol=1e-4, rtol=1e-5)
    scores = pred.output.scores[0].numpy()[valid]
    assert row["LineStrips2D:labels"] == [f"#{k + 1} score {s:.3f}" for k, s in enumerate(scores)]


@pytest.mark.parametrize("kind", ["plain", "sweep"])
def test_record_scenes_layout(recordings, scene_dirs, kind):
    path, rb = recordings[kind]
    assert path.is_file() and path.suffix == ".rrd"
    assert not path.with_name(path.name + ".partial").exists()
    assert len(rb.recordings) == 1, "one recording per run"
    assert "frame" in rb.timelines
    assert ("drop_rate" in rb.timelines) == (kind == "sweep")
    assert rb.blueprints, "the blueprint is in the file"
    assert rb.time_panel == "frame"
    for d in scene_dirs:
        scene = read_quiet(d)
        root = scene_root(scene.scenario_id)
        for ent in SCENE_ENTITIES:
            assert "/" + f"{root}/{ent}" in rb.rows, f"{root}/{ent} is missing"
        hist = [k for k in rb.rows if k.startswith(f"/{root}/agents/") and k.endswith("/history")]
        assert len(hist) >= 2
        assert f"/{root}/agents/{scene.focal_track_id}/future_gt" in rb.rows
        # The map is static; boxes play every frame; the prediction appears at the current frame.
        assert all(static for _, static, _ in rb.rows[f"/{root}/map/lanes"])
        assert rb.values(f"{root}/agents/boxes", "frame") == set(range(scene.num_timesteps))
        # The target's outline, above the prediction: logged every frame, one strip where it is valid.
        assert rb.values(f"{root}/agents/target_outline", "frame") == set(range(scene.num_timesteps))
        t = scene.current_step
        assert len(strips(rb.at(f"{root}/agents/target_outline", frame=t))) == 1
        assert rb.values(f"{root}/pih/prediction", "frame") == {scene.current_step}
        # Blueprint: a 2-D map, metric plots and a text panel for this scene.
        kinds = {(v["class"], v["origin"]) for v in rb.views}
        assert ("2D", root) in kinds and ("TimeSeries", root) in kinds
        assert ("TextDocument", f"{root}/description") in kinds
        text = rb.at(f"{root}/description")["TextDocument:text"][0]
        assert scene.scenario_id in text and "lanes" in text and "ms" in text
        if kind == "sweep":
            want = {drop_rate_sequence(r) for r in ROBUSTNESS_RATES}
            assert rb.values(f"{root}/pih/prediction", "drop_rate") == want
            assert rb.values(f"{root}/metrics/K6/minFDE", "drop_rate") == want
            assert rb.values(f"{root}/map/dropped_lanes", "drop_rate") == want
            assert rb.values(f"{root}/agents/boxes", "drop_rate") == {0}


@pytest.mark.parametrize("kind", ["plain", "sweep"])
def test_logged_trajectories_equal_model_output(recordings, scene_dirs, predictor, kind):
    _, rb = recordings[kind]
    for d in scene_dirs:
        scene = read_quiet(d)
        root = scene_root(scene.scenario_id)
        pred = predictor.predict(scene)
        assert_prediction_logged(rb, root, pred, frame=scene.current_step)
        if kind == "sweep":
            assert_prediction_logged(rb, root, pred, drop_rate=0)
            rate = ROBUSTNESS_RATES[-1]
            fl = predictor.feature_config.future_steps
            dropped = predictor.predict(drop_map(scene, rate, 0, future_len=fl))
            seq = drop_rate_sequence(rate)
            assert_prediction_logged(rb, root, dropped, drop_rate=seq)
            ids = map_drop_lane_ids(scene, rate, 0, future_len=fl)
            labels = rb.at(f"{root}/map/dropped_lanes", drop_rate=seq)["LineStrips2D:labels"] or []
            assert sorted(labels) == sorted(f"dropped lane {int(i)}" for i in ids)
            assert len(ids) > 0


def test_lanes_are_recentred(recordings, scene_dirs):
    _, rb = recordings["plain"]
    scene = read_quiet(scene_dirs[0])
    lanes = strips(rb.at(f"{scene_root(scene.scenario_id)}/map/lanes"))
    expected = scene.lanes.centerline_m - scene_origin(scene)
    np.testing.assert_allclose(np.stack(lanes), expected, atol=1e-4)


def test_scene_recorder_edit_timeline(tmp_path, scene_dirs, predictor):
    scene = read_quiet(scene_dirs[0])
    first = predictor.predict(scene)
    edited = predictor.predict(drop_map(scene, 0.1, 0))
    path = tmp_path / "session.rrd"
    rec = SceneRecorder(path)
    # From a worker thread (the viewer's callbacks) and from the main thread.
    t = threading.Thread(target=rec.log_prediction, args=(first, 0, "initial"), kwargs={"compare": edited})
    t.start()
    t.join()
    rec.log_prediction(edited, 1, "dropped lanes")
    rec.close()
    rec.close()
    rb = Readback(path)
    root = scene_root(scene.scenario_id)
    assert "edit" in rb.timelines and "frame" not in rb.timelines
    assert rb.values(f"{root}/pih/prediction", "edit") == {0, 1}
    assert rb.values(f"{root}/map/lanes", "edit") == {0, 1}
    assert rb.values(f"{root}/compare/pih/prediction", "edit") == {0}
    assert rb.values(f"{root}/compare", "edit") == {1}, "the compare subtree is cleared when it goes away"
    assert [r["TextLog:text"][0] for _, _, r in rb.rows["/edits"]] == [
        f"[0] {scene.scenario_id}: initial",
        f"[1] {scene.scenario_id}: dropped lanes",
    ]
    assert_prediction_logged(rb, root, first, edit=0)
    assert_prediction_logged(rb, root, edited, edit=1)
    assert len(rb.at(f"{root}/map/lanes", edit=1)["LineStrips2D:strips"]) == edited.scene.lanes.num_lanes
    assert len(rb.at(f"{root}/map/lanes", edit=0)["LineStrips2D:strips"]) == scene.lanes.num_lanes
    assert rb.blueprints and ("2D", root) in {(v["class"], v["origin"]) for v in rb.views}
    with pytest.raises(RuntimeError):
        rec.log_prediction(first, 2, "after close")


def test_record_prediction_file(tmp_path, scene_dirs, predictor):
    scene = drop_map(read_quiet(scene_dirs[1]), 0.1, 0)
    pred = predictor.predict(scene)
    path = record_prediction_file(pred, tmp_path / "one.rrd", "dropped 10 % of the lanes")
    rb = Readback(path)
    root = scene_root(scene.scenario_id)
    assert_prediction_logged(rb, root, pred, frame=scene.current_step)
    assert "dropped 10 % of the lanes" in rb.at(f"{root}/description")["TextDocument:text"][0]
    assert len(rb.at(f"{root}/map/lanes")["LineStrips2D:strips"]) == scene.lanes.num_lanes
    assert rb.blueprints


def _bad_scene(tmp_path: Path, good: Path) -> Path:
    bad = tmp_path / "broken_scene"
    shutil.copytree(good, bad)
    next(bad.glob("scenario_*.parquet")).write_bytes(b"this is not parquet")
    return bad


def test_bad_scenes_are_skipped(tmp_path, scene_dirs, capsys):
    bad = _bad_scene(tmp_path, scene_dirs[0])
    missing = tmp_path / "missing"
    out = record_scenes([bad, scene_dirs[1], missing], tmp_path / "out.rrd", progress=False)
    err = [ln for ln in capsys.readouterr().err.splitlines() if "skipped" in ln]
    assert len(err) == 2
    assert sum(str(bad) in ln for ln in err) == 1 and sum(str(missing) in ln for ln in err) == 1
    assert not any(f"{missing}: {missing}" in ln for ln in err), "the path is not repeated"
    rb = Readback(out)
    roots = {k.split("/")[2] for k in rb.rows if k.startswith("/scenes/")}
    assert roots == {read_quiet(scene_dirs[1]).scenario_id}


def test_all_bad_raises(tmp_path, scene_dirs, capsys):
    bad = _bad_scene(tmp_path, scene_dirs[0])
    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "none.rrd"
    with pytest.raises(PiHError, match="no readable scene"):
        record_scenes([bad, empty], out, progress=False)
    assert not out.exists() and not list(tmp_path.glob("*.partial"))
    assert len([ln for ln in capsys.readouterr().err.splitlines() if "skipped" in ln]) == 2


def test_write_recording_from_a_loaded_model_counts_skips_and_stops(tmp_path, scene_dirs, predictor):
    from functools import partial

    from pih.data import read_scene
    from pih.record import NothingToRecord, RecordingStopped, write_recording

    def broken():
        raise PiHError("unreadable on purpose")

    sources = [(str(scene_dirs[0]), partial(read_scene, scene_dirs[0])), ("broken", broken)]
    sources.append((str(scene_dirs[1]), partial(read_scene, scene_dirs[1])))
    done: list[int] = []
    warned: list[str] = []
    res = write_recording(
        sources, tmp_path / "these.rrd", predictor, "full (test)", warn=warned.append, on_scene=done.append
    )
    assert res.path == tmp_path / "these.rrd" and res.recorded == 2 and res.skipped == ("broken",)
    assert done == [1, 2, 3] and len(warned) == 1 and "unreadable on purpose" in warned[0]
    rb = Readback(res.path)
    roots = {k.split("/")[2] for k in rb.rows if k.startswith("/scenes/")}
    assert roots == {read_quiet(d).scenario_id for d in scene_dirs}
    # Stopped after the first scene: an error, and neither the file nor a partial one is left.
    asked: list[int] = []

    def stop() -> bool:
        asked.append(1)
        return len(asked) > 1

    with pytest.raises(RecordingStopped, match="after 1 scenes"):
        write_recording(sources, tmp_path / "stopped.rrd", predictor, "m", should_stop=stop)
    with pytest.raises(NothingToRecord):
        write_recording([("broken", broken)], tmp_path / "none.rrd", predictor, "m")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["these.rrd"]
