"""Minibatches per replica (issue 36): `learner.minibatch_per_replica` N makes one PPO step
cover N x learner.replicas units, so K replicas each keep a full minibatch; 0 (the default)
keeps spec 8's step of ppo.minibatch_size split over the replicas."""

from __future__ import annotations

import pytest
import torch

from teamhoi.config import ConfigError, load_config
from teamhoi.nn.actor_critic import ActorCritic
from teamhoi.rl.iteration_schedule import iteration_schedule
from teamhoi.rl.ppo import PPOConfig, PPOLearner
from teamhoi.train.core import ppo_learner_config

torch.set_num_threads(1)


def test_default_keeps_the_split_step_and_per_replica_scales_it():
    cfg = load_config("mover_formation", overrides=["learner.replicas=4"])
    assert cfg.learner.minibatch_per_replica == 0
    assert cfg.ppo_step_minibatch() == cfg.ppo.minibatch_size
    assert ppo_learner_config(cfg, "cpu").step_minibatch() == cfg.ppo.minibatch_size
    base = iteration_schedule(cfg)

    per = load_config("mover_formation", overrides=["learner.replicas=4", "learner.minibatch_per_replica=64"])
    assert per.ppo_step_minibatch() == 256
    learner_cfg = ppo_learner_config(per, "cpu")
    assert learner_cfg.step_minibatch() == 256 and learner_cfg.minibatch_size == per.ppo.minibatch_size
    # The dry run counts the learner's step: ceil(units / 256) minibatches per epoch.
    sched = iteration_schedule(per)
    units = sched.rows if per.ppo.minibatch_unit == "env_rows" else sched.agent_steps
    assert sched.minibatches_per_epoch == -(-units // 256)
    assert sched.minibatches_per_epoch != base.minibatches_per_epoch
    # A derived field: not a key of the section (to_dict, overrides leave it out).
    assert "step_minibatch_size" not in per.to_dict()["ppo"]


def test_discriminator_schedule_follows_the_learner_step():
    cfg = load_config("smoke", overrides=["learner.replicas=2", "learner.minibatch_per_replica=7"])
    from teamhoi.rl.amp_config import AMPConfig

    dcfg = AMPConfig.from_config(cfg.amp, ppo=ppo_learner_config(cfg, "cpu"), device="cpu", seed=cfg.seed)
    assert dcfg.ppo_minibatch_size == 14


@pytest.mark.parametrize("value", ["-1", str((1 << 22) + 1)])
def test_out_of_range_names_the_field(value):
    with pytest.raises(ConfigError, match=r"learner\.minibatch_per_replica: .* out of range; allowed range \[0, "):
        load_config("mover_formation", overrides=[f"learner.minibatch_per_replica={value}"])


def test_learner_steps_over_the_whole_step(make_chunks, net_cfg):
    net_cfg = net_cfg()
    """A learner with step_minibatch_size S runs the update of one with minibatch_size S, tensor
    for tensor (what each replica of a group then splits), with fewer steps than spec 8's."""
    chunks = make_chunks(ActorCritic(net_cfg), team_sizes=(1, 2, 3), T=4, E=3, seed=5)

    def run(**kw):
        torch.manual_seed(3)
        learner = PPOLearner(net_cfg, PPOConfig(minibatch_unit="agent_samples", epochs=2, seed=1, **kw))
        stats = learner.update(chunks)
        return learner.model.state_dict(), stats

    sd_a, st_a = run(minibatch_size=8, step_minibatch_size=32)
    sd_b, st_b = run(minibatch_size=32)
    _, st_c = run(minibatch_size=8)
    assert st_a.minibatches == st_b.minibatches < st_c.minibatches
    assert all(torch.equal(sd_a[k], sd_b[k]) for k in sd_b)
