"""PiH network: every variant end to end, output shapes and masks, invariance, loss masking."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pih.checkpoint import TrainConfig, variant_config
from pih.features import collate, scene_features
from pih.model import VARIANTS, PiH
from pih.predictor import Predictor, SelectorSettings
from pih.scene import transform_scene, without_lanes
from tests.helpers import plain_mcg, straight_scene


@pytest.fixture
def one_thread():
    """One torch thread: quick and steady on a shared machine (timings are per thread count)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def make_model(variant: str = "full", seed: int = 0) -> PiH:
    torch.manual_seed(seed)
    cfg = variant_config(variant)
    s = 2.0 * (torch.arange(30) + 1)
    anchors = torch.stack([torch.stack([s, k * 0.002 * s**2], -1) for k in np.linspace(-1, 1, cfg.num_free_move)])
    return PiH(cfg, anchors.float()).eval()


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_every_variant_runs_end_to_end(variant):
    m = make_model(variant)
    b = collate([scene_features(straight_scene(speed_mps=v)) for v in (0.0, 5.0, 12.0)])
    losses = m.train().loss(b)
    assert torch.isfinite(losses.total)
    losses.total.backward()
    out = m.eval()(b, num_paths=4, num_goals=5, num_modes=6)
    assert out.trajectories.shape == (3, 6, 30, 2)
    torch.testing.assert_close(out.scores.sum(-1), torch.ones(3))
    assert torch.isfinite(out.trajectories[out.trajectory_valid]).all()
    n = out.decoded.shape[1] * out.decoded.shape[2]
    assert out.assignment.shape == (3, n)
    if VARIANTS[variant].get("lateral") == "none":
        assert out.anchors.shape[1] == 0 and out.decoded.shape[1] == 1 and out.decoded.shape[2] == 20
    else:
        expected_l = {"road": 16, "free": variant_config(variant).num_free_move}.get(
            VARIANTS[variant].get("lateral"), 16 + variant_config(variant).num_free_move
        )
        assert out.anchors.shape == (3, expected_l, 30, 2)
        assert out.decoded.shape[:3] == (3, 4, 5)
        torch.testing.assert_close(out.lateral_prob.sum(-1), torch.ones(3))
        assert (out.lateral_prob[~out.anchor_valid] == 0).all()


def test_road_only_without_lanes_still_predicts_from_the_fallback():
    m = make_model("road_only")
    s = straight_scene()
    bare = without_lanes(s, s.lanes.lane_id)
    out = m(collate([scene_features(bare)]))
    assert out.anchor_valid.sum() == 1 and torch.isfinite(out.trajectories[out.trajectory_valid]).all()


def test_rotating_the_scene_rotates_the_prediction():
    m = make_model()
    pred = Predictor(m, TrainConfig(model=m.cfg))
    s = straight_scene(speed_mps=8.0)
    a = pred.predict(s)
    b = pred.predict(transform_scene(s, 0.7, (120.0, 40.0)))
    torch.testing.assert_close(a.output.trajectories, b.output.trajectories, atol=1e-3, rtol=0)
    c, sn = np.cos(0.7), np.sin(0.7)
    rot = np.array([[c, -sn], [sn, c]])
    np.testing.assert_allclose(a.world_trajectories() @ rot.T + [120.0, 40.0], b.world_trajectories(), atol=1e-3)


def test_selector_settings_and_timings():
    m = make_model()
    pred = Predictor(m, TrainConfig(model=m.cfg))
    p = pred.predict(straight_scene(), SelectorSettings(num_paths=3, num_goals=4, num_modes=2))
    assert p.output.decoded.shape[1:3] == (3, 4) and p.output.trajectories.shape[1] == 2
    assert set(p.timings_ms) == {"features", "network", "selector", "total"}
    assert p.timings_ms["total"] >= p.timings_ms["features"]


def test_standing_agent_has_no_lateral_loss():
    m = make_model().train()
    b = collate([scene_features(straight_scene(speed_mps=0.0))] * 2)
    assert b.standing.all()
    losses = m.loss(b)
    assert losses.lateral_cls.item() == 0.0 and losses.lateral_reg.item() == 0.0
    assert losses.goal_cls.item() > 0 and losses.trajectory.item() >= 0


def test_a_few_steps_fit_a_tiny_set():
    # A narrower, shallower PiH keeps this test quick; the learning mechanics are the same.
    torch.manual_seed(0)
    cfg = dataclasses.replace(variant_config("full"), hidden=32, mcg_blocks=2)
    m = PiH(cfg, make_model().free_move_anchors).train()
    b = collate([scene_features(straight_scene(speed_mps=v)) for v in (4.0, 8.0, 12.0, 16.0)])
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    first = None
    for _ in range(300):
        loss = m.loss(b).total
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.2 * first
    out = m.eval()(b)
    fde = (out.trajectories[:, :, -1] - b.future_xy[:, None, -1]).norm(dim=-1).min(-1).values
    assert fde.max() < 3.0


# ---------------------------------------------------------------- fast inference vs plain formulas


def _plain_polyline(enc, x, valid, scale=None):
    from pih.layers.polyline import neighbourhood

    x = x if scale is None else x * scale
    h = torch.relu(enc.conv(neighbourhood(x)))
    h = h.masked_fill(~valid.unsqueeze(-1), -1e9).amax(-2) * valid.any(-1, keepdim=True)
    return enc.out.net(h)


def _plain_agent_max(enc, x, valid):
    from tests.helpers import masked_max

    return masked_max(enc.project(enc.cross(x * enc.agent_scale)), valid, dim=1)


def test_fast_inference_equals_the_plain_formulas_on_the_sample_scenes(monkeypatch, one_thread):
    """Inference runs in place, in cache-sized chunks, without padding states and on the valid
    temporal rows only; on a batch of the sample scenes it gives the outputs of the plain layer
    formulas (dense, masked, one pass per batch) within float32 rounding."""
    import pih.layers.chunks as chunks
    from pih.bench import default_bench_scenes
    from pih.layers import MCG, MLP, PointSetEncoder, PolylineEncoder
    from pih.modules.encoders import TemporalEncoder
    from pih.paths import sample_scenes_dir

    pred = Predictor.from_checkpoint()
    scenes = default_bench_scenes(sample_scenes_dir())
    batch = collate([pred.features(scenes[i % len(scenes)]) for i in range(64)])

    def infer():
        with torch.inference_mode():
            return pred.model(batch).numpy()

    fast = infer()
    monkeypatch.setattr(chunks, "CHUNK_ELEMENTS", 10**12)
    monkeypatch.setattr(MLP, "forward", lambda self, x, scale=1.0: self.net(x * scale))
    monkeypatch.setattr(MCG, "forward", plain_mcg)
    monkeypatch.setattr(MCG, "fuse_context", lambda self, c, s, v: plain_mcg(self, c, s, v)[0])
    monkeypatch.setattr(PolylineEncoder, "forward", _plain_polyline)
    monkeypatch.setattr(PointSetEncoder, "forward", lambda self, x: self.out.net(torch.relu(self.point(x)).amax(-2)))
    monkeypatch.setattr(TemporalEncoder, "agent_max", _plain_agent_max)
    plain = infer()
    for name, a in fast.items():
        b = plain[name]
        if a.dtype.kind == "f":
            finite = np.isfinite(b)
            assert (np.isfinite(a) == finite).all(), name
            np.testing.assert_allclose(a[finite], b[finite], rtol=0, atol=1e-4, err_msg=name)
        else:
            np.testing.assert_array_equal(a, b, err_msg=name)
