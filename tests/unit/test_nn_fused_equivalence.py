"""The learner's optimised forward / backward (fused q/k/v products, in-place ReLUs, only
real teammates encoded in "mask" mode) equals the plain formulation of spec 7 within 1e-5,
for every team size 1..8 alone and mixed, in both padding modes.

The reference below is the straightforward formulation (one Linear per projection, ReLU out
of place, every teammate slot encoded), kept here and not in the library: it reads the same
parameters as the module under test.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from teamhoi.nn.actor_critic import NetworkConfig, TransformerNet
from teamhoi.nn.tokenizers import mlp

TOL = 1e-5


def ref_mlp(seq: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    for m in seq:
        x = F.relu(x) if isinstance(m, nn.ReLU) else m(x)
    return x


def ref_attention(mha, query, kv, key_valid):
    def split(x):
        B, L, _ = x.shape
        return x.view(B, L, mha.heads, mha.dim // mha.heads).transpose(1, 2)

    q, k, v = split(mha.q(query)), split(mha.k(kv)), split(mha.v(kv))
    mask = None if key_valid is None else key_valid[:, None, None, :]
    y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    B, H, L, Dh = y.shape
    return mha.out(y.transpose(1, 2).reshape(B, L, H * Dh))


def ref_block(block, x, kv, key_valid=None):
    x = block.norm1(x + ref_attention(block.attn, x, kv, key_valid))
    return block.norm2(x + ref_mlp(block.ffn, x))


def ref_backbone(bb, agent, teammates, mask):
    """All four tokens through every block (no first-token shortcut), token 0 returned."""
    x = agent
    ctx = None
    if teammates is not None and teammates.shape[1] > 0:
        if bb.teammate_padding == "zero":
            ctx = (teammates, None, None)
        else:
            has_any = mask.any(dim=1)
            ctx = (teammates, mask | ~has_any[:, None], has_any)
    for kind, block in zip(bb.kinds, bb.blocks):
        if kind == "S":
            x = ref_block(block, x, x)
        elif ctx is not None:
            kv, key_valid, has_any = ctx
            y = ref_block(block, x, kv, key_valid)
            x = y if has_any is None else torch.where(has_any[:, None, None], y, x)
    return x[:, 0]


def ref_net(net: TransformerNet, proprio, obj, goal, teammates, mask, goal_multiplier):
    tok = net.tokenizers
    B = proprio.shape[0]
    agent = torch.stack(
        [
            tok.action_token.expand(B, -1),
            ref_mlp(tok.self_mlp, proprio),
            ref_mlp(tok.object_mlp, obj),
            ref_mlp(tok.goal_mlp, goal) * goal_multiplier,
        ],
        dim=1,
    )
    tm = ref_mlp(tok.teammate_mlp, teammates)
    return ref_mlp(net.head, ref_backbone(net.backbone, agent, tm, mask))


def batch(team_sizes, per_size, padding, gen):
    """Agents of several team sizes; "zero": teammates padded to 7 with zeros (the network's
    own padding), "mask": padded to the largest teammate count with a mask."""
    P, M = 31, (7 if padding == "zero" else max(team_sizes) - 1)
    rows, masks = [], []
    for n in team_sizes:
        tm = torch.zeros(per_size, M, 9)
        tm[:, : n - 1] = torch.randn(per_size, n - 1, 9, generator=gen)
        m = torch.zeros(per_size, M, dtype=torch.bool)
        m[:, : n - 1] = True
        rows.append(tm)
        masks.append(m)
    B = per_size * len(team_sizes)
    return (
        torch.randn(B, P, generator=gen),
        torch.randn(B, 201, generator=gen),
        torch.randn(B, 3, generator=gen),
        torch.cat(rows),
        torch.cat(masks),
    )


def grads(net, out, weight):
    net.zero_grad(set_to_none=True)
    (out * weight).sum().backward()
    return {k: p.grad.clone() for k, p in net.named_parameters() if p.grad is not None}


def small_net(padding):
    """Paper token width and heads (d = 64, 2 heads: the fused products' shapes), narrower
    MLPs (test speed)."""
    cfg = NetworkConfig(
        proprio_dim=31,
        action_dim=5,
        teammate_padding=padding,
        max_team_size=8,
        tokenizer_hidden=(32, 16),
        ffn_dim=96,
        head_hidden=(48, 24),
        init="torch",
        tokenizer_final_relu=False,
        obs_norm_parts=["proprio"],
    )
    torch.manual_seed(0)
    net = TransformerNet(cfg, cfg.action_dim)
    net.cfg = cfg
    return net


NETS = {p: small_net(p) for p in ("zero", "mask")}

CASES = (
    [("zero", [n]) for n in range(1, 9)]
    + [("mask", [n]) for n in range(1, 9)]
    + [("zero", list(range(1, 9))), ("mask", list(range(1, 9))), ("mask", [1, 2])]
)


@pytest.mark.parametrize("padding,team_sizes", CASES)
def test_optimised_forward_backward_equals_reference(padding, team_sizes):
    gen = torch.Generator().manual_seed(sum(team_sizes) + len(team_sizes))
    net = NETS[padding]
    cfg = net.cfg
    x = batch(team_sizes, 6, padding, gen)
    weight = torch.randn(x[0].shape[0], cfg.action_dim, generator=gen)

    out = net(*x, 0.7)
    ref = ref_net(net, *x, 0.7)
    assert out.shape == ref.shape
    torch.testing.assert_close(out, ref, rtol=0, atol=TOL)
    g_out, g_ref = grads(net, net(*x, 0.7), weight), grads(net, ref_net(net, *x, 0.7), weight)
    assert set(g_out) == set(g_ref)
    for k in g_ref:
        torch.testing.assert_close(g_out[k], g_ref[k], rtol=0, atol=TOL, msg=k)


def test_checkpoint_keys_unchanged():
    """The fused products read the separate q / k / v parameters: the state-dict layout is the
    one older checkpoints have."""
    net = TransformerNet(
        NetworkConfig(
            proprio_dim=31, action_dim=5, init="torch", tokenizer_final_relu=False, obs_norm_parts=["proprio"]
        ),
        5,
    )
    keys = set(net.state_dict())
    for i in range(6):
        for proj in ("q", "k", "v", "out"):
            assert f"backbone.blocks.{i}.attn.{proj}.weight" in keys and f"backbone.blocks.{i}.attn.{proj}.bias" in keys
    assert not any("qkv" in k for k in keys)


def graph_node_names(out: torch.Tensor) -> set[str]:
    """Names of every autograd node `out` depends on."""
    seen, stack, names = set(), [out.grad_fn], set()
    while stack:
        node = stack.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        names.add(type(node).__name__)
        stack.extend(next_fn for next_fn, _ in node.next_functions)
    return names


@pytest.mark.parametrize("padding", ["zero", "mask"])
def test_no_in_place_op_on_a_view_in_the_network_graph(padding):
    """An in-place ReLU on the view a Linear returns for a 3-D input makes autograd rebase the
    view (CopySlices / AsStridedBackward0: a zero-filled copy of the activation and three more
    copies in backward, 20 % of the paper-sized PPO update); the feed-forward and teammate MLPs
    run on 2-D rows instead (tokenizers.RowwiseSequential)."""
    net = NETS[padding]
    x = batch([2, 3, 8], 4, padding, torch.Generator().manual_seed(1))
    names = graph_node_names(net(*x, 1.0))
    assert "AddmmBackward0" in names
    assert not names & {"CopySlices", "AsStridedBackward0"}, sorted(names)


def test_rowwise_mlp_is_bit_identical_to_sequential_on_3d_input():
    """The same products and ReLUs as nn.Sequential over the same layers, value for value and
    gradient for gradient (torch.equal, not a tolerance): what the learner learns is unchanged."""
    torch.manual_seed(0)
    rowwise = mlp(9, (32, 16), 64)
    plain = nn.Sequential(*rowwise)  # the same Linear modules, applied to the 3-D input
    x = torch.randn(6, 7, 9, requires_grad=True)
    weight = torch.randn(6, 7, 64)
    results = []
    for net in (rowwise, plain):
        net.zero_grad(set_to_none=True)
        x.grad = None
        out = net(x)
        (out * weight).sum().backward()
        results.append((out.detach(), x.grad.clone(), [p.grad.clone() for p in net.parameters()]))
    (out_a, gx_a, gp_a), (out_b, gx_b, gp_b) = results
    assert out_a.shape == (6, 7, 64)
    assert torch.equal(out_a, out_b) and torch.equal(gx_a, gx_b)
    assert all(torch.equal(a, b) for a, b in zip(gp_a, gp_b))
