"""Context gating and the MCG stack: masking and the running-mean rule."""

from __future__ import annotations

import torch

from pih.layers import MCG, ContextGating
from pih.layers.polyline import PolylineEncoder, neighbourhood
from tests.helpers import masked_max, plain_mcg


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
    ctx, state = torch.randn(1, 4), torch.randn(1, 3, 4)
    valid = torch.ones(1, 3, dtype=torch.bool)
    c_ref, s_ref = plain_mcg(mcg, ctx, state, valid)
    c_out, s_out = mcg(ctx, state, valid)
    torch.testing.assert_close(s_out, s_ref)
    torch.testing.assert_close(c_out, c_ref)


def test_inference_path_equals_the_formulas_in_chunks_and_with_masks(monkeypatch):
    """Autograd off, the stack runs in place and in chunks of sets; the result is the same."""
    import pih.layers.chunks as chunks

    monkeypatch.setattr(chunks, "CHUNK_ELEMENTS", 1)  # one set per chunk
    torch.manual_seed(0)
    mcg = MCG(8, 4)
    ctx, state = torch.randn(2, 5, 8), torch.randn(2, 5, 6, 8)
    cases = {
        "ragged": (torch.rand(2, 5, 6) < 0.6) & (torch.arange(6) < 4),  # last two slots padding
        "empty": torch.zeros(2, 5, 6, dtype=torch.bool),
        "uniform": torch.tensor([True, False, True, True, False]).view(1, 5, 1).expand(2, 5, 6),
        "all valid": torch.ones(2, 5, 6, dtype=torch.bool),  # no mask, no empty set to zero
        "no empty set": (torch.rand(2, 5, 6) < 0.5) | (torch.arange(6) == 0),
    }
    cases["ragged, padding far off"] = cases["ragged"]
    for name, valid in cases.items():
        if name.endswith("far off"):
            state = torch.where(valid.unsqueeze(-1), state, torch.full_like(state, 1e6))
        c_ref, s_ref = plain_mcg(mcg, ctx, state, valid)
        before = state.clone()
        with torch.no_grad():
            c_out, s_out = mcg(ctx, state, valid)
            c_only = mcg.fuse_context(ctx, state, valid)
        assert torch.equal(state, before), name  # the caller's states are left as they were
        torch.testing.assert_close(c_out, c_ref, msg=name)
        torch.testing.assert_close(c_only, c_ref, msg=name)
        torch.testing.assert_close(s_out, s_ref, msg=name)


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
