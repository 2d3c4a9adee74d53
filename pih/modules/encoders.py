"""Scene encoder (paper §4.1): spatial MCG encoder and temporal MCG encoder.

B batch, P neighbours, T observed steps, R road segments, D points per segment, H hidden.
"""

from __future__ import annotations

import torch
from torch import nn

from pih.features import AGENT_FEATURES, ROAD_FEATURES
from pih.layers import MCG, CrossNetwork, PolylineEncoder
from pih.layers.mlp import linear

# Input scaling by channel name (metres, m/s, m/s^2 to order-one numbers).
_AGENT_SCALE = {"x": 20.0, "y": 20.0, "vx": 10.0, "vy": 10.0, "ax": 5.0, "ay": 5.0}
_ROAD_SCALE = {"x": 20.0, "y": 20.0}


def _scale_vector(names: tuple[str, ...], scales: dict[str, float]) -> torch.Tensor:
    return torch.tensor([1.0 / scales.get(n, 1.0) for n in names], dtype=torch.float32)


class SpatialEncoder(nn.Module):
    """1-D conv + max pool per polyline -> C_tar, C_obs, C_road; two MCG fusions -> Z_spat."""

    agent_scale: torch.Tensor  # buffers
    road_scale: torch.Tensor

    def __init__(self, hidden: int, mcg_blocks: int) -> None:
        super().__init__()
        self.register_buffer("agent_scale", _scale_vector(AGENT_FEATURES, _AGENT_SCALE), persistent=False)
        self.register_buffer("road_scale", _scale_vector(ROAD_FEATURES, _ROAD_SCALE), persistent=False)
        self.tar_encoder = PolylineEncoder(len(AGENT_FEATURES), hidden)
        self.obs_encoder = PolylineEncoder(len(AGENT_FEATURES), hidden)
        self.road_encoder = PolylineEncoder(len(ROAD_FEATURES), hidden)
        self.obs_fusion = MCG(hidden, mcg_blocks)
        self.road_fusion = MCG(hidden, mcg_blocks)

    def forward(self, x_tar, x_tar_valid, x_obs, x_obs_valid, x_road, x_road_valid):
        c_tar = self.tar_encoder(x_tar, x_tar_valid, self.agent_scale)  # [B, H]
        c_obs = self.obs_encoder(x_obs, x_obs_valid, self.agent_scale)  # [B, P, H]
        c_road = self.road_encoder(x_road, x_road_valid, self.road_scale)  # [B, R, H]
        c_tar2 = self.obs_fusion.fuse_context(c_tar, c_obs, x_obs_valid.any(-1))
        z_spat = self.road_fusion.fuse_context(c_tar2, c_road, x_road_valid.any(-1))
        return c_tar, z_spat


class TemporalEncoder(nn.Module):
    """DCN-v2 per time step on X_tar and X_obs, max over agents -> S_tar [B, T, H]; MCG -> Z_temp."""

    agent_scale: torch.Tensor  # buffer

    def __init__(self, hidden: int, mcg_blocks: int, cross_layers: int) -> None:
        super().__init__()
        self.register_buffer("agent_scale", _scale_vector(AGENT_FEATURES, _AGENT_SCALE), persistent=False)
        self.cross = CrossNetwork(len(AGENT_FEATURES), cross_layers)
        self.project = nn.Linear(len(AGENT_FEATURES), hidden)
        self.fusion = MCG(hidden, mcg_blocks)

    def forward(self, c_tar, x_tar, x_tar_valid, x_obs, x_obs_valid):
        x = torch.cat([x_tar.unsqueeze(1), x_obs], dim=1)  # [B, 1+P, T, I]
        valid = torch.cat([x_tar_valid.unsqueeze(1), x_obs_valid], dim=1)  # [B, 1+P, T]
        s_tar = self.agent_max(x, valid)  # [B, T, H]
        return self.fusion.fuse_context(c_tar, s_tar, valid.any(1))

    def agent_max(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """S_tar [B, T, H]: max over agents of project(cross(x)) at each step, 0 where no agent is
        valid. Only the valid (agent, step) rows are computed (about a third of the slots are
        real); the max is a scatter into the (batch, step) cells."""
        b, _, t, _ = x.shape
        rows = valid.nonzero()  # [N, 3] (batch, agent, step)
        crossed = self.cross(x[rows[:, 0], rows[:, 1], rows[:, 2]] * self.agent_scale)  # [N, I]
        h = linear(crossed, self.project.weight, self.project.bias)  # [N, H]
        cell = (rows[:, 0] * t + rows[:, 2]).unsqueeze(-1).expand_as(h)  # [N, H] index into [B*T, H]
        neg = torch.finfo(h.dtype).min
        out = h.new_full((b * t, h.shape[-1]), neg).scatter_reduce(0, cell, h, "amax")  # [B*T, H]
        out = out.view(b, t, -1)
        return torch.where(valid.any(1).unsqueeze(-1), out, torch.zeros_like(out))
