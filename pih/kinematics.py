"""Kinematics estimated from tracked positions, from the past only.

A model input at the current step must never use a later sample, so every velocity here at
step t is built from steps <= t (backward differences). Readers and features share it.
"""

from __future__ import annotations

import numpy as np


def backward_velocity(pos: np.ndarray, valid: np.ndarray, timestamps_ns: np.ndarray) -> np.ndarray:
    """[A, T, 2] velocity at each valid step from that step and the previous one (0 where the
    previous step is not valid). No step reads a later sample: safe on a whole log before it is
    cut into windows. ``pos`` [A, T, 2], ``valid`` [A, T], ``timestamps_ns`` [T]."""
    pos = np.asarray(pos, dtype=np.float64)
    vel = np.zeros_like(pos)
    if pos.shape[1] < 2:
        return vel
    dt = np.diff(np.asarray(timestamps_ns, dtype=np.float64) * 1e-9)  # [T-1]
    dt = np.where(dt > 0, dt, np.nan)
    back = np.diff(pos, axis=1) / dt[None, :, None]  # [A, T-1, 2]: velocity at steps 1..T-1
    ok = valid[:, 1:] & valid[:, :-1] & np.isfinite(back).all(-1)
    vel[:, 1:] = np.where(ok[..., None], back, 0.0)
    return np.where(valid[..., None], vel, 0.0)


#: Steps of history a smoothed velocity (and acceleration) spans: 0.3 s at 10 Hz. A one-step
#: difference carries the whole position noise (0.1 m of noise is 1.4 m/s of velocity noise).
SMOOTH_STEPS = 3


def _run_lengths(valid: np.ndarray) -> np.ndarray:
    """[A, T] how many valid steps directly precede each step in an unbroken run (0 at a run's start)."""
    steps = np.arange(valid.shape[1])
    joined = np.zeros(valid.shape, dtype=bool)  # step t continues the run of step t-1
    joined[:, 1:] = valid[:, 1:] & valid[:, :-1]
    # Each step minus the last step at or before it that does not continue a run.
    last_break = np.maximum.accumulate(np.where(joined, 0, steps[None]), axis=1)
    return (steps[None] - last_break).astype(np.int64)


def _difference_over(x: np.ndarray, k: np.ndarray, dt_s: float) -> np.ndarray:
    """(x_t - x_{t-k_t}) / (k_t dt) for [N, T, 2] ``x`` and [N, T] step counts ``k`` (0 -> 0)."""
    t = x.shape[1]
    back = np.arange(t)[None] - k  # [N, T] >= 0: k never exceeds the run before t
    prev = np.take_along_axis(x, back[..., None], axis=1)
    ok = k > 0
    diff = (x - prev) / np.where(ok, k * dt_s, 1.0)[..., None]
    return np.where(ok[..., None], diff, 0.0)


def smoothed_kinematics(
    pos: np.ndarray, valid: np.ndarray, dt_s: float, steps: int = SMOOTH_STEPS
) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration [..., T, 2] of an observed window of positions [..., T, 2].

    v_t = (p_t - p_{t-k}) / (k dt) with k = min(steps, length of the unbroken run before t); a
    run's first step takes the next step's one-step difference (still inside the window, so never
    after its last step). a_t = (v_t - v_{t-j}) / (j dt) likewise (0 at a run's start). Applied to
    the window that ends at the current step, no value reads a later sample. Works on any frame:
    agent-frame positions give agent-frame velocities.
    """
    shape = pos.shape
    p = np.asarray(pos, dtype=np.float64).reshape(-1, shape[-2], 2)
    v_ok = np.asarray(valid, dtype=bool).reshape(-1, shape[-2])
    run = _run_lengths(v_ok)
    k_used = np.where(v_ok, np.minimum(run, steps), 0)
    vel = _difference_over(p, k_used, dt_s)
    # A run's first step: the next step's one-step difference (when the run goes on).
    start = v_ok & (run == 0)
    nxt = np.zeros(v_ok.shape, dtype=bool)
    nxt[:, :-1] = start[:, :-1] & v_ok[:, 1:]
    fwd = np.zeros_like(p)
    fwd[:, :-1] = (p[:, 1:] - p[:, :-1]) / dt_s
    vel = np.where(nxt[..., None], fwd, vel)
    acc = _difference_over(vel, k_used, dt_s)
    vel = np.where(v_ok[..., None], vel, 0.0)
    acc = np.where(v_ok[..., None], acc, 0.0)
    return vel.reshape(shape), acc.reshape(shape)
