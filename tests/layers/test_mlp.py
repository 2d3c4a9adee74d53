"""pih.layers.mlp: the functional linear layer (bias added in place at inference) and the MLP."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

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
