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
