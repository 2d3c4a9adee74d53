"""Polyline encoder of the spatial encoder: a 1-D convolution over a sequence, masked max pool.

The kernel-3 convolution is written as one linear layer over each point and its two
neighbours (channels last): the same operation as ``nn.Conv1d(in, hidden, 3, padding=1)``,
but a single large matmul without layout copies, which is what a CPU runs fast for the
128 road segments x D points of every scene. The pooled vector then goes through an MLP.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from pih.layers.chunks import chunked, rows_per_chunk
from pih.layers.mlp import MLP, linear


def neighbourhood(x: torch.Tensor) -> torch.Tensor:
    """[..., S, I] -> [..., S, 3I]: each point with its predecessor and successor (zero padded)."""
    padded = F.pad(x, (0, 0, 1, 1))  # [..., S+2, I]
    return torch.cat([padded[..., :-2, :], x, padded[..., 2:, :]], dim=-1)


class PolylineEncoder(nn.Module):
    """[..., S, I] sequences (time steps or road waypoints) with valid [..., S] -> [..., H].

    Invalid points must be zero in ``x`` (the feature builder guarantees it). ``scale`` [I]
    multiplies the input channels; it is folded into the convolution's weight (no pass over x).
    """

    def __init__(self, in_dim: int, hidden: int) -> None:
        super().__init__()
        self.conv = nn.Linear(3 * in_dim, hidden)  # kernel-3 convolution over S
        self.out = MLP(hidden, hidden, hidden)

    def forward(self, x: torch.Tensor, valid: torch.Tensor, scale: torch.Tensor | None = None) -> torch.Tensor:
        # Only sequences with a valid point are encoded (about half the road segments and two
        # thirds of the neighbour slots are padding); an empty one encodes a zero pool, as before.
        lead = valid.shape[:-1]
        xs, vs = x.reshape(-1, *x.shape[-2:]), valid.reshape(-1, valid.shape[-1])  # [N, S, I], [N, S]
        rows = vs.any(-1)  # [N]
        empty = self.out(x.new_zeros(1, self.conv.out_features))  # [1, H]
        out = empty.expand(len(vs), -1)
        if bool(rows.any()):
            keep = torch.nonzero(rows).squeeze(-1)
            weight = self.conv.weight if scale is None else self.conv.weight * scale.repeat(3)
            per = rows_per_chunk(xs.shape[-2] * self.conv.out_features)
            pooled = chunked(lambda xc, vc: self._pool(xc, vc, weight), per, xs[keep], vs[keep])  # [N', H]
            out = out.index_put((keep,), self.out(pooled))
        return out.reshape(*lead, -1)

    def _pool(self, x: torch.Tensor, valid: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """relu(conv) max-pooled over the valid points: [N, S, I] -> [N, H]. Every sequence has
        a valid point and relu is monotone, so the relu is applied after the max (on [N, H])."""
        h = linear(neighbourhood(x), weight, self.conv.bias)  # [N, S, H]
        # An added -max-float bias masks invalid points (a broadcast masked_fill_ is ~10x slower).
        neg = torch.zeros(valid.shape + (1,), dtype=h.dtype, device=h.device)  # [N, S, 1]
        h = h.add_(neg.masked_fill_(~valid.unsqueeze(-1), torch.finfo(h.dtype).min))
        return h.amax(dim=-2).relu()  # [N, H], small: out of place (amax keeps its output)


class PointSetEncoder(nn.Module):
    """PointNet-style encoder of a fixed-length path: per-point linear + ReLU, max over the
    points, then an MLP. [..., M, I] -> [..., H]. (max then ReLU: the same, on M times less.)"""

    def __init__(self, in_dim: int, hidden: int) -> None:
        super().__init__()
        self.point = nn.Linear(in_dim, hidden)
        self.out = MLP(hidden, hidden, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        xs = x.reshape(-1, *x.shape[-2:])  # [N, M, I]
        per = rows_per_chunk(x.shape[-2] * self.point.out_features)
        w, b = self.point.weight, self.point.bias
        pooled = chunked(lambda xc: linear(xc, w, b).amax(dim=-2).relu(), per, xs)  # [N, H]
        return self.out(pooled).reshape(*x.shape[:-2], -1)


#: Path points enter the network in units of 20 m (paths reach ~60 m).
PATH_SCALE_M = 20.0


def waypoint_inputs(points_m: torch.Tensor, arc_frac: torch.Tensor, flag: float | None = None) -> torch.Tensor:
    """[..., M, 2] points -> [..., M, 3 (+1)]: scaled xy, arc-length fraction, optional flag."""
    parts = [points_m / PATH_SCALE_M, arc_frac.expand(points_m.shape[:-1]).unsqueeze(-1)]
    if flag is not None:
        parts.append(torch.full_like(parts[1], flag))
    return torch.cat(parts, dim=-1)
