"""The attention blocks against torch's reference layers (post-norm, ReLU, no dropout)."""

from __future__ import annotations

import torch
from torch import nn

from teamhoi.nn.backbone import AttentionBlock, TeamBackbone

torch.set_num_threads(1)


def _copy_into_torch(block: AttentionBlock, ref_attn: nn.MultiheadAttention) -> None:
    with torch.no_grad():
        a = block.attn
        ref_attn.in_proj_weight.copy_(torch.cat([a.q.weight, a.k.weight, a.v.weight]))
        ref_attn.in_proj_bias.copy_(torch.cat([a.q.bias, a.k.bias, a.v.bias]))
        ref_attn.out_proj.weight.copy_(a.out.weight)
        ref_attn.out_proj.bias.copy_(a.out.bias)


def test_self_attention_block_matches_torch_encoder_layer():
    torch.manual_seed(0)
    block = AttentionBlock(64, 2, 512)
    ref = nn.TransformerEncoderLayer(64, 2, 512, dropout=0.0, activation="relu", batch_first=True, norm_first=False)
    _copy_into_torch(block, ref.self_attn)
    with torch.no_grad():
        ref.linear1.weight.copy_(block.ffn[0].weight)
        ref.linear1.bias.copy_(block.ffn[0].bias)
        ref.linear2.weight.copy_(block.ffn[2].weight)
        ref.linear2.bias.copy_(block.ffn[2].bias)
        ref.norm1.load_state_dict(block.norm1.state_dict())
        ref.norm2.load_state_dict(block.norm2.state_dict())
    ref.eval()
    x = torch.randn(5, 4, 64)
    with torch.no_grad():
        torch.testing.assert_close(block(x, x), ref(x), rtol=1e-5, atol=1e-5)


def test_cross_attention_with_mask_matches_torch_mha():
    torch.manual_seed(1)
    block = AttentionBlock(64, 2, 512)
    ref = nn.MultiheadAttention(64, 2, batch_first=True)
    _copy_into_torch(block, ref)
    q, kv = torch.randn(3, 4, 64), torch.randn(3, 6, 64)
    valid = torch.tensor([[1, 1, 0, 0, 0, 0], [1, 1, 1, 1, 1, 1], [1, 0, 1, 0, 1, 0]], dtype=torch.bool)
    with torch.no_grad():
        ours = block.attn(q, kv, valid)
        theirs, _ = ref(q, kv, kv, key_padding_mask=~valid, need_weights=False)
    torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-5)


def test_backbone_layer_order_and_all_masked_rows():
    bb = TeamBackbone(("S", "C", "S", "C", "S", "C"), teammate_padding="mask")
    x, tm = torch.randn(2, 4, 64), torch.randn(2, 3, 64)
    mask = torch.tensor([[False, False, False], [True, False, True]])
    y = bb(x, tm, mask)
    assert torch.isfinite(y).all()
    # row 0 has no teammate: equal to running the self-attention layers alone
    s_only = x[:1]
    for kind, block in zip(bb.kinds, bb.blocks):
        if kind == "S":
            s_only = block(s_only, s_only)
    torch.testing.assert_close(y[:1], s_only, rtol=0, atol=1e-6)


def test_first_token_only_equals_the_full_output_sliced():
    """The heads read only the action token; the pruned last layer must give its output
    exactly as the full backbone does, in every layout, with gradients to the same leaves."""
    torch.manual_seed(2)
    cases = [
        (("S", "C", "S", "C", "S", "C"), "mask", 3),
        (("S", "C"), "mask", 5),
        (("S", "C"), "zero", 7),
        (("S", "C", "S"), "mask", 2),  # last block S
        (("S", "S", "S"), "zero", 0),  # CooHOI*: no teammate tokens
        (("S", "C"), "mask", 0),  # M = 0: the cross blocks are skipped
    ]
    for kinds, padding, m in cases:
        bb = TeamBackbone(kinds, dim=32, heads=2, ffn_dim=64, teammate_padding=padding)
        x = torch.randn(6, 4, 32, requires_grad=True)
        tm = torch.randn(6, m, 32, requires_grad=True) if m else None
        mask = None
        if m and padding == "mask":
            mask = torch.rand(6, m) > 0.4
            mask[0] = False  # an agent without teammates
            mask[1, 0] = True
        full = bb(x, tm, mask)
        first = bb(x, tm, mask, first_token_only=True)
        assert first.shape == (6, 1, 32), (kinds, first.shape)
        torch.testing.assert_close(first, full[:, :1], rtol=1e-5, atol=1e-6)
        g_full = torch.autograd.grad(full[:, 0].sum(), [x] + ([tm] if m else []))
        g_first = torch.autograd.grad(first[:, 0].sum(), [x] + ([tm] if m else []))
        for a, b in zip(g_full, g_first):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
