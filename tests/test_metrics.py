"""Metrics with hand-worked cases: standing, straight, turning; K=1 rule; lateral DE counts."""

from __future__ import annotations

import numpy as np
import pytest

from pih.metrics import MetricAccumulator, displacement_metrics, lateral_de, top1


def straight(speed, steps=30):
    return np.stack([np.arange(1, steps + 1) * 0.1 * speed, np.zeros(steps)], -1)


def test_straight_case_by_hand():
    gt = straight(10.0)[None]  # ends at (30, 0)
    # Mode 0: 1 m to the left everywhere (ADE 1, FDE 1); mode 1: exact but 3 m short at the end.
    m0 = gt[0] + np.array([0.0, 1.0])
    m1 = gt[0].copy()
    m1[-1, 0] -= 3.0
    pred = np.stack([m0, m1])[None]
    r = displacement_metrics(pred, np.array([[0.7, 0.3]]), np.ones((1, 2), bool), gt, np.ones((1, 30), bool))
    # Best by endpoint: mode 0 (FDE 1 < 3). minADE is mode 0's ADE (1.0), not the least ADE (0.1).
    assert r.best[0] == 0 and r.min_fde[0] == pytest.approx(1.0) and r.min_ade[0] == pytest.approx(1.0)
    assert not r.miss[0]
    assert r.brier_fde[0] == pytest.approx(1.0 + 0.3**2)


def test_standing_agent_and_miss():
    gt = np.zeros((1, 30, 2))
    pred = straight(1.0)[None, None]  # drifts 3 m ahead
    r = displacement_metrics(pred, np.ones((1, 1)), np.ones((1, 1), bool), gt, np.ones((1, 30), bool))
    assert r.min_fde[0] == pytest.approx(3.0) and r.miss[0]
    assert r.min_ade[0] == pytest.approx(np.mean(np.arange(1, 31) * 0.1))


def test_invalid_modes_are_ignored_and_top1_uses_scores():
    gt = straight(10.0)[None]
    good, bad = gt[0], gt[0] + 5.0
    pred = np.stack([bad, good])[None]
    valid = np.array([[True, False]])
    r = displacement_metrics(pred, np.array([[0.5, 0.5]]), valid, gt, np.ones((1, 30), bool))
    assert r.min_fde[0] == pytest.approx(np.hypot(5, 5))
    p1, _, _ = top1(pred, np.array([[0.2, 0.8]]), np.ones((1, 2), bool))
    np.testing.assert_allclose(p1[0, 0], good)


def test_turning_case_lateral_de():
    # Ground truth: a quarter circle of radius 20 m (31.4 m long); prediction: straight ahead.
    t = np.linspace(0, np.pi / 2, 31)[1:]
    gt = np.stack([20 * np.sin(t), 20 * (1 - np.cos(t))], -1)[None]
    pred = straight(31.4 / 3.0)[None]
    de, counted = lateral_de(pred[0][None], gt, np.ones((1, 30), bool))
    assert counted[0].tolist() == [True, True, True, False, False]
    # At s=10 m along the circle the point is (20 sin .5, 20 (1 - cos .5)); straight is (10, 0).
    expected = np.hypot(20 * np.sin(0.5) - 10, 20 * (1 - np.cos(0.5)))
    assert de[0, 0] == pytest.approx(expected, rel=0.02)
    assert de[0, 2] > de[0, 1] > de[0, 0]


def test_accumulator_summary_format():
    acc = MetricAccumulator()
    gt = np.stack([straight(10.0), straight(20.0)])
    pred = np.repeat(gt[:, None], 6, axis=1)
    acc.add(pred, np.full((2, 6), 1 / 6), np.ones((2, 6), bool), gt, np.ones((2, 30), bool))
    s = acc.summary()
    assert s["num_scenes"] == 2 and s["K6"]["minADE"] == pytest.approx(0.0) and s["K1"]["MR"] == 0.0
    assert s["lateral_DE"]["10"] == [pytest.approx(0.0), 2]
    assert s["lateral_DE"]["50"][1] == 1  # only the 60 m ground truth reaches 50 m
    assert s["K6"]["brier_minFDE"] == pytest.approx((1 - 1 / 6) ** 2)
