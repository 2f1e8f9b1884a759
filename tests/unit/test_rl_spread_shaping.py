"""ppo.spread_shaping: potential-based shaping k (gamma Phi(s') - Phi(s)) with the angular-spread
potential Phi (teamhoi.task.rewards.spread_potential); the potential itself, and the rewards a
real MuJoCo mover rollout gets with it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from teamhoi.config import load_config
from teamhoi.task.observations import drop_self, teammate_obs
from teamhoi.task.rewards import r_ang, spread_potential


def _random_team(rng: np.random.Generator, e: int, n: int):
    root = np.concatenate([rng.normal(size=(e, n, 2)) * 3.0, np.full((e, n, 1), 0.9)], axis=-1)
    table = np.zeros((e, 3))
    table[:, :2] = rng.normal(size=(e, 2))
    yaw = rng.uniform(-np.pi, np.pi, (e, n))
    quat = np.zeros((e, n, 4))
    quat[..., 0], quat[..., 3] = np.cos(yaw / 2), np.sin(yaw / 2)
    return root, table, quat


@pytest.mark.parametrize("n", [2, 3, 4, 6, 8, 16])
def test_potential_is_the_exponent_of_r_ang(n):
    root, table, quat = _random_team(np.random.default_rng(n), 64, n)
    phi = spread_potential(drop_self(teammate_obs(table, root, quat))[..., 0])
    assert phi.shape == (64, n) and np.all(phi <= 0)
    np.testing.assert_allclose(np.exp(3 * np.pi**2 * phi), r_ang(root[..., :2], table[:, :2]), atol=1e-6)


def test_pair_potential_by_hand_and_its_direction_where_r_ang_is_flat():
    gaps = np.array([0.0, np.pi / 4, np.pi / 2, 3 * np.pi / 4, np.pi])
    phi = spread_potential(gaps[:, None])  # one teammate at +gap
    np.testing.assert_allclose(phi, -((gaps - np.pi) / np.pi) ** 2, atol=1e-12)
    np.testing.assert_allclose(spread_potential(-gaps[:, None]), phi, atol=1e-12)  # mirror image: same
    assert np.all(np.diff(phi) > 0.05), "every step towards the opposite side raises Phi"
    # where Phi still climbs, r_ang is flat at ~0 (the reason for the shaping)
    assert np.exp(3 * np.pi**2 * phi[1]) < 1e-3 and np.exp(3 * np.pi**2 * phi[2]) < 1e-3


def test_even_spacing_is_the_maximum_and_no_teammates_is_zero():
    for n in (2, 3, 5, 8):
        theta = 2 * np.pi * np.arange(n) / n
        angles = np.array([[np.angle(np.exp(1j * (theta[j] - theta[i]))) for j in range(n) if j != i]
                           for i in range(n)])  # fmt: skip
        np.testing.assert_allclose(spread_potential(angles), 0.0, atol=1e-12)
    assert spread_potential(np.zeros((3, 1, 0))).shape == (3, 1)
    assert np.all(spread_potential(np.zeros((3, 1, 0))) == 0)


def _collect(k: float, episode_length: int = 10):
    from teamhoi.rl.rollout import Sampler, build_actor_critic

    cfg = load_config("mover_formation", overrides=[
        f"ppo.spread_shaping={k}", "envs.team_sizes=[2,3]", "envs.team_size_share=null", "envs.tables=[square]",
        f"envs.episode_length={episode_length}", "envs.stagger_episodes=false", "envs.agents_per_group=null",
        "ppo.minibatch_size=64", "ppo.bootstrap_truncated=false"])  # fmt: skip
    sampler = Sampler(cfg, num_envs=2, seed=0)
    torch.manual_seed(1)
    model = build_actor_critic(cfg, sampler.obs_dims.proprio, sampler.action_dim)
    sampler.set_policy(model.inference_state_dict(), 0)
    finals = {}
    for env in sampler.envs:
        step = env.step

        def wrapped(a, step=step, env=env):
            out = step(a)
            if out.final_obs is not None:
                finals[env.team_size] = out.final_obs
            return out
        env.step = wrapped
    return cfg, sampler.collect(horizon=12), finals


def test_rollout_adds_k_times_the_discounted_potential_difference_and_logs_it():
    assert load_config("stage1").ppo.spread_shaping == 0.0  # spec presets: off
    cfg, off, _ = _collect(0.0)
    k = 2.5
    _, on, finals = _collect(k)
    gamma = cfg.ppo.gamma
    for c_off, c_on in zip(off.chunks, on.chunks):
        np.testing.assert_array_equal(c_off.actions, c_on.actions)  # same seeds, same rollout
        np.testing.assert_array_equal(c_off.task_rewards, c_on.task_rewards)  # r_task untouched
        diff = (c_on.rewards - c_off.rewards).astype(np.float64)  # (T, E, n)
        phi = spread_potential(c_on.obs_teammates[..., 0])  # (T, E, n): Phi of the state acted in
        assert list(np.flatnonzero(c_on.dones.any(axis=1))) == [9], "10-step episodes end at index 9"
        for t in range(diff.shape[0] - 1):
            if t == 9:  # truncation: s' is the final pre-reset observation, not the next episode's first
                phi_next = spread_potential(finals[c_on.team_size].teammates[..., 0])
                assert not np.allclose(phi_next, phi[t + 1])
            else:
                phi_next = phi[t + 1]
            np.testing.assert_allclose(diff[t], k * (gamma * phi_next - phi[t]), atol=2e-5, err_msg=f"t={t}")
        assert np.abs(diff).max() > 1e-3
    assert "reward/spread_shaping" in on.metrics and "reward/spread_shaping" not in off.metrics
    assert on.metrics["reward/task"] == pytest.approx(off.metrics["reward/task"])


def test_bad_weight_is_rejected_with_the_field_name():
    with pytest.raises(ValueError, match="spread_shaping"):
        load_config("mover_formation", overrides=["ppo.spread_shaping=-1"])
