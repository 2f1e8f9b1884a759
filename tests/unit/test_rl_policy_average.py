"""Polyak averaging of the PPO iterates (`ppo.policy_average_decay`, teamhoi.rl.ppo)."""

from __future__ import annotations

import io

import pytest
import torch

from teamhoi.nn.actor_critic import ActorCritic, flatten_agent_obs
from teamhoi.rl.ppo import PPOConfig, PPOLearner

from tests.unit.test_rl_ppo import make_chunks, net_cfg

torch.set_num_threads(1)


def _snapshot(learner: PPOLearner) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in learner.model.state_dict().items()}


def test_off_by_default_evaluates_the_current_weights():
    learner = PPOLearner(net_cfg(), PPOConfig(epochs=1, minibatch_size=64, learning_rate=1e-3))
    learner.update(make_chunks(learner.model, seed=1))
    assert learner.average is None
    ev, cur = learner.evaluation_state_dict(), learner.inference_state_dict()
    assert ev.keys() == cur.keys() and all(torch.equal(ev[k], cur[k]) for k in ev)


def test_average_is_the_exponential_moving_average_of_the_iterates():
    d = 0.8
    torch.manual_seed(0)
    learner = PPOLearner(net_cfg(), PPOConfig(epochs=1, minibatch_size=64, learning_rate=1e-3,
                                              policy_average_decay=d))
    iterates = []
    for seed in (1, 2, 3):
        learner.update(make_chunks(learner.model, seed=seed))
        iterates.append(_snapshot(learner))
    t1, t2, t3 = iterates
    avg = learner.evaluation_state_dict()
    moved = 0
    for k, v in avg.items():
        if torch.is_floating_point(v):
            # starts at the first iterate (no bias towards zero), then avg = d avg + (1 - d) theta
            expect = d * (d * t1[k] + (1 - d) * t2[k]) + (1 - d) * t3[k]
            torch.testing.assert_close(v, expect, rtol=1e-5, atol=1e-6, msg=k)
            moved += int(not torch.equal(v, t3[k]))
        else:
            assert torch.equal(v, t3[k]), k  # counts are copied, not averaged
    assert moved > 0, "the average equals the last iterate: nothing was averaged"
    # It loads into a sampler-side model and differs from the current policy's outputs.
    c = make_chunks(learner.model, seed=4)[1]
    inp = flatten_agent_obs(c.obs_proprio, c.obs_object, c.obs_goal, c.obs_teammates)
    policy = ActorCritic(net_cfg())
    policy.load_inference_state_dict(avg)
    with torch.no_grad():
        assert not torch.allclose(policy.act(inp, deterministic=True).mean,
                                  learner.model.act(inp, deterministic=True).mean)


def test_average_survives_a_checkpoint_round_trip_bit_exactly():
    cfg = PPOConfig(epochs=1, minibatch_size=32, learning_rate=1e-3, policy_average_decay=0.9, seed=2)
    torch.manual_seed(0)
    a = PPOLearner(net_cfg(), cfg)
    c1, c2, c3 = (make_chunks(a.model, seed=s) for s in (1, 2, 3))
    a.update(c1)
    a.update(c2)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    a.update(c3)
    torch.manual_seed(99)
    b = PPOLearner(net_cfg(), cfg)
    buf.seek(0)
    b.load_state_dict(torch.load(buf, weights_only=False))
    b.update(c3)
    ea, eb = a.evaluation_state_dict(), b.evaluation_state_dict()
    assert all(torch.equal(ea[k], eb[k]) for k in ea)


def test_bad_decay_names_the_field():
    with pytest.raises(ValueError, match="policy_average_decay"):
        PPOConfig(policy_average_decay=1.0)
    from teamhoi.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="policy_average_decay"):
        load_config("smoke", overrides=["ppo.policy_average_decay=1.5"])
