"""The scheduled actor log-std (`ppo.log_std_final`, teamhoi.rl.ppo): off by default (spec 7's
fixed std), linear in the run's progress when set, applied after an update's epochs, and
carried with the weights to samplers and checkpoints."""

from __future__ import annotations

import math

import pytest
import torch

from teamhoi.config import ConfigError, load_config
from teamhoi.nn.actor_critic import ActorCritic, flatten_agent_obs
from teamhoi.rl.ppo import PPOConfig, PPOLearner, scheduled_log_std


torch.set_num_threads(1)


def test_schedule_formula():
    assert scheduled_log_std(-1.0, None, 0.7) == -1.0
    assert scheduled_log_std(-1.0, -2.0, 0.0) == -1.0
    assert scheduled_log_std(-1.0, -2.0, 0.25) == pytest.approx(-1.25)
    assert scheduled_log_std(-1.0, -2.0, 1.0) == -2.0
    assert scheduled_log_std(-1.0, -2.0, 3.0) == -2.0  # clamped
    assert scheduled_log_std(-1.0, -2.0, -1.0) == -1.0


def test_fixed_by_default(net_cfg, make_chunks):
    learner = PPOLearner(net_cfg(), PPOConfig(epochs=1, minibatch_size=64, learning_rate=1e-3))
    learner.set_progress(0.5)
    learner.update(make_chunks(learner.model, seed=1))
    assert learner.model.log_std == pytest.approx(net_cfg().log_std)


def test_set_after_the_epochs_and_carried_to_a_sampler(net_cfg, make_chunks):
    cfg = net_cfg()
    # A negligible learning rate: any KL would come from the std, not from the weights.
    learner = PPOLearner(cfg, PPOConfig(epochs=2, minibatch_size=64, learning_rate=1e-8, log_std_final=cfg.log_std - 1.0))
    learner.set_progress(0.5)
    chunks = make_chunks(learner.model, seed=1)
    stats = learner.update(chunks)
    # The update itself ran with the std the chunks were collected with: its first minibatch
    # had ratio 1 (a std change of 0.5 in log space before the epochs would give a KL ~ 1).
    assert stats.approx_kl < 1e-4
    assert learner.model.log_std == pytest.approx(cfg.log_std - 0.5)
    sampler = ActorCritic(cfg)
    assert sampler.log_std == pytest.approx(cfg.log_std)
    sampler.load_inference_state_dict(learner.inference_state_dict())
    assert sampler.log_std == pytest.approx(cfg.log_std - 0.5)
    # Log-probs of the sampler's actions equal the learner's evaluation of them.
    c = make_chunks(learner.model, seed=2)[0]
    inp = flatten_agent_obs(c.obs_proprio, c.obs_object, c.obs_goal, c.obs_teammates)
    with torch.no_grad():
        out = sampler.act(inp, generator=torch.Generator().manual_seed(0))
        logp, _, _ = learner.model.evaluate(inp, out.actions)
    torch.testing.assert_close(out.log_probs, logp, rtol=1e-5, atol=1e-4)
    spread = (out.actions - out.mean).std().item()
    assert spread == pytest.approx(math.exp(cfg.log_std - 0.5), rel=0.2)


def test_weights_without_the_buffer_load_with_the_config_std(net_cfg):
    model = ActorCritic(net_cfg())
    sd = model.state_dict()
    del sd["action_log_std"]  # a checkpoint written before the std was a buffer
    other = ActorCritic(net_cfg())
    other.set_log_std(-7.0)
    other.load_state_dict(sd)
    assert other.log_std == pytest.approx(net_cfg().log_std)


def test_bad_value_names_the_field():
    with pytest.raises(ValueError, match="log_std_final"):
        PPOConfig(log_std_final=5.0)
    with pytest.raises(ConfigError, match="log_std_final"):
        load_config("mover_formation", overrides=["ppo.log_std_final=9"])
