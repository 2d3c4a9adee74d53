"""`pih bench` figures: FLOPs counted without the selector, the share of the matmul rate."""

from __future__ import annotations

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from pih.bench import run_bench
from pih.checkpoint import TrainConfig
from pih.features import collate
from pih.predictor import Predictor
from tests.helpers import straight_scene
from tests.test_model import make_model, one_thread  # noqa: F401 (fixture)


@pytest.mark.usefixtures("one_thread")
def test_bench_counts_network_flops_and_reports_the_share():
    pred = Predictor(make_model(), TrainConfig(model=make_model().cfg))
    scenes = [straight_scene(speed_mps=v) for v in (3.0, 9.0)]
    torch.set_num_threads(2)  # the fixture puts its own setting back afterwards
    res = run_bench(pred, scenes, repeats=3, batch=4, train_steps=1)
    assert torch.get_num_threads() == 2  # restored after the one-thread rounds
    feats = [pred.features(scenes[i % 2]) for i in range(4)]
    with FlopCounterMode(display=False) as counter, torch.inference_mode():
        pred.model(collate(feats))
    # The selector's matmuls (distances, means) are left out of the network's FLOPs.
    assert 0 < res["network_gflop_per_scene"] * 4e9 < counter.get_total_flops()
    assert res["matmul_share"] == pytest.approx(res["achieved_gflops"] / res["matmul_gflops"])
    ms = res["batch_ms"]
    assert set(ms) == {"run", "collate", "network", "selector"}
    # The network's own time leaves out the selector and the collate that run inside predictor.run.
    assert 0 < ms["selector"] < ms["run"] and 0 < ms["collate"] < ms["run"] and 0 < ms["network"] < ms["run"]
    assert res["achieved_gflops"] == pytest.approx(
        res["network_gflop_per_scene"] * 4 / (ms["network"] * 1e-3), rel=1e-6
    )
    # The lower bound divides the same FLOPs by the whole run.
    assert res["run_matmul_share"] == pytest.approx(
        res["network_gflop_per_scene"] * 4 / (ms["run"] * 1e-3) / res["matmul_gflops"], rel=1e-6
    )
    assert res["run_matmul_share"] < res["matmul_share"]
    one = res["one_thread"]
    assert one["matmul_share"] == pytest.approx(
        res["network_gflop_per_scene"] * 4 / (one["batch_ms"]["network"] * 1e-3) / one["matmul_gflops"], rel=1e-6
    )
    assert one["run_matmul_share"] < one["matmul_share"]
