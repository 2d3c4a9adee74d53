"""Trajectory selector (paper §4.3): L̄·M̄ weighted trajectories -> K-means -> K modes and scores.

Vectorised over the batch in torch (it runs on every click in the viewer). Initialisation is
deterministic: the most probable trajectory, then greedily the one maximising
weight * squared distance to the chosen centres; then Lloyd iterations with plain means
(the paper averages the members of each cluster). A cluster's score is the sum of its
members' joint probabilities; scores are renormalised.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class Selection:
    """trajectories [B, K, F, 2]; scores [B, K] (sum 1 over valid modes); valid [B, K];
    assignment [B, N] cluster of each input trajectory (-1 for invalid inputs)."""

    trajectories: torch.Tensor
    scores: torch.Tensor
    valid: torch.Tensor
    assignment: torch.Tensor


def _sq_dist(x: torch.Tensor, x_sq: torch.Tensor, centres: torch.Tensor, no_centre: torch.Tensor) -> torch.Tensor:
    """Squared distances [B, N, K] of points ``x`` [B, N, D] (``x_sq`` [B, N, 1] their squared
    norms) to ``centres`` [B, K, D], as |x|^2 + |c|^2 - 2 x.c in one batched matmul (what
    ``cdist`` does for sets this size, without its concatenations and square root); +inf to the
    centres where ``no_centre`` [B, 1, K] (set on the [B, 1, K] norms, not on the [B, N, K] result)."""
    c_sq = centres.square().sum(-1).unsqueeze(1).masked_fill_(no_centre, float("inf"))  # [B, 1, K]
    return torch.baddbmm(x_sq + c_sq, x, centres.transpose(1, 2), alpha=-2.0).clamp_min_(0.0)


def _nearest(d2: torch.Tensor) -> torch.Tensor:
    """Index of the nearest centre [B, N] from distances [B, N, K]; the first on ties, as
    ``argmin`` (``min`` with indices runs ~4x faster than ``argmin`` over a last axis this short)."""
    return d2.min(-1).indices


def _members(assign: torch.Tensor, valid: torch.Tensor, k: int, dtype: torch.dtype) -> torch.Tensor:
    """One-hot cluster membership [B, N, K] of the valid inputs (``assign`` [B, N])."""
    return ((assign.unsqueeze(-1) == torch.arange(k, device=assign.device)) & valid.unsqueeze(-1)).to(dtype)


def select_trajectories(
    trajs: torch.Tensor, weights: torch.Tensor, valid: torch.Tensor, k: int, iterations: int = 8
) -> Selection:
    """K-means of ``trajs`` [B, N, F, 2] with ``weights`` [B, N] and ``valid`` [B, N]."""
    b, n, f, _ = trajs.shape
    x = trajs.reshape(b, n, f * 2)  # [B, N, F*2]
    w = torch.where(valid, weights, torch.zeros_like(weights))
    bi = torch.arange(b, device=x.device)
    # Deterministic greedy seeding.
    centres_idx = torch.zeros(b, k, dtype=torch.long, device=x.device)
    first = w.masked_fill(~valid, -1.0).argmax(-1)
    centres_idx[:, 0] = first
    min_d2 = (x - x[bi, first].unsqueeze(1)).square_().sum(-1)  # [B, N]
    w_eps, invalid = w + 1e-6, ~valid
    for j in range(1, k):
        nxt = (min_d2 * w_eps).masked_fill_(invalid, -1.0).argmax(-1)
        centres_idx[:, j] = nxt
        min_d2 = torch.minimum(min_d2, (x - x[bi, nxt].unsqueeze(1)).square_().sum(-1))
    centres = x[bi.unsqueeze(1), centres_idx]  # [B, K, F*2]
    n_valid = valid.sum(-1)  # [B]
    # With fewer valid inputs than K, repeated seeds collapse: keep only distinct ones.
    centre_ok = torch.arange(k, device=x.device).unsqueeze(0) < n_valid.unsqueeze(1)  # [B, K]
    no_centre = ~centre_ok.unsqueeze(1)  # [B, 1, K]
    x_sq = x.square().sum(-1, keepdim=True)  # [B, N, 1]
    for _ in range(iterations):
        assign = _nearest(_sq_dist(x, x_sq, centres, no_centre))  # [B, N]
        onehot = _members(assign, valid, k, x.dtype)  # [B, N, K]
        count = onehot.sum(1)  # [B, K]
        means = torch.bmm(onehot.transpose(1, 2), x) / count.clamp(min=1).unsqueeze(-1)  # [B, K, F*2]
        centres = torch.where(count.unsqueeze(-1) > 0, means, centres)
    assign = _nearest(_sq_dist(x, x_sq, centres, no_centre))
    onehot = _members(assign, valid, k, x.dtype)
    count = onehot.sum(1)
    means = torch.bmm(onehot.transpose(1, 2), x) / count.clamp(min=1).unsqueeze(-1)
    scores = (onehot * w.unsqueeze(-1)).sum(1)  # [B, K]
    mode_valid = count > 0
    scores = scores / scores.sum(-1, keepdim=True).clamp(min=1e-12)
    # Order modes by score, best first.
    order = scores.masked_fill(~mode_valid, -1.0).argsort(-1, descending=True)
    inv = order.argsort(-1)
    out = means[bi.unsqueeze(1), order].reshape(b, k, f, 2)
    out_scores = scores[bi.unsqueeze(1), order]
    out_valid = mode_valid[bi.unsqueeze(1), order]
    new_assign = torch.gather(inv, 1, assign).masked_fill(~valid, -1)
    return Selection(trajectories=out, scores=out_scores, valid=out_valid, assignment=new_assign)
