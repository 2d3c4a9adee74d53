"""Goal-conditioned trajectory decoder (paper §4.3): MLP([Z_tar; E'_P; E'_g; goal]) -> [F, 2]."""

from __future__ import annotations

import torch
from torch import nn

from pih.layers import MLP, PATH_SCALE_M


class TrajectoryDecoder(nn.Module):
    """Decode one future trajectory [..., F, 2] (agent frame, metres) per (path, goal) pair."""

    ramp: torch.Tensor  # buffer

    def __init__(self, hidden: int, future_steps: int) -> None:
        super().__init__()
        self.f = future_steps
        self.mlp = MLP(3 * hidden + 2, 2 * hidden, future_steps * 2, layers=3)
        # Fraction of the way to the goal at each future step, as a starting shape.
        self.register_buffer(
            "ramp", (torch.arange(future_steps, dtype=torch.float32) + 1) / future_steps, persistent=False
        )

    def forward(
        self, z_tar: torch.Tensor, e_path: torch.Tensor, e_goal: torch.Tensor, goal_xy: torch.Tensor
    ) -> torch.Tensor:
        x = torch.cat([z_tar, e_path, e_goal, goal_xy / PATH_SCALE_M], dim=-1)
        residual = self.mlp(x).reshape(*x.shape[:-1], self.f, 2)
        # Straight-line ramp to the goal plus a learned residual: the last point is pulled to the goal.
        return goal_xy.unsqueeze(-2) * self.ramp.unsqueeze(-1) + residual
