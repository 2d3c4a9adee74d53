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
