"""envs.team_size_draw='per_reset' (spec 3; teamhoi.rl.team_size_draw): every environment
that resets draws its next team size uniformly and moves to that size's group at the end of
the iteration. Real MuJoCo environments (mover body) throughout."""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import pytest
import torch
from tiny_settings import TINY_NETWORK

from teamhoi.config import ConfigError, load_config

SMALL = [
    "envs.team_size_share=null",
    "envs.agents_per_group=null",
    "envs.tables=[square]",
    *TINY_NETWORK,
    "network.max_team_size=3",
    "envs.eval_team_sizes=[]",
    "torch_threads=1",
]


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the tiny networks of these tests run faster on one thread
    yield
    torch.set_num_threads(threads)


def _cfg(*extra: str):
    return load_config("mover_formation", overrides=SMALL + list(extra))


def _per_env_arrays(obj, num_envs: int, prefix: str = "") -> dict[str, tuple]:
    """name -> shape of every numpy array attribute of `obj` (and of its raw buffers and
    tracker) whose leading dimension is num_envs."""
    out = {}
    for name, value in vars(obj).items():
        if isinstance(value, np.ndarray) and value.ndim and value.shape[0] == num_envs:
            out[prefix + name] = value.shape
    for sub in ("raw", "tracker"):
        if hasattr(obj, sub):
            out.update(_per_env_arrays(getattr(obj, sub), num_envs, f"{prefix}{sub}."))
    return out


def test_regroup_keeps_the_kept_rows_and_resets_the_new_ones():
    from teamhoi.task.env import CarryEnv

    cfg = _cfg("envs.team_sizes=[2]", "envs.episode_length=50")
    env = CarryEnv(cfg.envs.env_config(2, "square", 7, seed=3))  # 7: no other dimension of the env
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(3):
        last = env.step(env.random_actions(rng))
    per_env = _per_env_arrays(env, 7)
    assert {"target", "step_count", "np_window", "raw.qpos", "tracker._length"} <= set(per_env)
    keep = np.array([5, 0, 3])
    saved = {name: getattr(env, name)[keep].copy() for name in ("target", "step_count", "np_window", "putdown")}
    qpos = [env.datas[i].qpos.copy() for i in keep]
    proprio = last.obs.proprio[keep]

    step = env.regroup(keep, 2)
    assert env.num_envs == 5 and len(env.datas) == 5 and env.cfg.num_envs == 5
    after = _per_env_arrays(env, 5)
    assert set(per_env) <= set(after), f"per-environment arrays not regrouped: {set(per_env) - set(after)}"
    for name, value in saved.items():
        np.testing.assert_array_equal(getattr(env, name)[:3], value, err_msg=name)
    for i in range(3):
        np.testing.assert_array_equal(env.datas[i].qpos, qpos[i])
    np.testing.assert_array_equal(step.obs.proprio[:3], proprio)  # the kept rows' inputs are unchanged
    assert env.step_count[3:].tolist() == [0, 0] and step.obs.proprio.shape[:2] == (5, 2)
    out = env.step(env.random_actions(rng))  # and it steps on
    assert out.obs.proprio.shape[:2] == (5, 2) and env.step_count.tolist() == [4, 4, 4, 1, 1]


def test_share_of_environment_steps_follows_episode_length():
    """Two team sizes whose episodes last 4 and 20 steps: under the reference's draw a size's
    share of environment-steps is L_n / sum L_m (1/6 for the short one); the fixed mode
    gives each size its half. The filler steps (teamhoi.rl.team_size_draw) move the share by
    at most (K - 1) / K * (T - 1) steps per episode: with T = 2, K = 2 that is 0.5, so the
    share lies in [L_1 / (L_1 + L_2 + 0.5), (L_1 + 0.5) / (L_1 + L_2 + 0.5)] = [0.163, 0.184],
    widened by three standard deviations of the draw's sampling noise (the fraction of
    short episodes among N, binomial, through the share's slope in it)."""
    from teamhoi.rl.rollout import Sampler

    T, K = 2, 2
    cfg = _cfg(
        "envs.team_sizes=[1,2]",
        "envs.envs_per_group=16",
        "envs.episode_length=20",
        f"ppo.horizon={T}",
        "envs.stagger_episodes=false",
        "envs.team_size_draw=per_reset",
    )
    sampler = Sampler(cfg)
    sampler.envs[0].episode_length = 4  # the one-agent group's episodes end after 4 steps (a test env setting)
    steps, lengths = defaultdict(int), defaultdict(list)
    for _ in range(100):
        result = sampler.collect()
        assert sum(c.obs_proprio.shape[1] for c in result.chunks) == 32  # the pool is constant
        for c in result.chunks:
            # every environment holds exactly its group's team size
            assert c.obs_proprio.shape[2] == c.team_size and c.obs_teammates.shape[3] == c.team_size - 1
            steps[c.team_size] += c.obs_proprio.shape[0] * c.obs_proprio.shape[1]
        for ep in result.episodes:
            lengths[ep.team_size].append(ep.length)
    L1, L2 = np.mean(lengths[1]), np.mean(lengths[2])
    assert (L1, L2) == (4.0, 20.0)  # nothing else ends the mover's episodes here
    share = steps[1] / (steps[1] + steps[2])
    filler = (K - 1) / K * (T - 1)
    episodes = len(lengths[1]) + len(lengths[2])
    slope = L1 * L2 / ((L1 + L2) / 2) ** 2  # d share / d (fraction of short episodes) at 1/2
    noise = 3 * slope * math.sqrt(0.25 / episodes)
    low, high = L1 / (L1 + L2 + filler) - noise, (L1 + filler) / (L1 + L2 + filler) + noise
    assert low <= share <= high, (share, low, high, L1 / (L1 + L2))
    assert high < 0.25  # far from the fixed mode's 0.5


def test_draws_are_deterministic_under_a_seed():
    from teamhoi.rl.rollout import Sampler

    cfg = _cfg(
        "envs.team_sizes=[1,3]",
        "envs.envs_per_group=3",
        "envs.episode_length=5",
        "ppo.horizon=3",
        "envs.team_size_draw=per_reset",
    )
    runs = []
    for _ in range(2):
        s = Sampler(cfg)
        runs.append([[c.obs_proprio.shape[1] for c in s.collect().chunks] for _ in range(6)])
    assert runs[0] == runs[1]
    assert len({tuple(r) for r in runs[0]}) > 1  # the groups did change size


def test_per_reset_is_refused_with_a_fixed_share_and_in_the_services(tmp_path):
    import argparse

    from teamhoi.commands.preflight import check_train
    from teamhoi.errors import UserError

    with pytest.raises(ConfigError, match=r"envs.team_size_share: .* per_reset"):
        load_config("mover_formation", overrides=["envs.team_size_draw=per_reset"])  # its preset sets a share
    cfg = _cfg("envs.team_sizes=[1,3]", "envs.team_size_draw=per_reset", f"output_dir={tmp_path / 'run'}")
    with pytest.raises(UserError, match=r"envs.team_size_draw='per_reset' runs with --single-process or --pipelined"):
        check_train(argparse.Namespace(single_process=False, pipelined=False, local=True, cluster=False), cfg)
