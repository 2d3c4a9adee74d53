"""Context gating (CG) and the multi-context-gating stack MCG_N of MultiPath++ (docs/design.md: Network).

CG(s, c): s'_i = MLP_s(s_i) * MLP_c(c); c' = masked max over i of s'_i.
MCG_N: N CG blocks; the input of block k is the running MEAN of the original input and the
outputs of all earlier blocks (divided by the count k + 1).
"""

from __future__ import annotations

import torch
from torch import nn

from pih.layers.mlp import MLP


def masked_max(x: torch.Tensor, valid: torch.Tensor, dim: int) -> torch.Tensor:
    """Max of ``x`` over ``dim`` where ``valid`` (x without its last axis) is True; 0 if none is."""
    neg = torch.finfo(x.dtype).min
    filled = x.masked_fill(~valid.unsqueeze(-1), neg)
    out = filled.amax(dim=dim)
    vdim = dim + 1 if dim < 0 else dim  # valid has no feature axis
    any_valid = valid.any(dim=vdim).unsqueeze(-1)
    return torch.where(any_valid, out, torch.zeros_like(out))


def masked_softmax(logits: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Softmax over the last axis where valid; rows with no valid entry give zeros."""
    probs = torch.softmax(logits.masked_fill(~valid, float("-inf")), dim=-1)
    return torch.nan_to_num(probs, nan=0.0) * valid


class ContextGating(nn.Module):
    """One CG block over a set of states [..., S, H] and a context [..., H].

    ``mask_bias`` [..., S, 1] is 0 for valid states and -inf-like for invalid ones, and
    ``any_valid`` [..., 1] is 1.0 where the set has a valid state: the MCG stack computes both
    once for all its blocks (masked_max spelled out, cheaper at batch 1).
    """

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.state_mlp = MLP(hidden, hidden, hidden)
        self.context_mlp = MLP(hidden, hidden, hidden)

    def forward(
        self, state: torch.Tensor, context: torch.Tensor, mask_bias: torch.Tensor, any_valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        gated = self.state_mlp(state) * self.context_mlp(context).unsqueeze(-2)  # [..., S, H]
        return gated, (gated + mask_bias).amax(dim=-2) * any_valid


class MCG(nn.Module):
    """MCG_N(context, state) -> (context' [..., H], state' [..., S, H])."""

    def __init__(self, hidden: int, num_blocks: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(ContextGating(hidden) for _ in range(num_blocks))

    def forward(
        self, context: torch.Tensor, state: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        s_sum, c_sum = state, context
        s_in, c_in = state, context
        mask_bias = torch.zeros(valid.shape + (1,), dtype=state.dtype, device=state.device).masked_fill(
            ~valid.unsqueeze(-1), -1e9
        )  # [..., S, 1]; finite so that 0 * max stays 0
        any_valid = valid.any(-1, keepdim=True).to(state.dtype)  # [..., 1]
        for k, block in enumerate(self.blocks):
            s_out, c_out = block(s_in, c_in, mask_bias, any_valid)
            s_sum = s_sum + s_out
            c_sum = c_sum + c_out
            count = k + 2  # original input plus k + 1 block outputs
            s_in, c_in = s_sum / count, c_sum / count
        return c_in, s_in
