"""Small vectorised geometry helpers shared by features, anchors, labels and metrics."""

from __future__ import annotations

import functools

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angle wrapped into [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def rotation_2d(yaw_rad: float) -> np.ndarray:
    """[2, 2] rotation by ``yaw_rad`` (counter-clockwise)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s], [s, c]])


class Frame2D:
    """A rigid 2-D frame: ``agent_from_world`` maps world points into the agent frame."""

    def __init__(self, origin_m: np.ndarray, yaw_rad: float) -> None:
        self.origin_m = np.asarray(origin_m, dtype=np.float64).reshape(2)
        self.yaw_rad = float(yaw_rad)
        # Row-vector convention: p_agent = (p_world - origin) @ R, R = rotation(yaw).
        self._rot = rotation_2d(self.yaw_rad)

    def agent_from_world(self, points_m: np.ndarray) -> np.ndarray:
        return (np.asarray(points_m) - self.origin_m) @ self._rot

    def world_from_agent(self, points_m: np.ndarray) -> np.ndarray:
        return np.asarray(points_m) @ self._rot.T + self.origin_m

    def vectors_agent_from_world(self, vectors: np.ndarray) -> np.ndarray:
        return np.asarray(vectors) @ self._rot

    def vectors_world_from_agent(self, vectors: np.ndarray) -> np.ndarray:
        return np.asarray(vectors) @ self._rot.T


def norm_xy(v: np.ndarray) -> np.ndarray:
    """[...] length of [..., 2] vectors: np.linalg.norm(v, axis=-1) bit for bit (the same products,
    one add, one sqrt) without its per-call overhead, which dominates on the small arrays here."""
    if v.shape[-1] != 2 or v.dtype.kind != "f":
        return np.linalg.norm(v, axis=-1)
    x, y = v[..., 0], v[..., 1]
    return np.sqrt(x * x + y * y)


try:  # the C function np.interp wraps: for real float inputs np.interp only adds asarray calls
    from numpy._core.multiarray import interp as _interp
except ImportError:  # pragma: no cover - another numpy layout
    _interp = np.interp


def cumulative_arc_length(points: np.ndarray) -> np.ndarray:
    """[..., P] arc length from the first point of [..., P, 2] polylines."""
    if points.dtype != np.float64 or points.shape[-2] < 1:
        seg = norm_xy(np.diff(points, axis=-2))
        return np.concatenate([np.zeros(seg.shape[:-1] + (1,)), np.cumsum(seg, axis=-1)], axis=-1)
    # The same differences, lengths and running sum as np.diff + cumsum + concatenate, written
    # into one array (fewer numpy calls: these polylines are small).
    seg = norm_xy(points[..., 1:, :] - points[..., :-1, :])
    out = np.empty(points.shape[:-1])
    out[..., 0] = 0.0
    seg.cumsum(axis=-1, out=out[..., 1:])
    return out


def sample_at_arc_lengths(points: np.ndarray, s_query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points of a [P, 2] polyline at arc lengths ``s_query`` [Q].

    Beyond the polyline's end the last segment is extended straight (the docs/design.md rule for
    short paths). Returns (points [Q, 2], real [Q]) where real marks s <= polyline length.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or len(pts) == 0 or pts.shape[1] != 2:
        raise ValueError(f"sample_at_arc_lengths needs a [P >= 1, 2] polyline, not shape {pts.shape}")
    diffs = pts[1:] - pts[:-1]  # [P-1, 2]
    return sample_polyline_segments(pts, s_query, diffs, norm_xy(diffs))


def sample_polyline_segments(
    pts: np.ndarray, s_query: np.ndarray, diffs: np.ndarray, lengths: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sample_at_arc_lengths` of a float64 [P >= 1, 2] polyline whose segment vectors
    ``diffs`` [P-1, 2] (``pts[1:] - pts[:-1]``) and lengths ``lengths`` (norm_xy of them) the
    caller has already computed (the same values, each computed once)."""
    s = np.empty(len(pts))
    s[0] = 0.0
    lengths.cumsum(out=s[1:])
    total = s[-1]
    out = np.empty((len(s_query), 2))
    real = s_query <= total + 1e-9
    if total < 1e-6:
        out[:] = pts[0]
        return out, real & (total > 0)
    sq = np.minimum(s_query, total)
    out[:, 0] = _interp(sq, s, pts[:, 0])
    out[:, 1] = _interp(sq, s, pts[:, 1])
    over = s_query > total
    if over.any():
        # Direction of the last non-degenerate segment.
        k = (lengths > 1e-6).nonzero()[0][-1]
        d = diffs[k] / lengths[k]
        out[over] = pts[-1] + (s_query[over] - total)[:, None] * d
    return out, real


@functools.lru_cache(maxsize=8)
def _point_guard(count: int) -> np.ndarray:
    """np.arange(count) * 1e-9 (read-only), the tie-breaker batched_interp_polylines adds."""
    out = np.arange(count) * 1e-9
    out.flags.writeable = False
    return out


def batched_interp_polylines(points: np.ndarray, s_query: np.ndarray, owner: np.ndarray) -> np.ndarray:
    """Points on many polylines at once.

    points [N, C, 2] polylines; s_query [Q] arc lengths (clipped to each line's length); owner [Q]
    which polyline each query is on. Returns [Q, 2]. One np.interp over offset arc lengths.
    """
    n, c, _ = points.shape
    s = cumulative_arc_length(points)  # [N, C]
    total = s[:, -1]
    # Make arc lengths strictly increasing across the concatenation of all lines.
    big = float(total.max() + 10.0) if n else 1.0
    s_flat = s + np.arange(n)[:, None] * big
    # Guard zero-length segments (repeated points) so np.interp sees increasing xs (the same sums
    # as adding np.tile(np.arange(c) * 1e-9, n) to the flattened lines).
    s_flat += _point_guard(c)
    s_flat = s_flat.reshape(-1)
    # np.clip(s_query, 0, total[owner]) as maximum, then minimum (np.clip's order); owner * big
    # is added after, so a -0.0 either way sums to the same +0.0.
    q = np.minimum(np.maximum(s_query, 0.0), total[owner]) + owner * big
    out = np.empty((len(q), 2))
    out[:, 0] = _interp(q, s_flat, points[..., 0].reshape(-1))
    out[:, 1] = _interp(q, s_flat, points[..., 1].reshape(-1))
    return out


def point_to_polylines(points: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest point on each of N polylines [N, C, 2] to one query point [2].

    Returns (distance [N], arc length of the foot point [N], unit tangent there [N, 2]).
    """
    a = points[:, :-1]
    ab = points[:, 1:] - a  # [N, C-1, 2]
    # x / y written out: the same operations as the [..., 2] sums and norms, in a third of the calls.
    abx, aby = ab[..., 0], ab[..., 1]
    qa = query - a
    ab2 = np.maximum(abx * abx + aby * aby, 1e-12)
    t = ((qa[..., 0] * abx + qa[..., 1] * aby) / ab2).clip(0.0, 1.0)  # [N, C-1] (np.clip calls this)
    foot = a + t[..., None] * ab
    d = norm_xy(foot - query)
    k = d.argmin(-1)
    rows = np.arange(len(points))
    seg_len = np.sqrt(ab2)
    s_start = np.empty(seg_len.shape[:-1] + (seg_len.shape[-1] + 1,))  # [0, cumsum(seg_len)] per line
    s_start[:, 0] = 0.0
    seg_len.cumsum(-1, out=s_start[:, 1:])
    s_foot = s_start[rows, k] + t[rows, k] * seg_len[rows, k]
    tangent = ab[rows, k] / seg_len[rows, k, None]
    return d[rows, k], s_foot, tangent
