"""pih.layers.mlp: the functional linear layer (bias added in place at inference) and the MLP."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import pih.layers.mlp as mlp_module
from pih.layers.mlp import MLP, linear


@pytest.mark.parametrize("shape", [(7, 5), (3, 4, 5), (0, 5)])
@pytest.mark.parametrize("scale", [1.0, 0.25])
def test_linear_equals_f_linear_of_the_scaled_input_with_and_without_autograd(shape, scale):
    torch.manual_seed(0)
    lin = nn.Linear(5, 6)
    x = torch.randn(*shape)
    ref = F.linear(scale * x, lin.weight, lin.bias)
    with torch.inference_mode():
        fast = linear(x, lin.weight, lin.bias, scale)
    assert fast.shape == ref.shape == (*shape[:-1], 6)
    torch.testing.assert_close(fast, ref, rtol=1e-6, atol=1e-6)
    x.requires_grad_(True)
    out = linear(x, lin.weight, lin.bias, scale)
    out.sum().backward()
    torch.testing.assert_close(out.detach(), ref.detach(), rtol=1e-6, atol=1e-6)
    assert lin.bias.grad is not None and torch.allclose(lin.bias.grad, torch.full((6,), float(x[..., 0].numel())))
    assert x.grad is not None and torch.allclose(x.grad, scale * lin.weight.sum(0).expand_as(x))


def test_mlp_at_inference_equals_the_module_sequence():
    torch.manual_seed(1)
    mlp = MLP(5, 8, 3)
    x = torch.randn(4, 9, 5)
    with torch.inference_mode():
        torch.testing.assert_close(mlp(x, 0.5), mlp.net(0.5 * x), rtol=1e-5, atol=1e-6)


def _random_norms(mlp: MLP, seed: int) -> None:
    """LayerNorm gains of both signs (the fold flips rows for negative ones) and biases."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for norm in mlp._norms:
            norm.weight.copy_(torch.randn(norm.weight.shape, generator=g))
            norm.bias.copy_(torch.randn(norm.bias.shape, generator=g))


@pytest.mark.parametrize("layers", [2, 3])
@pytest.mark.parametrize("scale", [1.0, 0.3])
def test_folded_layer_norm_on_many_rows_equals_the_module_sequence(layers, scale):
    torch.manual_seed(2)
    mlp = MLP(7, 16, 5, layers=layers)
    _random_norms(mlp, 3)
    assert any(bool((n.weight < 0).any()) for n in mlp._norms)
    x = torch.randn(mlp_rows := mlp_module.FOLD_MIN_ROWS + 3, 7) * 4 + 1  # [N, I], past the threshold
    with torch.inference_mode():
        fast = mlp(x, scale)
        assert mlp._folded is not None and mlp._folded[1] is not None  # the folded path ran
        ref = mlp.net(scale * x)
    assert fast.shape == (mlp_rows, 5)
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=2e-5)


def test_folded_layer_norm_follows_changed_parameters_and_falls_back_on_a_zero_gain():
    torch.manual_seed(4)
    mlp = MLP(4, 8, 3)
    x = torch.randn(mlp_module.FOLD_MIN_ROWS, 4)
    with torch.inference_mode():
        mlp(x)
    with torch.no_grad():
        mlp._linears[0].weight.mul_(-2.0)  # in place: the cache must notice
        mlp._norms[0].bias.add_(0.5)
    with torch.inference_mode():
        torch.testing.assert_close(mlp(x), mlp.net(x), rtol=1e-5, atol=2e-5)
    with torch.no_grad():
        mlp._norms[0].weight[3] = 0.0  # the fold would divide by this gain
    with torch.inference_mode():
        out = mlp(x)
        assert mlp._folded is not None and mlp._folded[1] is None  # plain F.layer_norm path
        torch.testing.assert_close(out, mlp.net(x), rtol=1e-5, atol=2e-5)


def test_few_rows_and_training_take_the_plain_layer_norm():
    torch.manual_seed(5)
    mlp = MLP(4, 8, 3)
    with torch.inference_mode():
        mlp(torch.randn(mlp_module.FOLD_MIN_ROWS - 1, 4))
    assert mlp._folded is None  # below the threshold nothing was folded
    x = torch.randn(mlp_module.FOLD_MIN_ROWS * 2, 4)
    out = mlp(x)  # autograd on: F.layer_norm, gradients reach the norm's parameters
    out.sum().backward()
    assert mlp._folded is None and mlp._norms[0].weight.grad is not None
    torch.testing.assert_close(out.detach(), mlp.net(x).detach())
