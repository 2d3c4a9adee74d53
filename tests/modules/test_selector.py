"""Trajectory selector: clusters, cluster means, score sums, masks."""

from __future__ import annotations

import torch

from pih.modules.selector import select_trajectories


def test_two_obvious_clusters_with_mean_and_summed_scores():
    base = torch.stack([torch.arange(1, 31.0), torch.zeros(30)], -1)
    left = [base + torch.tensor([0.0, 10.0 + d]) for d in (0.0, 0.2, 0.4)]
    right = [base + torch.tensor([0.0, -10.0 + d]) for d in (0.0, 0.2)]
    trajs = torch.stack(left + right)[None]  # [1, 5, 30, 2]
    w = torch.tensor([[0.1, 0.2, 0.1, 0.3, 0.3]])
    sel = select_trajectories(trajs, w, torch.ones(1, 5, dtype=torch.bool), k=2)
    assert sel.valid.all()
    # Right cluster has more probability mass (0.6 vs 0.4): it comes first.
    torch.testing.assert_close(sel.scores, torch.tensor([[0.6, 0.4]]))
    torch.testing.assert_close(sel.trajectories[0, 0], torch.stack(right).mean(0))
    torch.testing.assert_close(sel.trajectories[0, 1], torch.stack(left).mean(0))
    assert sel.assignment.tolist() == [[1, 1, 1, 0, 0]]


def test_fewer_inputs_than_modes_and_invalid_inputs():
    trajs = torch.randn(2, 4, 30, 2)
    valid = torch.tensor([[True, True, False, False], [True, True, True, True]])
    sel = select_trajectories(trajs, torch.full((2, 4), 0.25), valid, k=3)
    assert sel.valid[0].sum() == 2 and sel.valid[1].sum() == 3
    assert sel.assignment[0, 2:].tolist() == [-1, -1]
    torch.testing.assert_close(sel.scores.sum(-1), torch.ones(2))
    assert (sel.scores[0][~sel.valid[0]] == 0).all()


def test_deterministic():
    torch.manual_seed(1)
    trajs, w = torch.randn(3, 48, 30, 2), torch.rand(3, 48)
    v = torch.ones(3, 48, dtype=torch.bool)
    a, b = select_trajectories(trajs, w, v, 6), select_trajectories(trajs, w, v, 6)
    torch.testing.assert_close(a.trajectories, b.trajectories)


def _cdist_kmeans(trajs, weights, valid, k, iterations=8):
    """The selector's Lloyd iterations written with cdist and one_hot (the plain formulas)."""
    b, n, f, _ = trajs.shape
    x = trajs.reshape(b, n, f * 2)
    w = torch.where(valid, weights, torch.zeros_like(weights))
    bi = torch.arange(b)
    idx = torch.zeros(b, k, dtype=torch.long)
    idx[:, 0] = w.masked_fill(~valid, -1.0).argmax(-1)
    min_d2 = ((x - x[bi, idx[:, 0]].unsqueeze(1)) ** 2).sum(-1)
    for j in range(1, k):
        idx[:, j] = (min_d2 * (w + 1e-6)).masked_fill(~valid, -1.0).argmax(-1)
        min_d2 = torch.minimum(min_d2, ((x - x[bi, idx[:, j]].unsqueeze(1)) ** 2).sum(-1))
    centres = x[bi.unsqueeze(1), idx]
    ok = torch.arange(k).unsqueeze(0) < valid.sum(-1).unsqueeze(1)
    for it in range(iterations + 1):
        assign = (torch.cdist(x, centres) ** 2).masked_fill(~ok.unsqueeze(1), float("inf")).argmin(-1)
        onehot = torch.nn.functional.one_hot(assign, k).to(x.dtype) * valid.unsqueeze(-1)
        count = onehot.sum(1)
        means = torch.einsum("bnk,bnd->bkd", onehot, x) / count.clamp(min=1).unsqueeze(-1)
        if it < iterations:
            centres = torch.where(count.unsqueeze(-1) > 0, means, centres)
    return assign.masked_fill(~valid, -1), means, torch.einsum("bnk,bn->bk", onehot, w)


def test_matches_the_cdist_formulation():
    torch.manual_seed(3)
    trajs = torch.randn(16, 48, 30, 2).cumsum(2)
    w, valid = torch.rand(16, 48), torch.rand(16, 48) < 0.8
    sel = select_trajectories(trajs, w, valid, 6)
    assign, means, scores = _cdist_kmeans(trajs, w, valid, 6)
    # The selector orders modes by score: map its clusters back through the assignment.
    for i in range(16):
        for c in range(6):
            members = assign[i] == c
            if members.any():
                (mode,) = set(sel.assignment[i][members].tolist())
                torch.testing.assert_close(sel.trajectories[i, mode].reshape(-1), means[i, c])
    torch.testing.assert_close(sel.scores.sum(-1), torch.ones(16))
    torch.testing.assert_close(sel.scores.sort(-1).values, (scores / scores.sum(-1, keepdim=True)).sort(-1).values)


def test_a_tie_goes_to_the_first_centre():
    """Inputs exactly halfway between two clusters join the lower-numbered one (argmin's rule),
    and inputs copied exactly (distance 0 to two equal centres) are not split between them."""
    line = torch.stack([torch.arange(1, 31.0), torch.zeros(30)], -1)  # [30, 2]
    up, down = line + torch.tensor([0.0, 2.0]), line - torch.tensor([0.0, 2.0])
    # Centres seed at the heaviest input (up), then at the farthest weighted one (down).
    trajs = torch.stack([up, down, line])[None]  # [1, 3, 30, 2]; the middle is 2 m from both
    w = torch.tensor([[0.5, 0.4, 0.1]])
    sel = select_trajectories(trajs, w, torch.ones(1, 3, dtype=torch.bool), k=2, iterations=0)
    a = sel.assignment[0].tolist()
    assert a[2] == a[0] != a[1]  # the tie went to cluster 0 (seeded at "up")
    torch.testing.assert_close(sel.trajectories[0, 0], (up + line) / 2)
    # Two identical inputs and k = 2: both seeds are the same point; all members land on the first.
    same = torch.stack([line, line])[None]
    sel = select_trajectories(same, torch.tensor([[0.6, 0.4]]), torch.ones(1, 2, dtype=torch.bool), k=2)
    assert sel.valid[0].tolist() == [True, False] and sel.scores[0, 0] == 1.0
