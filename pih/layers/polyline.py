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

from pih.layers.mlp import MLP


def neighbourhood(x: torch.Tensor) -> torch.Tensor:
    """[..., S, I] -> [..., S, 3I]: each point with its predecessor and successor (zero padded)."""
    padded = F.pad(x, (0, 0, 1, 1))  # [..., S+2, I]
    return torch.cat([padded[..., :-2, :], x, padded[..., 2:, :]], dim=-1)


class PolylineEncoder(nn.Module):
    """[..., S, I] sequences (time steps or road waypoints) with valid [..., S] -> [..., H].

    Invalid points must be zero in ``x`` (the feature builder guarantees it).
    """

    def __init__(self, in_dim: int, hidden: int) -> None:
        super().__init__()
        self.conv = nn.Linear(3 * in_dim, hidden)  # kernel-3 convolution over S
        self.out = MLP(hidden, hidden, hidden)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        # Only sequences with a valid point are encoded (about half the road segments and two
        # thirds of the neighbour slots are padding); an empty one encodes a zero pool, as before.
        lead = valid.shape[:-1]
        xs, vs = x.reshape(-1, *x.shape[-2:]), valid.reshape(-1, valid.shape[-1])  # [N, S, I], [N, S]
        rows = vs.any(-1)  # [N]
        empty = self.out(x.new_zeros(1, self.conv.out_features))  # [1, H]
        out = empty.expand(len(vs), -1)
        if bool(rows.any()):
            keep = torch.nonzero(rows).squeeze(-1)
            h = torch.relu(self.conv(neighbourhood(xs[keep])))  # [N', S, H]
            pooled = h.masked_fill(~vs[keep].unsqueeze(-1), -1e9).amax(dim=-2)  # [N', H]
            out = out.index_put((keep,), self.out(pooled))
        return out.reshape(*lead, -1)


class PointSetEncoder(nn.Module):
    """PointNet-style encoder of a fixed-length path: per-point linear + ReLU, max over the
    points, then an MLP. [..., M, I] -> [..., H]."""

    def __init__(self, in_dim: int, hidden: int) -> None:
        super().__init__()
        self.point = nn.Linear(in_dim, hidden)
        self.out = MLP(hidden, hidden, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(torch.relu(self.point(x)).amax(dim=-2))


#: Path points enter the network in units of 20 m (paths reach ~60 m).
PATH_SCALE_M = 20.0


def waypoint_inputs(points_m: torch.Tensor, arc_frac: torch.Tensor, flag: float | None = None) -> torch.Tensor:
    """[..., M, 2] points -> [..., M, 3 (+1)]: scaled xy, arc-length fraction, optional flag."""
    parts = [points_m / PATH_SCALE_M, arc_frac.expand(points_m.shape[:-1]).unsqueeze(-1)]
    if flag is not None:
        parts.append(torch.full_like(parts[1], flag))
    return torch.cat(parts, dim=-1)
