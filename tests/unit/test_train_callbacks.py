"""Trainer callbacks (teamhoi.train.callbacks): Polyak averaging of the PPO iterates
(`shaping.policy_average_decay`) and the snapshot selection hook, as every host runs them."""

from __future__ import annotations

import io

import pytest
import torch

from teamhoi.nn.actor_critic import ActorCritic, flatten_agent_obs
from teamhoi.rl.ppo import PPOConfig, PPOLearner
from teamhoi.train.callbacks import PolicyAveraging, UpdateEvent, build_callbacks, run_callbacks

torch.set_num_threads(1)


def _snapshot(learner: PPOLearner) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in learner.model.state_dict().items()}


def _update(learner: PPOLearner, chunks, callbacks) -> None:
    """One update as a host makes it: the PPO step, then the callbacks."""
    learner.update(chunks)
    run_callbacks(callbacks, UpdateEvent(learner.policy_version, learner, None))


def test_off_by_default_evaluates_the_current_weights(net_cfg, make_chunks):
    from teamhoi.config import load_config

    assert build_callbacks(load_config("smoke"), [(2, "square")]) == []  # the smoke preset averages nothing
    learner = PPOLearner(net_cfg(), PPOConfig(epochs=1, minibatch_size=64, learning_rate=1e-3))
    _update(learner, make_chunks(learner.model, seed=1), [])
    assert learner.average is None
    ev, cur = learner.evaluation_state_dict(), learner.inference_state_dict()
    assert ev.keys() == cur.keys() and all(torch.equal(ev[k], cur[k]) for k in ev)


def test_average_is_the_exponential_moving_average_of_the_iterates(net_cfg, make_chunks):
    d = 0.8
    torch.manual_seed(0)
    learner = PPOLearner(net_cfg(), PPOConfig(epochs=1, minibatch_size=64, learning_rate=1e-3))
    callbacks = [PolicyAveraging(d)]
    iterates = []
    for seed in (1, 2, 3):
        _update(learner, make_chunks(learner.model, seed=seed), callbacks)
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
        assert not torch.allclose(
            policy.act(inp, deterministic=True).mean, learner.model.act(inp, deterministic=True).mean
        )


def test_average_survives_a_checkpoint_round_trip_bit_exactly(net_cfg, make_chunks):
    cfg = PPOConfig(epochs=1, minibatch_size=32, learning_rate=1e-3, seed=2)
    callbacks = [PolicyAveraging(0.9)]
    torch.manual_seed(0)
    a = PPOLearner(net_cfg(), cfg)
    c1, c2, c3 = (make_chunks(a.model, seed=s) for s in (1, 2, 3))
    _update(a, c1, callbacks)
    _update(a, c2, callbacks)
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    _update(a, c3, callbacks)
    torch.manual_seed(99)
    b = PPOLearner(net_cfg(), cfg)
    buf.seek(0)
    b.load_state_dict(torch.load(buf, weights_only=False))
    assert b.average is not None  # checkpoint key learner.average
    _update(b, c3, callbacks)
    ea, eb = a.evaluation_state_dict(), b.evaluation_state_dict()
    assert all(torch.equal(ea[k], eb[k]) for k in ea)


def test_bad_decay_names_the_field():
    with pytest.raises(ValueError, match="policy_average_decay"):
        PolicyAveraging(1.0)
    from teamhoi.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="policy_average_decay"):
        load_config("smoke", overrides=["shaping.policy_average_decay=1.5"])


def test_selection_callback_refuses_a_host_without_episode_ends(net_cfg, make_chunks):
    """A host that cannot tell the batch's finished episodes must not silently skip selection."""
    from teamhoi.config import load_config

    cfg = load_config("mover_formation")
    callbacks = build_callbacks(cfg, [(n, t) for n in cfg.envs.team_sizes for t in cfg.envs.tables])
    assert [type(cb).__name__ for cb in callbacks] == ["PolicyAveraging", "SnapshotSelection"]
    learner = PPOLearner(net_cfg(), PPOConfig(epochs=1, minibatch_size=64, learning_rate=1e-3))
    learner.update(make_chunks(learner.model, seed=1))
    with pytest.raises(ValueError, match="episode_ends"):
        run_callbacks(callbacks, UpdateEvent(1, learner, None))
