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
    return _backward(pos, valid, timestamps_ns, fill_first=False)


def window_velocity(pos: np.ndarray, valid: np.ndarray, timestamps_ns: np.ndarray) -> np.ndarray:
    """Like :func:`backward_velocity` over an observed window that ends at the current step: the
    first step of each run borrows the next step's backward difference, which still lies inside
    the window (never after its last step)."""
    return _backward(pos, valid, timestamps_ns, fill_first=True)


def _backward(pos: np.ndarray, valid: np.ndarray, timestamps_ns: np.ndarray, fill_first: bool) -> np.ndarray:
    pos = np.asarray(pos, dtype=np.float64)
    vel = np.zeros_like(pos)
    if pos.shape[1] < 2:
        return vel
    dt = np.diff(np.asarray(timestamps_ns, dtype=np.float64) * 1e-9)  # [T-1]
    dt = np.where(dt > 0, dt, np.nan)
    back = np.diff(pos, axis=1) / dt[None, :, None]  # [A, T-1, 2]: velocity at steps 1..T-1
    ok = valid[:, 1:] & valid[:, :-1] & np.isfinite(back).all(-1)
    vel[:, 1:] = np.where(ok[..., None], back, 0.0)
    if fill_first:
        # A run's first step (valid, previous invalid) borrows the next step's backward difference.
        first = valid[:, :-1] & ~np.concatenate([np.zeros((len(valid), 1), bool), valid[:, :-2]], axis=1)
        take = first & ok
        vel[:, :-1] = np.where(take[..., None], back, vel[:, :-1])
    return np.where(valid[..., None], vel, 0.0)
