"""The multi-layer perceptron used everywhere (Linear -> LayerNorm -> ReLU, linear output)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

#: Rows from which inference takes the folded LayerNorm (below it the few extra [N, 1] ops of
#: the folded form cost more than the pass they save).
FOLD_MIN_ROWS = 512


def scaled_linear(x: torch.Tensor, lin: nn.Linear, scale: float = 1.0) -> torch.Tensor:
    """``lin(scale * x)`` with the scale folded into the matmul (no extra pass over ``x``).
    [..., I] -> [..., O]."""
    return linear(x, lin.weight, lin.bias, scale)


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """``F.linear(scale * x, weight, bias)``: [..., I] -> [..., O]. With autograd off the bias is
    added in place to a bias-free matmul's output, while it is still in the cache (addmm first
    copies the broadcast bias into its fresh output, a pass over cold memory)."""
    if not torch.is_grad_enabled():
        # One bias-free F.linear (its reshapes and transpose run inside ATen, not as Python
        # calls: a few microseconds each, ~200 linears a batch), then the bias in place.
        out = F.linear(x, weight)  # [..., O]
        return out.add_(bias) if scale == 1.0 else torch.add(bias, out, alpha=scale, out=out)
    if scale == 1.0:
        return F.linear(x, weight, bias)
    x2 = x.reshape(-1, x.shape[-1])  # [N, I]
    out = torch.addmm(bias, x2, weight.t(), alpha=scale)  # [N, O]
    return out.view(*x.shape[:-1], weight.shape[0])


def fold_layer_norms(
    linears: list[nn.Linear], norms: list[nn.LayerNorm]
) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, float]] | None:
    """Linear -> LayerNorm -> ReLU stacks rewritten so that each norm is one row-norm and one
    ``addcmul``: per layer (weight, bias, shift, h_eps) with

        relu(LN(W x + b)) = c * relu(h' * rsqrt(|h'|^2 + h_eps) + shift),   h' = W' x + b',

    W' = sign(g) * (W - mean over outputs) (the centring and the gain's sign folded into the
    rows), c = |g| * sqrt(H) folded into the next layer's columns, shift = beta / c. The last
    layer has shift None. None when a gain is zero (its shift would divide by zero)."""
    out: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, float]] = []
    col = None
    for i, lin in enumerate(linears):
        w, b = lin.weight.detach(), lin.bias.detach()
        if col is not None:
            w = w * col  # [O, I] columns scaled by the previous layer's c
        if i == len(norms):
            out.append((w.contiguous(), b.clone(), None, 0.0))
            break
        norm = norms[i]
        if norm.weight is None or norm.bias is None:
            return None
        g, beta = norm.weight.detach(), norm.bias.detach()
        if bool((g == 0).any()):
            return None
        sign = torch.where(g < 0, -1.0, 1.0).to(w.dtype)  # [O]
        h = w.shape[0]
        w = (w - w.mean(0, keepdim=True)) * sign.unsqueeze(-1)
        b = (b - b.mean()) * sign
        col = g.abs() * math.sqrt(h)
        out.append((w.contiguous(), b.contiguous(), (beta / col).contiguous(), h * float(norm.eps)))
    return out


class MLP(nn.Module):
    """``layers`` linear layers; hidden ones followed by LayerNorm and ReLU, the last one plain.

    ``forward(x, scale)`` computes ``MLP(scale * x)``; the layers are called functionally (the
    same parameters and state_dict keys as the ``nn.Sequential``), ReLU in place on the fresh
    LayerNorm output, which saves module dispatch and one tensor per hidden layer. Inference on
    many rows runs the folded form of :func:`fold_layer_norms` (one pass fewer per norm than
    ``F.layer_norm`` and ReLU at H = 64): a cache of the parameters, rebuilt when any of them
    changes (load_state_dict, an optimiser step, a move); threads that race rebuild the same values.
    """

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int, layers: int = 2) -> None:
        super().__init__()
        dims = [in_dim] + [hidden_dim] * (layers - 1) + [out_dim]
        mods: list[nn.Module] = []
        for i in range(layers):
            mods.append(nn.Linear(dims[i], dims[i + 1]))
            if i < layers - 1:
                mods += [nn.LayerNorm(dims[i + 1]), nn.ReLU(inplace=True)]
        self.net = nn.Sequential(*mods)
        self._linears = [m for m in mods if isinstance(m, nn.Linear)]
        self._norms = [m for m in mods if isinstance(m, nn.LayerNorm)]
        self._folded: tuple[tuple, list | None] | None = None

    def _fold(self) -> list | None:
        key = tuple((p.data_ptr(), p._version, p.dtype, p.device) for p in self.parameters())
        if self._folded is None or self._folded[0] != key:
            self._folded = (key, fold_layer_norms(self._linears, self._norms))
        return self._folded[1]

    def forward(self, x: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
        if not torch.is_grad_enabled() and x.numel() >= FOLD_MIN_ROWS * x.shape[-1]:
            folded = self._fold()
            if folded is not None:
                return self._folded_forward(x, scale, folded)
        h = scaled_linear(x, self._linears[0], scale)
        for norm, lin in zip(self._norms, self._linears[1:]):
            h = F.layer_norm(h, norm.normalized_shape, norm.weight, norm.bias, norm.eps).relu_()
            h = linear(h, lin.weight, lin.bias)
        return h

    @staticmethod
    def _folded_forward(x: torch.Tensor, scale: float, folded: list) -> torch.Tensor:
        h = x
        for i, (w, b, shift, h_eps) in enumerate(folded):
            h = linear(h, w, b, scale if i == 0 else 1.0)
            if shift is not None:
                rstd = torch.linalg.vector_norm(h, dim=-1, keepdim=True).square_().add_(h_eps).rsqrt_()  # [..., 1]
                h = torch.addcmul(shift, h, rstd, out=h).relu_()
        return h
