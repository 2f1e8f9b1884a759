"""ppo.bootstrap_truncated: a time-limit truncation adds gamma V(last observation) to the last
reward (real MuJoCo mover envs); off by default; falls are never bootstrapped."""

from __future__ import annotations

import numpy as np
import torch

from teamhoi.config import load_config
from teamhoi.nn.actor_critic import pack_observations
from teamhoi.task.env import CarryEnv, EnvConfig


def _env(auto_reset: bool) -> CarryEnv:
    return CarryEnv(
        EnvConfig(
            team_size=2,
            table="square",
            stage="stage1",
            num_envs=2,
            body="mover",
            seed=4,
            episode_length=6,
            auto_reset=auto_reset,
        )
    )


def test_final_obs_is_the_pre_reset_observation_of_a_truncated_episode():
    auto, plain = _env(True), _env(False)
    auto.reset(), plain.reset()
    rng = np.random.default_rng(0)
    for t in range(6):
        a = rng.uniform(-1, 1, (2, 2, 4)).astype(np.float32)
        sa, sp = auto.step(a), plain.step(a)
        if t < 5:
            assert sa.final_obs is None and not sa.truncated.any()
    assert sa.truncated.all() and sp.truncated.all()
    for k in ("proprio", "object", "goal", "teammates"):
        np.testing.assert_array_equal(getattr(sa.final_obs, k), getattr(sp.obs, k), err_msg=k)
        if k != "goal":  # stage 1: the goal token is scaled by 0
            assert not np.allclose(getattr(sa.obs, k), getattr(sp.obs, k)), f"{k}: obs are the new episode's"


def _collect(bootstrap: bool):
    from teamhoi.rl.rollout import Sampler

    cfg = load_config(
        "mover_formation",
        overrides=[
            f"ppo.bootstrap_truncated={str(bootstrap).lower()}",
            "envs.team_sizes=[2,3]",
            "envs.team_size_share=null",
            "envs.tables=[square]",
            "envs.episode_length=10",
            "envs.stagger_episodes=false",
            "envs.agents_per_group=null",
            "ppo.minibatch_size=64",
        ],
    )
    torch.manual_seed(0)
    sampler = Sampler(cfg, num_envs=2, seed=0)
    torch.manual_seed(1)
    from teamhoi.rl.rollout import build_actor_critic

    model = build_actor_critic(cfg, sampler.obs_dims.proprio, sampler.action_dim)
    with torch.no_grad():
        for p in model.critic.parameters():
            p.add_(0.3 * torch.randn_like(p))  # a critic with clearly non-zero values
    sampler.set_policy(model.inference_state_dict(), 0)
    finals = []
    orig_step = [env.step for env in sampler.envs]
    for env, step in zip(sampler.envs, orig_step):

        def wrapped(a, step=step, env=env):
            out = step(a)
            if out.final_obs is not None:
                finals.append((env.team_size, out.final_obs))
            return out

        env.step = wrapped
    return cfg, model, sampler.collect(horizon=12), finals


def test_only_truncated_steps_get_the_discounted_value_of_the_last_observation():
    cfg, model, off, _ = _collect(False)
    _, _, on, finals = _collect(True)
    assert load_config("stage1").ppo.bootstrap_truncated is True  # spec 8 / the reference: on
    assert load_config("mover_formation").ppo.bootstrap_truncated is True
    gamma = cfg.ppo.gamma
    seen = 0
    for c_off, c_on in zip(off.chunks, on.chunks):
        np.testing.assert_array_equal(c_off.actions, c_on.actions)  # same seeds, same rollout
        np.testing.assert_array_equal(c_off.dones, c_on.dones)
        diff = c_on.rewards - c_off.rewards  # (T, E, n)
        t_trunc = np.flatnonzero(c_on.dones.any(axis=1))
        assert list(t_trunc) == [9], "episodes of 10 steps end at step index 9"
        keep = np.ones(diff.shape[0], bool)
        keep[t_trunc] = False
        assert np.all(diff[keep] == 0.0)
        final = next(f for n, f in finals if n == c_on.team_size)
        with torch.no_grad():
            v = model.value(pack_observations([final], pad_to=2)).numpy().reshape(diff.shape[1:])
        np.testing.assert_allclose(diff[9], gamma * v, rtol=1e-4, atol=1e-4)
        assert np.abs(diff[9]).min() > 1e-3
        seen += 1
    assert seen == 2
