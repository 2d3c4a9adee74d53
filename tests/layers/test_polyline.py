"""The polyline encoder encodes only sequences with a valid point: the result equals the dense
masked formula, padding never changes it, and an empty sequence is the encoding of a zero pool."""

from __future__ import annotations

import torch

from pih.layers.polyline import PolylineEncoder, neighbourhood


def _dense(enc: PolylineEncoder, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    h = torch.relu(enc.conv(neighbourhood(x)))
    h = h.masked_fill(~valid.unsqueeze(-1), -1e9).amax(-2) * valid.any(-1, keepdim=True)
    return enc.out(h)


def test_sparse_encoding_equals_the_dense_formula_values_and_gradients():
    torch.manual_seed(0)
    enc = PolylineEncoder(5, 16)
    valid = torch.rand(3, 40, 8) < 0.6
    valid[:, 25:] = False  # padded segments
    valid[0, 3] = False  # an empty one among valid ones
    x = (torch.randn(3, 40, 8, 5) * valid.unsqueeze(-1)).requires_grad_(True)
    a = _dense(enc, x, valid)
    (ga,) = torch.autograd.grad(a.square().sum(), x)
    b = enc(x, valid)
    (gb,) = torch.autograd.grad(b.square().sum(), x)
    assert b.shape == (3, 40, 16)
    torch.testing.assert_close(b, a, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(gb, ga, atol=1e-5, rtol=1e-5)
    empty = enc.out(torch.zeros(1, 16))[0]
    torch.testing.assert_close(b[0, 3], empty)
    torch.testing.assert_close(b[2, 30], empty)


def test_more_padding_leaves_the_encoding_unchanged_and_all_empty_works():
    torch.manual_seed(1)
    enc = PolylineEncoder(4, 8)
    valid = torch.rand(2, 6, 5) < 0.7
    x = torch.randn(2, 6, 5, 4) * valid.unsqueeze(-1)
    padded_x = torch.cat([x, torch.zeros(2, 10, 5, 4)], dim=1)
    padded_v = torch.cat([valid, torch.zeros(2, 10, 5, dtype=torch.bool)], dim=1)
    torch.testing.assert_close(enc(padded_x, padded_v)[:, :6], enc(x, valid))
    none = enc(torch.zeros(2, 3, 5, 4), torch.zeros(2, 3, 5, dtype=torch.bool))
    torch.testing.assert_close(none, enc.out(torch.zeros(1, 8)).expand(2, 3, 8))
