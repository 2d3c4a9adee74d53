"""Plane geometry on polylines: angle wrapping, resampling, clothoids, offsets, cubic curves."""

from __future__ import annotations

import math

import numpy as np


def _wrap(a):
    """Angle(s) wrapped to (-pi, pi]."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _smootherstep(u: np.ndarray) -> np.ndarray:
    """Minimum-jerk blend 0→1 on u in [0, 1] (zero slope and curvature at both ends)."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (u * (6 * u - 15) + 10)


def _cum_length(pts: np.ndarray) -> np.ndarray:
    """[K] arc length at each vertex of a [K, 2] polyline."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=-1))])


def _resample(pts: np.ndarray, ds: float) -> np.ndarray:
    """[K, 2] polyline resampled every ``ds`` metres (last point kept)."""
    s = _cum_length(pts)
    n = max(int(math.ceil(s[-1] / ds)), 1)
    grid = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(grid, s, pts[:, 0]), np.interp(grid, s, pts[:, 1])], -1)


def _headings(pts: np.ndarray) -> np.ndarray:
    """[K] tangent direction of a [K, 2] polyline (central differences)."""
    d = np.gradient(pts, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def _integrate(
    start: np.ndarray, yaw0: float, pieces: list[tuple[float, float, float]], ds: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Reference line from (length_m, curvature_start, curvature_end) pieces (clothoid ramps).

    Returns points [K, 2] every ``ds`` metres and their headings [K].
    """
    kap = [np.zeros(1)]
    for length, k0, k1 in pieces:
        n = max(int(round(length / ds)), 1)
        kap.append(np.linspace(k0, k1, n + 1)[1:])
    kappa = np.concatenate(kap)
    yaw = yaw0 + np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    mid = yaw[:-1] + 0.5 * np.diff(yaw)
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(np.stack([np.cos(mid), np.sin(mid)], -1) * ds, 0)])
    return xy + start, yaw


def _offset(pts: np.ndarray, yaw: np.ndarray, d) -> np.ndarray:
    """Points moved ``d`` metres (scalar or [K]) to the left of heading ``yaw``."""
    d = np.asarray(d, dtype=np.float64)
    return pts + d[..., None] * np.stack([-np.sin(yaw), np.cos(yaw)], -1)


def _hermite(p0, yaw0, p1, yaw1, n: int = 64) -> np.ndarray:
    """[n, 2] cubic curve from p0 heading yaw0 to p1 heading yaw1, tangents sized for a near-circular arc."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = float(np.linalg.norm(p1 - p0))
    theta = abs(float(_wrap(yaw1 - yaw0)))
    if theta < 1e-3:
        ctrl = d / 3.0
    else:
        radius = d / (2.0 * math.sin(min(theta, math.pi - 1e-3) / 2.0))
        ctrl = 4.0 / 3.0 * math.tan(theta / 4.0) * radius
    c0 = p0 + ctrl * np.array([math.cos(yaw0), math.sin(yaw0)])
    c1 = p1 - ctrl * np.array([math.cos(yaw1), math.sin(yaw1)])
    u = np.linspace(0.0, 1.0, n)[:, None]
    return ((1 - u) ** 3) * p0 + 3 * ((1 - u) ** 2) * u * c0 + 3 * (1 - u) * u * u * c1 + (u**3) * p1


def _point_lane_distance(points: np.ndarray, centerlines: np.ndarray) -> np.ndarray:
    """[Q] distance from each of ``points`` [Q, 2] to the nearest centreline segment of [N, C, 2]."""
    if len(centerlines) == 0:
        return np.full(len(points), np.inf)
    a = centerlines[:, :-1].reshape(-1, 2)
    ab = centerlines[:, 1:].reshape(-1, 2) - a
    p = points[:, None, :]
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(a + t[..., None] * ab - p, axis=-1).min(-1)
