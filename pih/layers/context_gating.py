"""Context gating (CG) and the multi-context-gating stack MCG_N of MultiPath++ (docs/design.md: Network).

CG(s, c): s'_i = MLP_s(s_i) * MLP_c(c); c' = masked max over i of s'_i.
MCG_N: N CG blocks; the input of block k is the running MEAN of the original input and the
outputs of all earlier blocks (divided by the count k + 1).

Inference (autograd off) runs the same formulas in place and in chunks of sets that stay in
the CPU cache: the stack is memory-bound at H = 64, so each avoided pass over [..., S, H]
counts (see :meth:`MCG.forward`).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from pih.layers.chunks import chunked_tuple, rows_per_chunk
from pih.layers.mlp import MLP


def masked_softmax(logits: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Softmax over the last axis where valid; rows with no valid entry give zeros."""
    probs = torch.softmax(logits.masked_fill(~valid, float("-inf")), dim=-1)
    return torch.nan_to_num(probs, nan=0.0) * valid


def valid_first(state: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sets [..., S, H] with valid [..., S] -> the valid states moved first (in order) and the
    slots past the largest set's count cut off: [..., S', H], [..., S'] (S' >= 1)."""
    s = valid.shape[-1]
    keep = max(int(valid.sum(-1).max()) if valid.numel() else 0, 1)
    if keep >= s:
        return state, valid
    order = torch.argsort((~valid).to(torch.uint8), dim=-1, stable=True)[..., :keep]  # [..., S']
    state = torch.gather(state, -2, order.unsqueeze(-1).expand(*order.shape, state.shape[-1]))
    return state, torch.gather(valid, -1, order)


class ContextGating(nn.Module):
    """One CG block over a set of states [..., S, H] and a context [..., H].

    ``mask_bias`` [..., S, 1] is 0 for valid states and -inf-like for invalid ones, or None when
    every set is all valid or all invalid; ``any_valid`` [..., 1] is 1.0 where the set has a
    valid state, or None when every set has one: the MCG stack computes both once for all its
    blocks. ``scale`` multiplies both inputs (the stack passes running sums and 1 / count; folded
    into the first matmuls).
    """

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.state_mlp = MLP(hidden, hidden, hidden)
        self.context_mlp = MLP(hidden, hidden, hidden)

    def forward(
        self,
        state: torch.Tensor,
        context: torch.Tensor,
        mask_bias: torch.Tensor | None,
        any_valid: torch.Tensor | None,
        scale: float = 1.0,
        mask_state: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(s' [..., S, H], c' [..., H]). ``mask_state`` (inference only): the mask is added to s'
        in place, so invalid states come back at about -1e9 (for a caller that never reads them:
        the valid ones are the same, as the mask is 0 there)."""
        gate = self.context_mlp(context, scale).unsqueeze(-2)  # [..., 1, H]
        gated = self.state_mlp(state, scale)  # [..., S, H]
        # In place on the fresh matmul output when autograd is off (mul would keep a copy).
        gated = gated.mul_(gate) if not torch.is_grad_enabled() else gated * gate
        if mask_bias is None:
            pool = gated
        elif mask_state and not torch.is_grad_enabled():
            pool = gated = gated.add_(mask_bias)
        else:
            pool = gated + mask_bias
        pooled = pool.amax(dim=-2)
        return gated, pooled if any_valid is None else pooled * any_valid


class MCG(nn.Module):
    """MCG_N(context, state) -> (context' [..., H], state' [..., S, H])."""

    def __init__(self, hidden: int, num_blocks: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(ContextGating(hidden) for _ in range(num_blocks))

    def forward(
        self, context: torch.Tensor, state: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        out = self._chunked(context, state, valid, need_state=True)
        assert out[1] is not None
        return out[0], out[1]

    def fuse_context(self, context: torch.Tensor, state: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Only context' (the encoders drop state'): the last block's state update is skipped,
        and the padding states, which context' does not depend on, are dropped first."""
        state, valid = valid_first(state, valid)
        return self._chunked(context, state, valid, need_state=False)[0]

    def _chunked(
        self, context: torch.Tensor, state: torch.Tensor, valid: torch.Tensor, need_state: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Inference runs the sets (independent of each other) in cache-sized chunks."""
        lead, (s, h) = state.shape[:-2], state.shape[-2:]
        rows = math.prod(lead)
        ctx, st, va = context.reshape(rows, h), state.reshape(rows, s, h), valid.reshape(rows, s)  # [R, (S,) H]
        c_out, s_out = chunked_tuple(lambda c, x, v: self._run(c, x, v, need_state), rows_per_chunk(s * h), ctx, st, va)
        return c_out.reshape(*lead, h), (None if s_out is None else s_out.reshape(*lead, s, h))

    def _run(
        self, context: torch.Tensor, state: torch.Tensor, valid: torch.Tensor, need_state: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        inplace = not torch.is_grad_enabled()
        any_v = valid.any(-1, keepdim=True)  # [..., 1]
        # Sets that are all valid or all invalid need no mask: any_valid zeroes the empty ones.
        uniform = bool((valid == any_v).all())
        mask_bias = None
        if not uniform:
            # [..., S, 1]; finite so that 0 * max stays 0
            mask_bias = torch.zeros(valid.shape + (1,), dtype=state.dtype, device=state.device)
            mask_bias.masked_fill_(~valid.unsqueeze(-1), -1e9)
        # No empty set (the usual case at inference): nothing to zero, no multiply per block.
        any_valid = None if inplace and bool(any_v.all()) else any_v.to(state.dtype)
        s_sum, c_sum = state, context
        last = len(self.blocks) - 1
        for k, block in enumerate(self.blocks):
            # Block k sees the running means (sum of input and k outputs) / (k + 1). Without
            # need_state no padding state is ever read: its block outputs may carry the mask.
            s_out, c_out = block(s_sum, c_sum, mask_bias, any_valid, scale=1.0 / (k + 1), mask_state=not need_state)
            c_sum = c_sum + c_out
            if k < last or need_state:
                if not inplace:
                    s_sum = s_sum + s_out
                else:
                    # Into the running sum, or at block 0 into the block's fresh output (the
                    # input state is the caller's); a + b is b + a, bit for bit.
                    s_sum = s_sum.add_(s_out) if k > 0 else s_out.add_(s_sum)
        count = len(self.blocks) + 1  # original input plus one output per block
        if not need_state:
            return c_sum / count, None
        # The running sum is this stack's own tensor at inference (block 0 summed into its output).
        return c_sum / count, (s_sum.div_(count) if inplace else s_sum / count)
