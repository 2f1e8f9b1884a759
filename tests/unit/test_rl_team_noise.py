"""Team-correlated exploration noise (`shaping.team_noise_correlation`, teamhoi.rl.exploration)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from teamhoi.config import ConfigError, load_config
from teamhoi.nn.actor_critic import ActorCritic, NetworkConfig, flatten_agent_obs
from teamhoi.rl.exploration import team_correlated_noise

torch.set_num_threads(1)


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.9, 1.0])
def test_marginals_standard_normal_and_teammate_correlation_rho(rho):
    g = torch.Generator().manual_seed(3)
    # Two groups in the sampler's row order: 4000 envs of 2 agents, 2000 envs of 3.
    eps = team_correlated_noise([(4000, 2), (2000, 3)], 4, rho, g).numpy()
    assert eps.shape == (4000 * 2 + 2000 * 3, 4)
    assert abs(eps.mean()) < 0.02
    assert abs(eps.std() - 1.0) < 0.02
    pairs = eps[:8000].reshape(4000, 2, 4)
    corr = np.corrcoef(pairs[:, 0].ravel(), pairs[:, 1].ravel())[0, 1]
    assert abs(corr - rho) < 0.03
    triples = eps[8000:].reshape(2000, 3, 4)
    corr3 = np.corrcoef(triples[:, 0].ravel(), triples[:, 2].ravel())[0, 1]
    assert abs(corr3 - rho) < 0.05
    # different environments and different action dimensions stay independent
    assert abs(np.corrcoef(pairs[:-1, 0].ravel(), pairs[1:, 0].ravel())[0, 1]) < 0.03
    assert abs(np.corrcoef(pairs[:, 0, 0], pairs[:, 1, 1])[0, 1]) < 0.05


def test_bad_rho_is_rejected_with_the_field_name():
    with pytest.raises(ValueError, match="team_noise_correlation"):
        team_correlated_noise([(1, 2)], 4, 1.5)
    with pytest.raises(ConfigError, match="team_noise_correlation"):
        load_config("mover_formation", overrides=["shaping.team_noise_correlation=-0.1"])


def test_act_uses_given_noise_and_marginal_log_prob():
    P, A = 12, 4
    torch.manual_seed(0)
    m = ActorCritic(
        NetworkConfig(
            proprio_dim=P,
            action_dim=A,
            tokenizer_hidden=(16,),
            head_hidden=(32,),
            ffn_dim=32,
            log_std=-1.0,
            init="torch",
            tokenizer_final_relu=False,
            obs_norm_parts=["proprio"],
        )
    ).eval()
    inp = flatten_agent_obs(
        np.random.randn(2, 3, P), np.random.randn(2, 3, 201), np.random.randn(2, 3, 3), np.random.randn(2, 3, 2, 9)
    )
    noise = team_correlated_noise([(2, 3)], A, 1.0, torch.Generator().manual_seed(1))
    out = m.act(inp, noise=noise)
    std = np.exp(-1.0)
    torch.testing.assert_close(out.actions, out.mean + std * noise)
    z = noise.numpy()
    expect = (-0.5 * z**2 - np.log(std) - 0.5 * np.log(2 * np.pi)).sum(-1)
    np.testing.assert_allclose(out.log_probs.numpy(), expect, rtol=1e-5, atol=1e-4)
    # rho = 1: the three agents of an env got the same noise, the two envs different noise
    d = (out.actions - out.mean).reshape(2, 3, A)
    torch.testing.assert_close(d[:, 0], d[:, 2])
    assert not torch.allclose(d[0, 0], d[1, 0])
    with pytest.raises(ValueError, match="noise must have"):
        m.act(inp, noise=noise[:5])


@pytest.mark.parametrize("rho", [0.0, 1.0])
def test_sampler_on_mover_envs_correlates_teammates_only_when_asked(rho):
    """A real MuJoCo mover rollout: log pi(a|s) depends only on eps, so with rho = 1 every
    agent of an environment has the same log-prob at every step; with rho = 0 none do."""
    from teamhoi.rl.rollout import Sampler

    cfg = load_config(
        "mover_formation",
        overrides=[
            f"shaping.team_noise_correlation={rho}",
            "envs.team_sizes=[2,3]",
            "shaping.team_noise_frame=heading",
            "shaping.team_noise_team_sizes=null",
            "envs.team_size_share=null",
            "envs.tables=[square]",
        ],
    )
    sampler = Sampler(cfg, num_envs=2, seed=0)
    res = sampler.collect(horizon=3)
    for chunk in res.chunks:
        lp = chunk.log_probs  # (T, E, n)
        spread = lp.max(axis=-1) - lp.min(axis=-1)
        if rho == 1.0:
            assert np.all(spread < 1e-4), spread
            assert abs(lp[0, 0, 0] - lp[0, 1, 0]) > 1e-3  # environments differ
        else:
            assert np.all(spread > 1e-4), spread


def _world_planar(eps_xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Heading-frame planar vectors -> world."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * eps_xy[..., 0] - s * eps_xy[..., 1], s * eps_xy[..., 0] + c * eps_xy[..., 1]], -1)


def test_table_frame_moves_the_team_the_same_way_round_the_table_whatever_its_facing():
    """rho = 1, 'table' frame: every agent's planar push has the same radial and tangential
    components about the table centre although the agents face random ways."""
    rng = np.random.default_rng(0)
    E, n = 500, 3
    angle = rng.uniform(-np.pi, np.pi, (E, n))  # where each agent stands about the centre
    yaw = rng.uniform(-np.pi, np.pi, (E, n))  # where it faces
    pos = 1.3 * np.stack([np.cos(angle), np.sin(angle)], -1)
    to_centre_world = -pos
    c, s = np.cos(-yaw), np.sin(-yaw)  # world -> heading frame
    inward = np.stack(
        [
            c * to_centre_world[..., 0] - s * to_centre_world[..., 1],
            s * to_centre_world[..., 0] + c * to_centre_world[..., 1],
        ],
        -1,
    )
    eps = team_correlated_noise(
        [(E, n)],
        4,
        1.0,
        torch.Generator().manual_seed(2),
        inward=torch.as_tensor(inward.reshape(E * n, 2), dtype=torch.float32),
    ).numpy()
    push = _world_planar(eps.reshape(E, n, 4)[..., :2], yaw)
    radial_out = pos / np.linalg.norm(pos, axis=-1, keepdims=True)
    ccw = np.stack([-radial_out[..., 1], radial_out[..., 0]], -1)
    tangential = (push * ccw).sum(-1)
    radial = (push * radial_out).sum(-1)
    np.testing.assert_allclose(tangential - tangential[:, :1], 0.0, atol=1e-5)
    np.testing.assert_allclose(radial - radial[:, :1], 0.0, atol=1e-5)
    assert tangential[:, 0].std() > 0.8  # the team draw itself varies between environments
    # yaw rate and hand height: the heading-frame team component, shared as before
    np.testing.assert_allclose(eps.reshape(E, n, 4)[..., 2:] - eps.reshape(E, n, 4)[:, :1, 2:], 0.0, atol=1e-6)


def test_table_frame_marginals_and_team_size_filter():
    rng = np.random.default_rng(1)
    groups = [(3000, 2), (1500, 4)]
    B = 3000 * 2 + 1500 * 4
    inward = torch.as_tensor(rng.normal(size=(B, 2)) * 2.0, dtype=torch.float32)
    eps = team_correlated_noise(groups, 4, 0.8, torch.Generator().manual_seed(5), inward=inward, team_sizes=[2]).numpy()
    assert abs(eps.mean()) < 0.03 and abs(eps.std() - 1.0) < 0.03
    assert abs(np.corrcoef(eps[:, 0], eps[:, 1])[0, 1]) < 0.03  # the rotation keeps dims uncorrelated
    pairs = eps[:6000].reshape(3000, 2, 4)
    assert abs(np.corrcoef(pairs[:, 0, 2], pairs[:, 1, 2])[0, 1] - 0.8) < 0.04  # pairs: correlated
    fours = eps[6000:].reshape(1500, 4, 4)
    assert abs(np.corrcoef(fours[:, 0].ravel(), fours[:, 3].ravel())[0, 1]) < 0.05  # not listed: independent
    with pytest.raises(ValueError, match="inward"):
        team_correlated_noise(groups, 4, 0.8, inward=inward[:10])


def test_table_frame_needs_the_mover():
    with pytest.raises(ConfigError, match="team_noise_frame"):
        load_config("smoke", overrides=["shaping.team_noise_frame=table"])
    with pytest.raises(ConfigError, match="team_noise_frame"):
        load_config("mover_formation", overrides=["shaping.team_noise_frame=polar"])
    cfg = load_config(
        "mover_formation", overrides=["shaping.team_noise_frame=table", "shaping.team_noise_team_sizes=[2]"]
    )
    assert cfg.shaping.team_noise_frame == "table" and cfg.shaping.team_noise_team_sizes == [2]


def test_sampler_table_frame_on_mover_envs_only_for_the_listed_team_size():
    """A real MuJoCo mover rollout, 'table' frame, rho = 1 for pairs only: the planar team
    draw is rotated per agent but keeps its length, so a pair's agents share their log-prob
    at every step while three agents do not."""
    from teamhoi.rl.rollout import Sampler

    cfg = load_config(
        "mover_formation",
        overrides=[
            "shaping.team_noise_correlation=1.0",
            "shaping.team_noise_frame=table",
            "shaping.team_noise_team_sizes=[2]",
            "envs.team_sizes=[2,3]",
            "envs.team_size_share=null",
            "envs.tables=[square]",
        ],
    )
    sampler = Sampler(cfg, num_envs=2, seed=0)
    res = sampler.collect(horizon=3)
    for chunk in res.chunks:
        spread = chunk.log_probs.max(axis=-1) - chunk.log_probs.min(axis=-1)
        if chunk.team_size == 2:
            assert np.all(spread < 1e-4), spread
        else:
            assert np.all(spread > 1e-4), spread
