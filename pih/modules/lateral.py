"""Hybrid lateral MCG predictor (paper §4.2): a distribution over fixed-distance path anchors.

Anchors [B, L, M, 2] mix road-following candidates (from the map) and free-move K-means
clusters (map-independent). Each anchor is encoded by a per-waypoint layer and a max over
waypoints (``embed``), refined by MCG with the scene embedding as context, and scored with an
offset per waypoint. Free-move anchors are the same for every scene, so the model embeds them
once per batch and broadcasts.
"""

from __future__ import annotations

import torch
from torch import nn

from pih.layers import MCG, MLP, PointSetEncoder, waypoint_inputs
from pih.layers.chunks import chunked_tuple, rows_per_chunk


class LateralPredictor(nn.Module):
    """(Z_tar [B, H], E_P [B, L, H], valid [B, L]) -> logits [B, L], offsets [B, L, M, 2], E'_P [B, L, H]."""

    arc_frac: torch.Tensor  # buffer

    def __init__(self, hidden: int, mcg_blocks: int, num_waypoints: int) -> None:
        super().__init__()
        self.m = num_waypoints
        self.register_buffer(
            "arc_frac", (torch.arange(num_waypoints, dtype=torch.float32) + 1) / num_waypoints, persistent=False
        )
        self.anchor_encoder = PointSetEncoder(4, hidden)
        self.fusion = MCG(hidden, mcg_blocks)
        self.head = MLP(hidden, hidden, 1 + num_waypoints * 2)

    def embed(self, anchors: torch.Tensor, is_road: bool) -> torch.Tensor:
        """E_P [..., H] of anchors [..., M, 2] of one kind (road-following or free-move)."""
        return self.anchor_encoder(waypoint_inputs(anchors, self.arc_frac, 1.0 if is_road else 0.0))

    def forward(self, z_tar: torch.Tensor, e_p: torch.Tensor, valid: torch.Tensor):
        # Scenes are independent: inference runs MCG and head per cache-sized chunk of scenes.
        return chunked_tuple(self._rows, rows_per_chunk(e_p.shape[1] * e_p.shape[2]), z_tar, e_p, valid)

    def _rows(self, z_tar: torch.Tensor, e_p: torch.Tensor, valid: torch.Tensor):
        b, l = e_p.shape[:2]
        _, e_p2 = self.fusion(z_tar, e_p, valid)  # [B, L, H]
        out = self.head(e_p2)
        logits = out[..., 0].masked_fill(~valid, float("-inf"))
        offsets = out[..., 1:].reshape(b, l, self.m, 2)
        return logits, offsets, e_p2
