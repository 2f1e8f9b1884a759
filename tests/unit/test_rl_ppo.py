"""PPO learner (spec 8): loss terms by hand, learning direction, stats, bit-exact resume."""

from __future__ import annotations

import dataclasses
import io
import math

import numpy as np
import pytest
import torch

from teamhoi.nn.actor_critic import ActorCritic, NetworkConfig, flatten_agent_obs
from teamhoi.rl.ppo import PPOConfig, PPOLearner, action_bounds_loss, approx_kl, ppo_loss

torch.set_num_threads(1)


def learner_cfg(**kw) -> PPOConfig:
    """PPOConfig with agent-sample minibatches, returns-only value statistics, grad-norm 1 and
    the observation normaliser folded in after the epochs: the setting these tests count
    minibatches, ratios and normaliser updates for (the spec defaults are env rows, values and
    returns, no clip, the observation statistics updated per minibatch)."""
    return PPOConfig(
        **{
            "minibatch_unit": "agent_samples",
            "value_norm_update": "returns",
            "max_grad_norm": 1.0,
            "obs_norm_update": "per_update",
            **kw,
        }
    )


def test_ppo_loss_hand_computed():
    cfg = PPOConfig(clip=0.2, critic_coef=5.0, bounds_loss_coef=10.0)
    logp = torch.tensor([0.0, math.log(1.5), math.log(0.5)])
    old = torch.zeros(3)
    adv = torch.tensor([1.0, 1.0, -1.0])
    # ratio 1 -> -1; ratio 1.5 with A>0 clipped -> -1.2; ratio 0.5 with A<0 clipped -> +0.8
    expect_pol = (-1.0 - 1.2 + 0.8) / 3
    v, ret = torch.tensor([1.0, 2.0, 0.0]), torch.tensor([0.0, 0.0, 0.0])
    expect_val = (1 + 4 + 0) / 3
    mean = torch.tensor([[1.5, -0.5, 0.0], [-2.0, 0.0, 0.0], [0.2, 1.1, -1.3]])
    expect_bnd = (0.25 + 1.0 + (0.01 + 0.09)) / 3
    losses = ppo_loss(logp, old, adv, v, ret, mean, cfg)
    assert abs(float(losses.policy) - expect_pol) < 1e-6
    assert abs(float(losses.value) - expect_val) < 1e-6
    assert abs(float(losses.bounds) - expect_bnd) < 1e-6
    assert abs(float(losses.total) - (expect_pol + 5 * expect_val + 10 * expect_bnd)) < 1e-5
    assert float(action_bounds_loss(torch.tensor([[0.99, -1.0]]))) == 0.0
    r = torch.exp(logp)
    assert abs(float(approx_kl(logp, old)) - float(((r - 1) - logp).mean())) < 1e-7


def test_update_moves_policy_towards_rewarded_actions(net_cfg, make_chunks):
    torch.manual_seed(0)
    learner = PPOLearner(net_cfg(), learner_cfg(learning_rate=1e-3, epochs=4, minibatch_size=64, seed=1))
    model = learner.model
    chunks = make_chunks(model, T=1, E=64, reward_fn=lambda a: a[..., 0])
    for c in chunks:
        c.dones[:] = True  # one-step episodes: A = r - V
    inp = flatten_agent_obs(chunks[2].obs_proprio, chunks[2].obs_object, chunks[2].obs_goal, chunks[2].obs_teammates)
    with torch.no_grad():
        before = model.actor_mean(inp)[:, 0].mean()
    stats = learner.update(chunks)
    with torch.no_grad():
        after = model.actor_mean(inp)[:, 0].mean()
    assert after > before + 1e-3
    assert learner.policy_version == 1 and stats.policy_version == 1
    assert stats.samples == 64 * (1 + 2 + 3) and stats.samples_per_team_size == {1: 64, 2: 128, 3: 192}
    for n in (1, 2, 3):
        assert abs(stats.advantage_mean_after[n]) < 1e-5 and abs(stats.advantage_std_after[n] - 1) < 1e-4
    assert stats.minibatches == 4 * math.ceil(384 / 64)
    flat = stats.to_flat_dict()
    assert "ppo/advantage_std_before/n2" in flat and "ppo/policy_loss" in flat


def test_first_minibatch_ratio_is_one_and_normalizers_update(net_cfg, make_chunks):
    torch.manual_seed(0)
    learner = PPOLearner(net_cfg(obs_norm_parts=("proprio", "teammates")), learner_cfg(epochs=1, minibatch_size=10_000))
    chunks = make_chunks(learner.model)
    stats = learner.update(chunks)  # one minibatch, one step: logp == old logp exactly before the step
    assert stats.approx_kl < 1e-6 and stats.clip_fraction == 0.0
    n_agents = sum(c.num_agent_steps for c in chunks)
    assert float(learner.model.obs_normalizer.norms["proprio"].count) == n_agents
    assert float(learner.model.value_normalizer.count) == n_agents


def test_per_minibatch_observation_statistics_come_before_each_loss(net_cfg, make_chunks):
    """ppo.obs_norm_update 'per_minibatch' (the reference's calc_gradients in training mode):
    every minibatch's observations are folded in before its loss, so after the update the
    normaliser has counted every sample once per epoch, and the first ratio already moved."""
    torch.manual_seed(0)
    learner = PPOLearner(
        net_cfg(obs_norm_parts=("proprio",)),
        learner_cfg(epochs=2, minibatch_size=10_000, obs_norm_update="per_minibatch"),
    )
    chunks = make_chunks(learner.model)
    stats = learner.update(chunks)
    n_agents = sum(c.num_agent_steps for c in chunks)
    assert float(learner.model.obs_normalizer.norms["proprio"].count) == 2 * n_agents  # 2 epochs x 1 minibatch
    assert stats.approx_kl > 1e-6  # the first step's ratio saw the new statistics


@pytest.mark.parametrize("padding", ["zero", "mask"])
def test_state_dict_round_trip_is_bit_exact(padding, net_cfg, make_chunks):
    torch.manual_seed(0)
    cfg = learner_cfg(epochs=2, minibatch_size=16, learning_rate=1e-3, seed=3)
    a = PPOLearner(net_cfg(teammate_padding=padding), cfg)
    c1, c2 = make_chunks(a.model, seed=1), make_chunks(a.model, seed=2)
    a.update(c1)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    a.update(c2)
    torch.manual_seed(123)  # different init: everything must come from the checkpoint
    b = PPOLearner(net_cfg(teammate_padding=padding), cfg)
    buf.seek(0)
    b.load_state_dict(torch.load(buf, weights_only=False))
    assert b.policy_version == 1
    b.update(c2)
    assert b.policy_version == 2
    for (k, x), (_, y) in zip(a.model.state_dict().items(), b.model.state_dict().items()):
        assert torch.equal(x, y), k
    # inference export loads into a fresh sampler-side model
    policy = ActorCritic(net_cfg(teammate_padding=padding))
    policy.load_inference_state_dict(a.inference_state_dict())
    inp = flatten_agent_obs(c1[1].obs_proprio, c1[1].obs_object, c1[1].obs_goal, c1[1].obs_teammates)
    with torch.no_grad():
        assert torch.equal(policy.value(inp), a.model.value(inp))


def test_bad_inputs_name_the_field(net_cfg, make_chunks):
    learner = PPOLearner(net_cfg(), learner_cfg())
    c = make_chunks(learner.model, team_sizes=(2,))[0]
    c.team_size = 3
    with pytest.raises(ValueError, match="team_size"):
        learner.update([c])
    with pytest.raises(ValueError, match="advantage_norm"):
        PPOConfig(advantage_norm="per_env")
    with pytest.raises(ValueError, match="device"):
        PPOConfig(device="tpu")


def test_surrogate_stays_finite_for_extreme_ratios():
    from teamhoi.rl.ppo import clipped_surrogate_loss

    logp = torch.tensor([200.0, -200.0, 0.0], requires_grad=True)
    loss = clipped_surrogate_loss(logp, torch.zeros(3), torch.tensor([-1.0, 1.0, 1.0]), 0.2)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(logp.grad).all()


def test_config_from_run_config_section():
    """The run config's PPO section IS the learner's PPOConfig (one schema); from_config fills
    in the run-level settings and refuses anything else."""
    from teamhoi.config import TrainConfig, load_config

    run = load_config("mover_formation", overrides=["seed=4"])
    assert type(run.ppo) is PPOConfig and run.ppo.seed == 4  # train.seed reaches the section
    cfg = PPOConfig.from_config(run.ppo, advantage_norm="global", device="cpu")
    assert cfg == dataclasses.replace(run.ppo, advantage_norm="global") and cfg is not run.ppo
    assert "seed" not in TrainConfig().to_dict()["ppo"]  # run-level: not a key of the section
    with pytest.raises(ValueError, match="not run-level"):
        PPOConfig.from_config(run.ppo, clip=0.1)


def test_advantage_norm_switch_reaches_the_learner(net_cfg, make_chunks):
    torch.manual_seed(0)
    stats = {}
    for mode in ("team_size", "global"):
        learner = PPOLearner(net_cfg(), learner_cfg(epochs=1, minibatch_size=1024, advantage_norm=mode))
        torch.manual_seed(1)
        chunks = make_chunks(learner.model, team_sizes=(1, 3), T=4, E=8)
        chunks[1].rewards *= 10.0  # the 3-agent stream has a much larger advantage scale
        stats[mode] = learner.update(chunks)
    for n in (1, 3):
        assert abs(stats["team_size"].advantage_std_after[n] - 1.0) < 1e-4
    assert stats["global"].advantage_std_after[1] < 0.5 < 1.0 < stats["global"].advantage_std_after[3]


def test_weighted_surrogate_hand_computed():
    """Decoupled objective (stale samples): mean(w * max(-A r, -A clip(r))), r against the proximal policy."""
    from teamhoi.rl.ppo import clipped_surrogate_loss

    logp = torch.tensor([0.0, math.log(1.5), math.log(0.5)])
    prox = torch.zeros(3)
    adv = torch.tensor([1.0, 1.0, -1.0])
    w = torch.tensor([2.0, 0.5, 1.0])
    expect = (2.0 * -1.0 + 0.5 * -1.2 + 1.0 * 0.8) / 3
    assert abs(float(clipped_surrogate_loss(logp, prox, adv, 0.2, w)) - expect) < 1e-6
    assert float(clipped_surrogate_loss(logp, prox, adv, 0.2, None)) == float(
        clipped_surrogate_loss(logp, prox, adv, 0.2)
    )


def test_stale_chunks_use_the_current_policy_as_proximal(net_cfg, make_chunks):
    """A chunk collected by an older version (max_policy_lag 1): the first minibatch's ratio is
    taken against the learner's CURRENT policy (ratio 1, no clipping, KL 0 before the step),
    the behaviour weights are pi_current / pi_behaviour truncated at 2; on-policy chunks keep
    spec 8's loss exactly."""
    from teamhoi.rl.ppo import STALE_WEIGHT_MAX, build_batch

    torch.manual_seed(0)
    learner = PPOLearner(net_cfg(), learner_cfg(epochs=1, minibatch_size=10_000, learning_rate=1e-3))
    old_chunks = make_chunks(learner.model, seed=3)  # behaviour: version 0
    learner.update(make_chunks(learner.model, seed=4))  # learner moves to version 1
    batch = build_batch(old_chunks, learner.cfg, learner.net_cfg.action_dim, learner.device)
    obs = learner.model.prepare(batch.obs)
    prox, w, stale = learner._proximal(batch, obs)
    with torch.no_grad():
        logp_now, _, _ = learner.model.evaluate(obs, batch.actions)
    assert stale == 1.0 and torch.allclose(prox, logp_now)
    assert not torch.allclose(prox, batch.old_log_probs)  # the policy did move
    assert torch.allclose(w, torch.exp(prox - batch.old_log_probs).clamp(max=STALE_WEIGHT_MAX))
    stats = learner.update(old_chunks)  # one minibatch: ratio vs proximal is exactly 1 at the start
    assert stats.stale_fraction == 1.0 and stats.approx_kl < 1e-6 and stats.clip_fraction == 0.0
    # on-policy chunks: no proximal recomputation, no weights
    fresh = make_chunks(learner.model, seed=5)
    for c in fresh:
        c.policy_version = learner.policy_version
    b2 = build_batch(fresh, learner.cfg, learner.net_cfg.action_dim, learner.device)
    prox2, w2, stale2 = learner._proximal(b2, learner.model.prepare(b2.obs))
    assert w2 is None and stale2 == 0.0 and torch.equal(prox2, b2.old_log_probs)


def test_learning_rate_schedule_constant_and_linear():
    from teamhoi.rl.ppo import scheduled_learning_rate

    const = PPOConfig(learning_rate=3e-4)
    assert [scheduled_learning_rate(const, p) for p in (0.0, 0.5, 1.0)] == [3e-4, 3e-4, 3e-4]
    lin = PPOConfig(learning_rate=2e-4, learning_rate_schedule="linear", learning_rate_final=0.25)
    got = [scheduled_learning_rate(lin, p) for p in (-1.0, 0.0, 0.5, 1.0, 2.0)]
    np.testing.assert_allclose(got, [2e-4, 2e-4, 2e-4 * 0.625, 5e-5, 5e-5])
    with pytest.raises(ValueError, match="learning_rate_schedule"):
        PPOConfig(learning_rate_schedule="cosine")
    with pytest.raises(ValueError, match="learning_rate_final"):
        PPOConfig(learning_rate_schedule="linear", learning_rate_final=1.5)


def test_set_progress_sets_the_optimiser_learning_rate():
    torch.manual_seed(0)
    model = ActorCritic(
        NetworkConfig(
            proprio_dim=12,
            action_dim=4,
            tokenizer_hidden=(16,),
            head_hidden=(16,),
            ffn_dim=16,
            init="torch",
            tokenizer_final_relu=False,
            obs_norm_parts=["proprio"],
        )
    )
    learner = PPOLearner(
        model.cfg,
        learner_cfg(learning_rate=1e-3, learning_rate_schedule="linear", learning_rate_final=0.0),
        model=model,
    )
    assert learner.set_progress(0.75) == pytest.approx(2.5e-4)
    assert all(g["lr"] == pytest.approx(2.5e-4) for g in learner.optimizer.param_groups)


def test_row_blocks_slice_one_permutation_per_sweep():
    """The discriminator's per-step rows (issue 36): each block's rows are distinct, one
    sweep's blocks are disjoint and cover `block * (rows // block)` rows of ONE permutation
    (the generator advances once per sweep, not once per block), and the draws repeat under
    the same seed."""
    from teamhoi.rl.ppo import RowBlocks

    rows, block = 1000, 64
    gen = torch.Generator().manual_seed(7)
    blocks = RowBlocks(rows, block, gen)
    first = blocks.next()
    after_one_permutation = gen.get_state()
    sweep = [first] + [blocks.next() for _ in range(rows // block - 1)]
    # No further draw within the sweep: the generator is where one permutation left it.
    assert torch.equal(gen.get_state(), after_one_permutation)
    flat = torch.cat(sweep)
    assert flat.numel() == block * (rows // block) and flat.unique().numel() == flat.numel()
    assert torch.equal(flat, torch.randperm(rows, generator=torch.Generator().manual_seed(7))[: flat.numel()])
    nxt = blocks.next()  # fewer than `block` rows left: a new sweep
    assert not torch.equal(gen.get_state(), after_one_permutation)
    assert nxt.unique().numel() == block and int(nxt.min()) >= 0 and int(nxt.max()) < rows
    again = RowBlocks(rows, block, torch.Generator().manual_seed(7))
    assert all(torch.equal(b, again.next()) for b in [*sweep, nxt])
    with pytest.raises(ValueError, match="block 0 is out of range"):
        RowBlocks(rows, 0, gen)
