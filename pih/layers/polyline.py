"""Polyline encoder of the spatial encoder: a 1-D convolution over a sequence, masked max pool.

One convolution layer (kernel 3) before the pool keeps the road encoder cheap enough for
batch inference on a CPU (128 segments x D points per scene); the pooled vector then goes
through an MLP.
"""

from __future__ import annotations

import torch
from torch import nn

from pih.layers.context_gating import masked_max
from pih.layers.mlp import MLP


class PolylineEncoder(nn.Module):
    """[..., S, I] sequences (time steps or road waypoints) with valid [..., S] -> [..., H]."""

    def __init__(self, in_dim: int, hidden: int, kernel: int = 3) -> None:
        super().__init__()
        self.conv = nn.Conv1d(in_dim, hidden, kernel, padding=kernel // 2)
        self.out = MLP(hidden, hidden, hidden)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        lead, (s, i) = x.shape[:-2], x.shape[-2:]
        flat = (x * valid.unsqueeze(-1)).reshape(-1, s, i).transpose(1, 2)  # [N, I, S]
        h = torch.relu(self.conv(flat)).transpose(1, 2).reshape(*lead, s, -1)  # [..., S, H]
        return self.out(masked_max(h, valid, dim=-2))


class PointSetEncoder(nn.Module):
    """PointNet-style encoder of a fixed-length path: per-point linear + ReLU, max over the
    points, then an MLP. [..., M, I] -> [..., H]."""

    def __init__(self, in_dim: int, hidden: int) -> None:
        super().__init__()
        self.point = nn.Linear(in_dim, hidden)
        self.out = MLP(hidden, hidden, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(torch.relu(self.point(x)).amax(dim=-2))
