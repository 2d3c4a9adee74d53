"""Evaluation: scoring, the map-drop sweep and its relative increase, the robustness outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pih.checkpoint import TrainConfig
from pih.evaluate import featurise, relative_increase, robustness_sweep, score
from pih.features import FeatureConfig
from pih.predictor import Predictor
from pih.robustness import plot_sweep, sweep_table
from pih.scene import map_drop_lane_ids
from tests.test_model import make_model


@pytest.fixture(scope="module")
def predictor():
    m = make_model("road_only")
    return Predictor(m, TrainConfig(variant="road_only", model=m.cfg), name="road_only")


def test_featurise_applies_the_map_drop_protocol(sample_scenes):
    scenes = sample_scenes[:4]
    intact = featurise(scenes, FeatureConfig())
    dropped = featurise(scenes, FeatureConfig(), drop_rate=0.10, seed=0)
    for s, a, b in zip(scenes, intact, dropped):
        gone = set(map_drop_lane_ids(s, 0.10, 0).tolist())
        assert gone, s.scenario_id
        assert not gone & set(b.road_lane_id.tolist())
        assert gone & set(a.road_lane_id.tolist())


def test_sweep_relative_increase_and_outputs(sample_scenes, predictor, tmp_path):
    scenes = sample_scenes[:6]
    sweep = robustness_sweep(scenes, [predictor, "cv"], rates=(0.0, 0.1), seed=0, progress=False)
    assert set(sweep) == {"road_only", "cv"} and set(sweep["cv"]) == {"0.00", "0.10"}
    # Constant velocity never reads the map: no change at all under map drop.
    assert sweep["cv"]["0.00"] == sweep["cv"]["0.10"]
    rel = relative_increase(sweep, "minFDE")
    assert rel["cv"]["0.10"] == 0.0 and rel["road_only"]["0.00"] == 0.0
    expected = sweep["road_only"]["0.10"]["K6"]["minFDE"] / sweep["road_only"]["0.00"]["K6"]["minFDE"] - 1
    assert rel["road_only"]["0.10"] == pytest.approx(expected)
    table = sweep_table(sweep, rates=(0.0, 0.1))
    assert "| cv |" in table and "rel. increase at 10%" in table
    plot_sweep(sweep, tmp_path / "r.png", rates=(0.0, 0.1))
    assert (tmp_path / "r.png").stat().st_size > 10_000
    json.dumps(sweep)


def test_score_matches_a_manual_metric_computation(sample_scenes, predictor):
    feats = featurise(sample_scenes[:3], FeatureConfig())
    res = score(predictor, feats)
    out = predictor.run(feats)
    gt = np.stack([f.future_xy for f in feats])
    fde = np.linalg.norm(out.trajectories.numpy()[:, :, -1] - gt[:, None, -1], axis=-1)
    fde[~out.trajectory_valid.numpy()] = np.inf
    assert res["K6"]["minFDE"] == pytest.approx(fde.min(-1).mean(), rel=1e-5)


def test_model_specs_take_labels_and_refuse_duplicate_names(tmp_path):
    from pih.errors import PiHError
    from pih.robustness import resolve_spec, run_robustness

    labelled = resolve_spec("mine=full")
    assert isinstance(labelled, Predictor) and labelled.name == "mine"
    for bad in ("=full", "x=", "x=cv"):
        with pytest.raises(PiHError, match="LABEL=SPEC|baselines"):
            resolve_spec(bad)
    with pytest.raises(PiHError, match="two models are named 'full'"):
        run_robustness(tmp_path, ["full", "full"], tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_forked_sweep_equals_the_one_process_sweep(sample_scenes, predictor, monkeypatch):
    import pih.evaluate as ev

    scenes = sample_scenes[:10]
    monkeypatch.setattr(ev, "SWEEP_CHUNK", 4)  # three jobs: 4 + 4 + 2 scenes
    kw = dict(rates=(0.0, 0.05, 0.1), seed=3, progress=False)
    here = robustness_sweep(scenes, [predictor, "cv"], **kw)
    forked = robustness_sweep(scenes, [predictor, "cv"], workers=2, **kw)
    assert forked.keys() == here.keys() and all(forked[m].keys() == here[m].keys() for m in here)
    for m in here:
        for rate, summary in here[m].items():
            got = forked[m][rate]
            assert got["num_scenes"] == summary["num_scenes"] == len(scenes)
            for block in ("K6", "K1"):
                for metric, v in summary[block].items():
                    assert got[block][metric] == pytest.approx(v, rel=1e-5, abs=1e-6), (m, rate, block, metric)
            assert [c for _, c in got["lateral_DE"].values()] == [c for _, c in summary["lateral_DE"].values()]
    # The map-drop holes are the same in the workers: the drop changes the model's minFDE the same way.
    assert forked["road_only"]["0.10"]["K6"]["minFDE"] != forked["road_only"]["0.00"]["K6"]["minFDE"]


def test_forked_sweep_raises_a_scene_error_as_one_process_does(sample_scenes, predictor, monkeypatch):
    import pih.evaluate as ev
    from pih.errors import DataFormatError
    from tests.helpers import cut_scene

    s = sample_scenes[0]
    cut = cut_scene(s, s.num_observed + 5, "short")  # five future steps: too few to score
    monkeypatch.setattr(ev, "SWEEP_CHUNK", 2)
    scenes = list(sample_scenes[1:5]) + [cut]
    for workers in (0, 2):
        with pytest.raises(DataFormatError, match="short.*future"):
            robustness_sweep(scenes, ["cv"], rates=(0.0,), progress=False, workers=workers)
