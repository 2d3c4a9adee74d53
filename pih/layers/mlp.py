"""The multi-layer perceptron used everywhere (Linear -> LayerNorm -> ReLU, linear output)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def scaled_linear(x: torch.Tensor, lin: nn.Linear, scale: float = 1.0) -> torch.Tensor:
    """``lin(scale * x)`` with the scale folded into the matmul (no extra pass over ``x``).
    [..., I] -> [..., O]."""
    return linear(x, lin.weight, lin.bias, scale)


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """``F.linear(scale * x, weight, bias)``: [..., I] -> [..., O]. With autograd off the bias is
    added in place to a bias-free matmul's output, while it is still in the cache (addmm first
    copies the broadcast bias into its fresh output, a pass over cold memory)."""
    if not torch.is_grad_enabled():
        x2 = x.reshape(-1, x.shape[-1])  # [N, I]
        out = torch.mm(x2, weight.t())  # [N, O]
        out = out.add_(bias) if scale == 1.0 else torch.add(bias, out, alpha=scale, out=out)
        return out.view(*x.shape[:-1], weight.shape[0])
    if scale == 1.0:
        return F.linear(x, weight, bias)
    x2 = x.reshape(-1, x.shape[-1])  # [N, I]
    out = torch.addmm(bias, x2, weight.t(), alpha=scale)  # [N, O]
    return out.view(*x.shape[:-1], weight.shape[0])


class MLP(nn.Module):
    """``layers`` linear layers; hidden ones followed by LayerNorm and ReLU, the last one plain.

    ``forward(x, scale)`` computes ``MLP(scale * x)``; the layers are called functionally (the
    same parameters and state_dict keys as the ``nn.Sequential``), ReLU in place on the fresh
    LayerNorm output, which saves module dispatch and one tensor per hidden layer.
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

    def forward(self, x: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
        h = scaled_linear(x, self._linears[0], scale)
        for norm, lin in zip(self._norms, self._linears[1:]):
            h = F.layer_norm(h, norm.normalized_shape, norm.weight, norm.bias, norm.eps).relu_()
            h = linear(h, lin.weight, lin.bias)
        return h
