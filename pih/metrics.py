"""Evaluation metrics (docs/design.md: Evaluation): minADE / minFDE / MR at K and K=1, brier-minFDE,
and the paper's lateral displacement error at fixed arc lengths.

The best mode is the one with the least endpoint error; minADE is that mode's ADE (the
official Argoverse rule). K=1 takes the highest-scored mode. Arrays are numpy, batch-first:
pred [B, K, F, 2], scores [B, K], mode_valid [B, K], gt [B, F, 2], gt_valid [B, F].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pih.features import distance_gated
from pih.geometry import sample_at_arc_lengths

MISS_THRESHOLD_M = 2.0
LATERAL_ARC_LENGTHS_M = (10, 20, 30, 40, 50)


@dataclass(frozen=True)
class DisplacementMetrics:
    """Per-sample metrics [B]: min_ade, min_fde, miss (bool), brier_fde, best (mode index)."""

    min_ade: np.ndarray
    min_fde: np.ndarray
    miss: np.ndarray
    brier_fde: np.ndarray
    best: np.ndarray


def displacement_metrics(
    pred: np.ndarray,
    scores: np.ndarray,
    mode_valid: np.ndarray,
    gt: np.ndarray,
    gt_valid: np.ndarray,
    miss_threshold_m: float = MISS_THRESHOLD_M,
) -> DisplacementMetrics:
    """minADE / minFDE / miss / brier-minFDE over the valid modes of each sample."""
    if pred.ndim != 4 or pred.shape[-1] != 2:
        raise ValueError(f"pred must be [B, K, F, 2], got {pred.shape}")
    if not gt_valid[:, -1].all():
        raise ValueError("the last ground-truth step must be valid for every sample")
    if not mode_valid.any(-1).all():
        raise ValueError("every sample needs at least one valid mode")
    err = np.linalg.norm(pred - gt[:, None], axis=-1)  # [B, K, F]
    fde = np.where(mode_valid, err[..., -1], np.inf)  # [B, K]
    w = gt_valid[:, None].astype(np.float64)
    ade = (err * w).sum(-1) / w.sum(-1)  # [B, K]
    best = fde.argmin(-1)
    rows = np.arange(len(pred))
    min_fde = fde[rows, best]
    p_best = scores[rows, best]
    return DisplacementMetrics(
        min_ade=ade[rows, best],
        min_fde=min_fde,
        miss=min_fde > miss_threshold_m,
        brier_fde=min_fde + (1.0 - p_best) ** 2,
        best=best,
    )


def top1(pred: np.ndarray, scores: np.ndarray, mode_valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The highest-scored valid mode as a K=1 prediction: ([B, 1, F, 2], scores [B, 1] = 1, valid)."""
    idx = np.where(mode_valid, scores, -np.inf).argmax(-1)
    rows = np.arange(len(pred))
    b = len(pred)
    return pred[rows, idx][:, None], np.ones((b, 1)), np.ones((b, 1), dtype=bool)


def path_points(traj: np.ndarray, traj_valid: np.ndarray, arc_lengths_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A trajectory [F, 2] (agent frame, starting after the origin) as a path sampled at
    ``arc_lengths_m``: (points [S, 2], reached [S]). Noise-gated like the ground-truth path."""
    pts = np.concatenate([np.zeros((1, 2)), traj[traj_valid]], axis=0)
    return sample_at_arc_lengths(distance_gated(pts), np.asarray(arc_lengths_m, dtype=np.float64))


def lateral_de(
    top1_traj: np.ndarray, gt: np.ndarray, gt_valid: np.ndarray, arc_lengths_m: tuple[int, ...] = LATERAL_ARC_LENGTHS_M
) -> tuple[np.ndarray, np.ndarray]:
    """Lateral DE [B, S] between the top-1 trajectory's path and the ground-truth path at each arc
    length, and counted [B, S]: only where the ground truth reaches that length. A predicted
    path shorter than s is extended straight (the path rule of docs/design.md)."""
    s = np.asarray(arc_lengths_m, dtype=np.float64)
    b = len(gt)
    de = np.zeros((b, len(s)))
    counted = np.zeros((b, len(s)), dtype=bool)
    for i in range(b):
        g, reached = path_points(gt[i], gt_valid[i], s)
        if not reached.any():
            continue
        p, _ = path_points(top1_traj[i], np.ones(len(top1_traj[i]), dtype=bool), s)
        de[i] = np.linalg.norm(p - g, axis=-1)
        counted[i] = reached
    return de, counted


@dataclass
class MetricAccumulator:
    """Collects per-sample metrics over batches and reports the JSON summary of `pih eval`."""

    k: int = 6
    rows: dict[str, list[np.ndarray]] = field(default_factory=dict)

    def add(
        self, pred: np.ndarray, scores: np.ndarray, mode_valid: np.ndarray, gt: np.ndarray, gt_valid: np.ndarray
    ) -> None:
        mk = displacement_metrics(pred, scores, mode_valid, gt, gt_valid)
        p1, s1, v1 = top1(pred, scores, mode_valid)
        m1 = displacement_metrics(p1, s1, v1, gt, gt_valid)
        de, counted = lateral_de(p1[:, 0], gt, gt_valid)
        for name, arr in (
            ("k_ade", mk.min_ade),
            ("k_fde", mk.min_fde),
            ("k_miss", mk.miss),
            ("k_brier", mk.brier_fde),
            ("1_ade", m1.min_ade),
            ("1_fde", m1.min_fde),
            ("1_miss", m1.miss),
            ("1_brier", m1.brier_fde),
            ("lat_de", de),
            ("lat_counted", counted),
        ):
            self.rows.setdefault(name, []).append(arr)

    def column(self, name: str) -> np.ndarray:
        return np.concatenate(self.rows[name]) if name in self.rows else np.zeros(0)

    @property
    def num_scenes(self) -> int:
        return len(self.column("k_fde"))

    def summary(self) -> dict:
        """{"num_scenes", "K6": {...}, "K1": {...}, "lateral_DE": {"10": [value, count], ...}}."""
        if self.num_scenes == 0:
            raise ValueError("no scenes were evaluated")

        def block(prefix: str) -> dict:
            return {
                "minADE": float(self.column(f"{prefix}_ade").mean()),
                "minFDE": float(self.column(f"{prefix}_fde").mean()),
                "MR": float(self.column(f"{prefix}_miss").mean()),
                "brier_minFDE": float(self.column(f"{prefix}_brier").mean()),
            }

        de, counted = self.column("lat_de"), self.column("lat_counted")
        lateral = {}
        for j, s in enumerate(LATERAL_ARC_LENGTHS_M):
            c = int(counted[:, j].sum())
            lateral[str(s)] = [float(de[counted[:, j], j].mean()) if c else None, c]
        return {"num_scenes": self.num_scenes, f"K{self.k}": block("k"), "K1": block("1"), "lateral_DE": lateral}
