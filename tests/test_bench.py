"""`pih bench` figures: FLOPs counted without the selector, the share of the matmul rate."""

from __future__ import annotations

import numpy as np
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
    flops = res["network_gflop_per_scene"] * 4e9
    for block in (res, res["one_thread"]):
        ms = block["batch_ms"]
        assert set(ms) == {"run", "collate", "network", "selector"}
        # The network's own time leaves out the selector and the collate that run inside predictor.run.
        assert 0 < ms["selector"] < ms["run"] and 0 < ms["collate"] < ms["run"] and 0 < ms["network"] < ms["run"]
        assert block["achieved_gflops"] == pytest.approx(flops / (ms["network"] * 1e-3) / 1e9, rel=1e-6)
        # The share is the median of the rounds' shares (each batch against the matmul rate
        # measured just after it), inside its quartiles.
        rounds = block["share_by_round"]
        assert len(rounds) >= 3 and block["matmul_share"] == pytest.approx(float(np.median(rounds)))
        lo, hi = block["matmul_share_quartiles"]
        assert min(rounds) <= lo <= block["matmul_share"] <= hi <= max(rounds)
        # The lower bound divides the same FLOPs by the whole run, round by round.
        assert 0 < block["run_matmul_share"] < block["matmul_share"]
