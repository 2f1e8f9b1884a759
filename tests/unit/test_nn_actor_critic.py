"""Actor-critic network (spec 7, 11): invariances, padding modes, n = 1, CooHOI*, weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from teamhoi.nn.actor_critic import (
    ActorCritic,
    NetworkConfig,
    PolicyInput,
    flatten_agent_obs,
    pack_observations,
)

torch.set_num_threads(1)
P, A = 12, 4


def small_cfg(**kw) -> NetworkConfig:
    base = dict(
        proprio_dim=P,
        action_dim=A,
        tokenizer_hidden=(32, 32),
        head_hidden=(64, 32),
        ffn_dim=64,
        init="torch",
        tokenizer_final_relu=False,
        obs_norm_parts=["proprio"],
    )
    base.update(kw)
    return NetworkConfig(**base)


def make_model(seed=0, **kw) -> ActorCritic:
    torch.manual_seed(seed)
    m = ActorCritic(small_cfg(**kw))
    # non-trivial observation statistics so normalisation is exercised
    g = torch.Generator().manual_seed(seed + 1)
    m.update_obs_normalizer(random_input(64, 3, g))
    return m.eval()


def random_input(B: int, M: int, g: torch.Generator) -> PolicyInput:
    return PolicyInput(
        torch.randn(B, P, generator=g),
        torch.randn(B, 201, generator=g),
        torch.randn(B, 3, generator=g),
        torch.randn(B, M, 9, generator=g),
        torch.ones(B, M, dtype=torch.bool),
    )


@pytest.mark.parametrize("padding", ["mask", "zero"])
def test_teammate_permutation_invariance(padding):
    m = make_model(teammate_padding=padding, max_team_size=6)
    inp = random_input(8, 5, torch.Generator().manual_seed(3))
    perm = torch.tensor([3, 0, 4, 2, 1])
    permuted = PolicyInput(inp.proprio, inp.object, inp.goal, inp.teammates[:, perm], inp.teammate_mask[:, perm])
    with torch.no_grad():
        a, b = m.actor_mean(inp), m.actor_mean(permuted)
        va, vb = m.value(inp), m.value(permuted)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-5)
    torch.testing.assert_close(va, vb, rtol=0, atol=1e-5)
    # and the teammates do matter (the test would pass trivially otherwise)
    other = PolicyInput(inp.proprio, inp.object, inp.goal, inp.teammates * 2.0, inp.teammate_mask)
    with torch.no_grad():
        assert (m.actor_mean(other) - a).abs().max() > 1e-4


def test_mask_mode_output_independent_of_padding_maximum():
    m = make_model(teammate_padding="mask", max_team_size=16)
    inp = random_input(6, 2, torch.Generator().manual_seed(4))
    with torch.no_grad():
        ref = m.actor_mean(inp)
        for pad in (3, 7, 15):
            padded = inp.pad_teammates(pad)
            # garbage in padded slots must not matter either
            padded.teammates[:, 2:] = 1e3
            torch.testing.assert_close(m.actor_mean(padded), ref, rtol=0, atol=1e-5)


def test_zero_mode_pads_to_configured_maximum():
    m = make_model(teammate_padding="zero", max_team_size=5)
    inp = random_input(4, 2, torch.Generator().manual_seed(5))
    with torch.no_grad():
        # the model pads itself to max_team_size - 1, so explicit padding changes nothing
        torch.testing.assert_close(m.actor_mean(inp), m.actor_mean(inp.pad_teammates(4)), rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="max_team_size"):
        m.actor_mean(random_input(2, 5, torch.Generator().manual_seed(6)))


@pytest.mark.parametrize("padding", ["mask", "zero"])
def test_gradients_finite_for_team_sizes_1_to_16(padding):
    m = make_model(teammate_padding=padding, max_team_size=16).train()
    g = torch.Generator().manual_seed(7)
    groups = []
    for n in range(1, 17):
        groups.append(
            dict(
                proprio=torch.randn(1, n, P, generator=g),
                object=torch.randn(1, n, 201, generator=g),
                goal=torch.randn(1, n, 3, generator=g),
                teammates=torch.randn(1, n, n - 1, 9, generator=g),
            )
        )
    inp = pack_observations(groups)
    assert inp.batch_size == sum(range(1, 17)) and inp.teammates.shape[1] == 15
    actions = torch.randn(inp.batch_size, A, generator=g)
    logp, v, mean = m.evaluate(inp, actions)
    (logp.mean() + v.square().mean()).backward()
    assert torch.isfinite(logp).all() and torch.isfinite(v).all()
    for name, p in m.named_parameters():
        assert p.grad is None or torch.isfinite(p.grad).all(), name


def test_mask_mode_single_agent_skips_cross_attention():
    """n = 1 rows in a mixed batch give what they give alone (M = 0, cross blocks skipped)."""
    m = make_model(teammate_padding="mask", max_team_size=4)
    g = torch.Generator().manual_seed(8)
    single = random_input(3, 0, g)
    mixed = pack_observations(
        [
            dict(
                proprio=single.proprio[:, None],
                object=single.object[:, None],
                goal=single.goal[:, None],
                teammates=torch.zeros(3, 1, 0, 9),
            ),
            dict(
                proprio=torch.randn(2, 3, P, generator=g),
                object=torch.randn(2, 3, 201, generator=g),
                goal=torch.randn(2, 3, 3, generator=g),
                teammates=torch.randn(2, 3, 2, 9, generator=g),
            ),
        ]
    )
    with torch.no_grad():
        alone = m.actor_mean(single)
        together = m.actor_mean(mixed)[:3]
    assert torch.isfinite(together).all()
    torch.testing.assert_close(together, alone, rtol=0, atol=1e-5)


def test_coohoi_star_variant():
    m = make_model(architecture="coohoi_star", max_team_size=4)
    assert m.actor.tokenizers.teammate_mlp is None
    assert m.actor.backbone.kinds == ("S",) * 6
    inp = random_input(5, 3, torch.Generator().manual_seed(9))
    with torch.no_grad():
        out = m.act(inp, deterministic=True)
        changed = PolicyInput(inp.proprio, inp.object, inp.goal, inp.teammates + 5.0, inp.teammate_mask)
        out2 = m.act(changed, deterministic=True)
    assert out.actions.shape == (5, A) and out.values.shape == (5,) and out.log_probs.shape == (5,)
    torch.testing.assert_close(out.actions, out2.actions, rtol=0, atol=0)  # no teammate tokens


def test_goal_multiplier_zero_removes_goal_information():
    m = make_model(goal_multiplier=0.0)
    inp = random_input(4, 2, torch.Generator().manual_seed(10))
    other = PolicyInput(inp.proprio, inp.object, inp.goal + 3.0, inp.teammates, inp.teammate_mask)
    with torch.no_grad():
        torch.testing.assert_close(m.actor_mean(inp), m.actor_mean(other), rtol=0, atol=0)


def test_paper_sized_network_shapes():
    m = ActorCritic(
        NetworkConfig(
            proprio_dim=223, action_dim=28, init="torch", tokenizer_final_relu=False, obs_norm_parts=["proprio"]
        )
    )
    assert m.actor.tokenizers.self_mlp[0].in_features == 223
    assert [l.out_features for l in m.actor.head if isinstance(l, torch.nn.Linear)] == [1024, 512, 28]
    assert m.actor.backbone.kinds == ("S", "C", "S", "C", "S", "C")
    assert m.actor is not m.critic and m.critic.head[-1].out_features == 1
    blk = m.actor.backbone.blocks[0]
    assert blk.attn.heads == 2 and blk.ffn[0].out_features == 512


def test_act_log_prob_and_inference_round_trip():
    m = make_model(teammate_padding="zero", max_team_size=4)
    inp = flatten_agent_obs(
        np.random.randn(2, 3, P), np.random.randn(2, 3, 201), np.random.randn(2, 3, 3), np.random.randn(2, 3, 2, 9)
    )
    out = m.act(inp, generator=torch.Generator().manual_seed(0))
    std = np.exp(-2.9)
    z = ((out.actions - out.mean) / std).numpy()
    expect = (-0.5 * z**2 - np.log(std) - 0.5 * np.log(2 * np.pi)).sum(-1)
    np.testing.assert_allclose(out.log_probs.numpy(), expect, rtol=1e-5, atol=1e-4)
    fresh = ActorCritic(small_cfg(teammate_padding="zero", max_team_size=4))
    fresh.load_inference_state_dict(m.inference_state_dict())
    out2 = fresh.eval().act(inp, generator=torch.Generator().manual_seed(0))
    for a, b in ((out.actions, out2.actions), (out.values, out2.values), (out.log_probs, out2.log_probs)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_bad_config_names_field():
    with pytest.raises(ValueError, match="teammate_padding"):
        NetworkConfig(teammate_padding="pad")
    with pytest.raises(ValueError, match="architecture"):
        NetworkConfig(architecture="mlp")


def test_pack_observations_rows_and_mask():
    groups = []
    for n, E in ((1, 2), (3, 1), (2, 2)):
        groups.append(
            dict(
                proprio=np.full((E, n, P), n, np.float32),
                object=np.zeros((E, n, 201), np.float32),
                goal=np.zeros((E, n, 3), np.float32),
                teammates=np.full((E, n, n - 1, 9), n, np.float32),
            )
        )
    inp = pack_observations(groups)
    assert inp.batch_size == 2 + 3 + 4 and inp.teammates.shape == (9, 2, 9)
    assert inp.proprio[:, 0].tolist() == [1, 1, 3, 3, 3, 2, 2, 2, 2]
    assert inp.teammate_mask.sum(1).tolist() == [0, 0, 2, 2, 2, 1, 1, 1, 1]
    assert torch.all(inp.teammates[~inp.teammate_mask] == 0)
    assert pack_observations(groups, pad_to=7).teammates.shape == (9, 7, 9)
    with pytest.raises(ValueError, match="pad_to"):
        pack_observations(groups, pad_to=1)
