"""Deep & Cross Network v2 cross layers: x_{l+1} = x_0 * (W_l x_l + b_l) + x_l."""

from __future__ import annotations

import torch
from torch import nn


class CrossNetwork(nn.Module):
    """``layers`` DCN-v2 cross layers over the last axis (full-rank W_l)."""

    def __init__(self, dim: int, layers: int = 3) -> None:
        super().__init__()
        self.layers = nn.ModuleList(nn.Linear(dim, dim) for _ in range(layers))

    def forward(self, x0: torch.Tensor) -> torch.Tensor:
        x = x0
        for lin in self.layers:
            x = x0 * lin(x) + x
        return x
