"""The scheduled PPO clip (`ppo.clip_final`, teamhoi.rl.ppo): constant by default (spec 8),
linear in the run's progress when set, and the update clips with the scheduled value."""

from __future__ import annotations

import pytest
import torch

from teamhoi.config import ConfigError, load_config
from teamhoi.rl.ppo import PPOConfig, PPOLearner, clip_fraction, ppo_loss, scheduled_clip


torch.set_num_threads(1)


def test_schedule_formula():
    assert scheduled_clip(PPOConfig(clip=0.2), 0.7) == 0.2
    cfg = PPOConfig(clip=0.2, clip_final=0.05)
    assert scheduled_clip(cfg, 0.0) == pytest.approx(0.2)
    assert scheduled_clip(cfg, 0.5) == pytest.approx(0.125)
    assert scheduled_clip(cfg, 1.0) == pytest.approx(0.05)
    assert scheduled_clip(cfg, 4.0) == pytest.approx(0.05)  # clamped
    assert scheduled_clip(cfg, -1.0) == pytest.approx(0.2)


def test_loss_uses_the_given_clip():
    # One sample, advantage +1, ratio 1.5: the clipped objective is -min(1.5, 1 + eps).
    logp, old = torch.tensor([0.0]).log1p() + torch.log(torch.tensor([1.5])), torch.zeros(1)
    adv, v, ret, mean = torch.ones(1), torch.zeros(1), torch.zeros(1), torch.zeros(1, 2)
    cfg = PPOConfig(clip=0.2, bounds_loss_coef=0.0, critic_coef=0.0)
    assert float(ppo_loss(logp, old, adv, v, ret, mean, cfg).policy) == pytest.approx(-1.2)
    assert float(ppo_loss(logp, old, adv, v, ret, mean, cfg, clip=0.1).policy) == pytest.approx(-1.1)


def test_update_clips_with_the_scheduled_value(net_cfg, make_chunks):
    cfg = PPOConfig(epochs=3, minibatch_size=64, learning_rate=3e-3, clip=0.3, clip_final=0.02)
    learner = PPOLearner(net_cfg(), cfg)
    learner.set_progress(1.0)
    stats = learner.update(make_chunks(learner.model, seed=1))
    assert learner.clip == pytest.approx(0.02)
    # With a large step and a tiny clip, a large share of the samples is clipped.
    assert stats.clip_fraction > 0.05
    const = PPOLearner(net_cfg(), PPOConfig(epochs=3, minibatch_size=64, learning_rate=3e-3, clip=0.3))
    const.set_progress(1.0)
    const.update(make_chunks(const.model, seed=1))
    assert const.clip == pytest.approx(0.3)
    assert clip_fraction(torch.tensor([0.25]), torch.zeros(1), 0.3) == 0.0


def test_bad_value_names_the_field():
    with pytest.raises(ValueError, match="clip_final"):
        PPOConfig(clip_final=0.0)
    with pytest.raises(ConfigError, match="clip_final"):
        load_config("mover_formation", overrides=["ppo.clip_final=2"])
