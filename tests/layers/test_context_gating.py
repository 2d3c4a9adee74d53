"""Context gating and the MCG stack: masking and the running-mean rule."""

from __future__ import annotations

import torch

from pih.layers import MCG, ContextGating, masked_max
from pih.layers.polyline import PolylineEncoder, neighbourhood


def test_masked_max_ignores_invalid_and_zeroes_empty_sets():
    x = torch.tensor([[[1.0], [5.0], [3.0]], [[2.0], [9.0], [4.0]]])
    valid = torch.tensor([[True, False, True], [False, False, False]])
    out = masked_max(x, valid, dim=-2)
    assert out.tolist() == [[3.0], [0.0]]


def test_mcg_output_does_not_depend_on_invalid_states():
    torch.manual_seed(0)
    mcg = MCG(8, 3)
    ctx, state = torch.randn(2, 8), torch.randn(2, 5, 8)
    valid = torch.tensor([[True, True, False, True, False], [True] * 5])
    c1, s1 = mcg(ctx, state, valid)
    state2 = state.clone()
    state2[0, 2] = 100.0
    state2[0, 4] = -100.0
    c2, s2 = mcg(ctx, state2, valid)
    torch.testing.assert_close(c1, c2)
    torch.testing.assert_close(s1[0, valid[0]], s2[0, valid[0]])


def test_mcg_input_of_each_block_is_the_running_mean():
    torch.manual_seed(0)
    mcg = MCG(4, 3)
    seen = []
    for block in mcg.blocks:
        block.register_forward_pre_hook(lambda mod, args: seen.append((args[0].clone(), args[1].clone())))
    ctx, state = torch.randn(1, 4), torch.randn(1, 3, 4)
    valid = torch.ones(1, 3, dtype=torch.bool)
    c_out, s_out = mcg(ctx, state, valid)
    outs = []
    bias, any_v = torch.zeros(1, 3, 1), torch.ones(1, 1)
    for k, block in enumerate(mcg.blocks):
        s_in = (state + sum(o[0] for o in outs)) / (k + 1)
        c_in = (ctx + sum(o[1] for o in outs)) / (k + 1)
        torch.testing.assert_close(seen[k][0], s_in)
        torch.testing.assert_close(seen[k][1], c_in)
        outs.append(block(s_in, c_in, bias, any_v))
    torch.testing.assert_close(s_out, (state + sum(o[0] for o in outs)) / 4)
    torch.testing.assert_close(c_out, (ctx + sum(o[1] for o in outs)) / 4)


def test_context_gating_is_a_product_and_a_max():
    torch.manual_seed(0)
    cg = ContextGating(4)
    s, c = torch.randn(1, 3, 4), torch.randn(1, 4)
    gated, pooled = cg(s, c, torch.zeros(1, 3, 1), torch.ones(1, 1))
    torch.testing.assert_close(gated, cg.state_mlp(s) * cg.context_mlp(c).unsqueeze(1))
    torch.testing.assert_close(pooled, gated.amax(1))


def test_polyline_conv_equals_conv1d():
    torch.manual_seed(0)
    enc = PolylineEncoder(3, 5)
    conv = torch.nn.Conv1d(3, 5, 3, padding=1)
    w = conv.weight
    enc.conv.weight.data = torch.cat([w[:, :, 0], w[:, :, 1], w[:, :, 2]], 1)
    enc.conv.bias.data = conv.bias.data
    x = torch.randn(4, 7, 3)
    torch.testing.assert_close(enc.conv(neighbourhood(x)), conv(x.transpose(1, 2)).transpose(1, 2))
