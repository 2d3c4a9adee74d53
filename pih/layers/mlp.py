"""The multi-layer perceptron used everywhere (Linear -> LayerNorm -> ReLU, linear output)."""

from __future__ import annotations

import torch
from torch import nn


class MLP(nn.Module):
    """``layers`` linear layers; hidden ones followed by LayerNorm and ReLU, the last one plain."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int, layers: int = 2) -> None:
        super().__init__()
        dims = [in_dim] + [hidden_dim] * (layers - 1) + [out_dim]
        mods: list[nn.Module] = []
        for i in range(layers):
            mods.append(nn.Linear(dims[i], dims[i + 1]))
            if i < layers - 1:
                mods += [nn.LayerNorm(dims[i + 1]), nn.ReLU(inplace=True)]
        self.net = nn.Sequential(*mods)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)
