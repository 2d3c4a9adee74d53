"""Longitudinal MCG predictor (paper §4.2): goals along a path, conditioned on that path.

Goal candidates are the M waypoints of a lateral path (anchor + offset). Each is encoded,
refined by MCG with the path's embedding E'_P,k as context, and scored with an offset. The
goal-only (TNT-like) variant reuses it with lane-centreline points as candidates and the
scene embedding as context.
"""

from __future__ import annotations

import torch
from torch import nn

from pih.layers import MCG, MLP, waypoint_inputs
from pih.layers.chunks import chunked_tuple, rows_per_chunk
from pih.layers.mlp import linear


class LongitudinalPredictor(nn.Module):
    """(context [N, H], candidates [N, G, 2], arc fraction [N, G], valid [N, G]) ->
    logits [N, G], offsets [N, G, 2], refined goal embeddings E'_g [N, G, H]."""

    def __init__(self, hidden: int, mcg_blocks: int) -> None:
        super().__init__()
        self.hidden = hidden
        first, second = nn.Linear(3, hidden), nn.Linear(hidden, hidden)
        self.goal_encoder = nn.Sequential(first, nn.ReLU(inplace=True), second)
        self._goal_linears = (first, second)  # called functionally (pih.layers.mlp.linear)
        self.fusion = MCG(hidden, mcg_blocks)
        self.head = MLP(hidden, hidden, 3)

    def forward(self, context: torch.Tensor, candidates: torch.Tensor, arc_frac: torch.Tensor, valid: torch.Tensor):
        # Rows (paths) are independent: inference runs encoder, MCG and head per cache-sized chunk.
        per = rows_per_chunk(candidates.shape[-2] * self.hidden)
        return chunked_tuple(self._rows, per, context, candidates, arc_frac, valid)

    def _rows(self, context: torch.Tensor, candidates: torch.Tensor, arc_frac: torch.Tensor, valid: torch.Tensor):
        first, second = self._goal_linears
        h = linear(waypoint_inputs(candidates, arc_frac), first.weight, first.bias).relu_()  # [N, G, H]
        e_g = linear(h, second.weight, second.bias)  # [N, G, H]
        _, e_g2 = self.fusion(context, e_g, valid)
        out = self.head(e_g2)
        logits = out[..., 0].masked_fill(~valid, float("-inf"))
        return logits, out[..., 1:], e_g2
