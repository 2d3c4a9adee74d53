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
    min_d2 = ((x - x[bi, first].unsqueeze(1)) ** 2).sum(-1)  # [B, N]
    for j in range(1, k):
        score = (min_d2 * (w + 1e-6)).masked_fill(~valid, -1.0)
        nxt = score.argmax(-1)
        centres_idx[:, j] = nxt
        min_d2 = torch.minimum(min_d2, ((x - x[bi, nxt].unsqueeze(1)) ** 2).sum(-1))
    centres = x[bi.unsqueeze(1), centres_idx]  # [B, K, F*2]
    n_valid = valid.sum(-1)  # [B]
    # With fewer valid inputs than K, repeated seeds collapse: keep only distinct ones.
    centre_ok = torch.arange(k, device=x.device).unsqueeze(0) < n_valid.unsqueeze(1)  # [B, K]
    for _ in range(iterations):
        d2 = torch.cdist(x, centres) ** 2  # [B, N, K]
        d2 = d2.masked_fill(~centre_ok.unsqueeze(1), float("inf"))
        assign = d2.argmin(-1)  # [B, N]
        onehot = torch.nn.functional.one_hot(assign, k).to(x.dtype) * valid.unsqueeze(-1)  # [B, N, K]
        count = onehot.sum(1)  # [B, K]
        means = torch.einsum("bnk,bnd->bkd", onehot, x) / count.clamp(min=1).unsqueeze(-1)
        centres = torch.where(count.unsqueeze(-1) > 0, means, centres)
    d2 = (torch.cdist(x, centres) ** 2).masked_fill(~centre_ok.unsqueeze(1), float("inf"))
    assign = d2.argmin(-1)
    onehot = torch.nn.functional.one_hot(assign, k).to(x.dtype) * valid.unsqueeze(-1)
    count = onehot.sum(1)
    means = torch.einsum("bnk,bnd->bkd", onehot, x) / count.clamp(min=1).unsqueeze(-1)
    scores = torch.einsum("bnk,bn->bk", onehot, w)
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
