"""Kinematics from observed positions: the vectorised helpers against their step-by-step definitions."""

from __future__ import annotations

import numpy as np

from pih.kinematics import _difference_over, _run_lengths, smoothed_kinematics


def _run_lengths_loop(valid: np.ndarray) -> np.ndarray:
    run = np.zeros(valid.shape, dtype=np.int64)
    for t in range(1, valid.shape[1]):
        run[:, t] = np.where(valid[:, t] & valid[:, t - 1], run[:, t - 1] + 1, 0)
    return run


def _difference_over_loop(x: np.ndarray, k: np.ndarray, dt_s: float) -> np.ndarray:
    out = np.zeros_like(x)
    for kk in np.unique(k[k > 0]):
        out = np.where((k == kk)[..., None], (x - np.roll(x, int(kk), axis=1)) / (kk * dt_s), out)
    return out


def test_vectorised_helpers_match_their_definitions_bit_for_bit():
    rng = np.random.default_rng(0)
    valid = rng.random((200, 20)) < 0.8
    x = rng.normal(size=(200, 20, 2)) * 30.0
    run = _run_lengths(valid)
    np.testing.assert_array_equal(run, _run_lengths_loop(valid))
    assert run.dtype == np.int64
    k = np.where(valid, np.minimum(run, 3), 0)
    a, b = _difference_over(x, k, 0.1), _difference_over_loop(x, k, 0.1)
    assert a.tobytes() == b.tobytes()


def test_smoothed_kinematics_of_constant_velocity():
    t = np.arange(20) * 0.1
    pos = np.stack([10.0 * t, np.zeros_like(t)], -1)[None]
    valid = np.ones((1, 20), dtype=bool)
    vel, acc = smoothed_kinematics(pos, valid, 0.1)
    np.testing.assert_allclose(vel[0, :, 0], 10.0, atol=1e-9)
    np.testing.assert_allclose(acc[0, 1:], 0.0, atol=1e-6)
