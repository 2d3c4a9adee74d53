"""Constant-velocity baselines: hand-worked cases."""

from __future__ import annotations

import numpy as np

from pih.baselines import predict_baseline
from pih.features import scene_features
from tests.helpers import straight_scene


def test_cv_extrapolates_a_straight_drive_exactly():
    f = scene_features(straight_scene(speed_mps=10.0))
    pred, scores, valid = predict_baseline("cv", [f], 30)
    assert pred.shape == (1, 1, 30, 2) and valid.all() and scores[0, 0] == 1.0
    np.testing.assert_allclose(pred[0, 0, -1], [30.0, 0.0], atol=1e-4)  # 10 m/s for 3 s
    np.testing.assert_allclose(pred[0, 0, 0], [1.0, 0.0], atol=1e-4)


def test_cv_velocity_averages_position_noise_over_three_steps():
    import dataclasses

    s = straight_scene(speed_mps=10.0)
    pos = s.agents.position_m.copy()
    pos[0, s.current_step, 1] += 0.3  # a 0.3 m jitter of the last observed position
    s = s.replace(agents=dataclasses.replace(s.agents, position_m=pos))
    pred, _, _ = predict_baseline("cv", [scene_features(s)], 30)
    # Agent frame is at the jittered point; lateral drift over 3 s is 0.3 / 0.3 s * 3 s = 3 m, not 9 m
    # (a one-step difference would read 3 m/s of sideways speed).
    assert abs(pred[0, 0, -1, 1]) < 3.2


def test_cv_k6_holds_plain_cv_as_its_first_mode():
    f = scene_features(straight_scene(speed_mps=8.0))
    k6, s6, _ = predict_baseline("cv-k6", [f], 30)
    k1, _, _ = predict_baseline("cv", [f], 30)
    assert k6.shape == (1, 6, 30, 2)
    np.testing.assert_allclose(k6[0, 0], k1[0, 0])
    np.testing.assert_allclose(s6.sum(), 1.0)
    np.testing.assert_allclose(k6[0, 5], 0.0)  # the standing mode
