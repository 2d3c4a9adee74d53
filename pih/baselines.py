"""Constant-velocity baselines in the agent frame: ``cv`` (K=1) and ``cv-k6`` (speed and
yaw-rate variants, K=6), on the same features as the model so they see the same inputs."""

from __future__ import annotations

import numpy as np

from pih.features import AGENT_INDEX, DT_S, SceneFeatures

BASELINES = ("cv", "cv-k6")
#: Steps of history the constant-velocity baselines average their velocity over.
CV_WINDOW_STEPS = 3
#: (speed factor, yaw-rate offset rad/s, score) of the cv-k6 modes; the first is plain CV with
#: the observed yaw rate.
CV_K6_MODES: tuple[tuple[float, float, float], ...] = (
    (1.0, 0.0, 0.35),
    (0.6, 0.0, 0.15),
    (1.3, 0.0, 0.15),
    (1.0, 0.25, 0.125),
    (1.0, -0.25, 0.125),
    (0.0, 0.0, 0.1),
)


def _current_motion(f: SceneFeatures) -> tuple[np.ndarray, float]:
    """(velocity [2] at the current step, yaw rate rad/s over the last 0.5 s) in the agent frame."""
    x, v = f.x_tar, f.x_tar_valid
    xy = [AGENT_INDEX["x"], AGENT_INDEX["y"]]
    k = CV_WINDOW_STEPS
    if len(v) > k and v[-1 - k]:
        # Mean velocity over the last 0.3 s of positions: a one-step difference carries the full
        # position noise (chosen on synthetic scenes of a design seed, not on real logs).
        vel = (x[-1, xy] - x[-1 - k, xy]).astype(np.float64) / (k * DT_S)
    else:
        vel = x[-1, [AGENT_INDEX["vx"], AGENT_INDEX["vy"]]].astype(np.float64)
    idx = np.flatnonzero(v)
    yaw_rate = 0.0
    if len(idx) >= 2:
        j = idx[max(0, len(idx) - 6)]
        yaw0 = np.arctan2(x[j, AGENT_INDEX["sin_yaw"]], x[j, AGENT_INDEX["cos_yaw"]])
        dt = (idx[-1] - j) * DT_S
        yaw_rate = float(-yaw0 / dt) if dt > 0 else 0.0  # current yaw is 0 in the agent frame
    return vel, yaw_rate


def rollout(speed_mps: float, yaw_rate_rps: float, heading_rad: float, steps: int) -> np.ndarray:
    """[steps, 2] positions of a constant speed / yaw-rate motion from the origin."""
    t = np.arange(1, steps + 1) * DT_S
    yaw = heading_rad + yaw_rate_rps * np.concatenate([[0.0], t[:-1]])
    step = speed_mps * DT_S * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    return np.cumsum(step, axis=0)


def predict_baseline(name: str, features: list[SceneFeatures], steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pred [B, K, F, 2], scores [B, K], valid [B, K]) of baseline ``name`` (cv or cv-k6)."""
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; choose one of {BASELINES}")
    preds, scores = [], []
    for f in features:
        vel, yaw_rate = _current_motion(f)
        speed = float(np.hypot(*vel))
        heading = float(np.arctan2(vel[1], vel[0])) if speed > 0.1 else 0.0
        if name == "cv":
            preds.append(rollout(speed, 0.0, heading, steps)[None])
            scores.append(np.ones(1))
        else:
            modes = [rollout(speed * a, yaw_rate + dw, heading, steps) for a, dw, _ in CV_K6_MODES]
            preds.append(np.stack(modes))
            scores.append(np.array([p for *_, p in CV_K6_MODES]))
    pred = np.stack(preds)
    sc = np.stack(scores)
    return pred, sc, np.ones(sc.shape, dtype=bool)
