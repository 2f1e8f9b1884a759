"""Helpers shared by several test modules, as fixtures (a test names the helper it uses as a
parameter; no test module imports another).

- `net_cfg(**kw)`: a small `NetworkConfig` (proprio 8, action 3, two layers) for learner tests;
- `make_chunks(model, team_sizes, T, E, seed, reward_fn)`: `RolloutChunk`s whose actions,
  log-probs and values come from `model`, as a sampler's would;
- `mover_scene(n, table, root_xy, yaw)`: one mover scene in MuJoCo after a reset write,
  `(model, MoverBatch, MjData, RawStateBuffers)` with the raw state read;
- `ray_session` / `ray_session_two_cpus`: a local Ray of one / two CPUs for a test module;
- `scrape(port)`: the text a service's Prometheus endpoint serves on loopback, and
  `metric(text, line_prefix)`: the value of the first exported line with that prefix (an
  AssertionError naming it when it is not exported).

Markers (pyproject.toml): `integration` (real Redis / gRPC / Ray on loopback), `slow` (long
trainings: left out of a plain `pytest` run, run by CI, `.ci/run`), `manual` (kept out of
CI, each with its reason).
"""

from __future__ import annotations

import os
import urllib.request

import numpy as np
import pytest
import torch

PROPRIO_DIM, ACTION_DIM = 8, 3


def _net_cfg(**kw):
    from teamhoi.nn.actor_critic import NetworkConfig

    base = dict(
        proprio_dim=PROPRIO_DIM,
        action_dim=ACTION_DIM,
        tokenizer_hidden=(32, 32),
        head_hidden=(64, 32),
        ffn_dim=64,
        num_layers=2,
        max_team_size=4,
        init="torch",
        tokenizer_final_relu=False,
        obs_norm_parts=["proprio"],
    )
    base.update(kw)
    return NetworkConfig(**base)


def _make_chunks(model, team_sizes=(1, 2, 3), T=4, E=3, seed=0, reward_fn=None):
    from teamhoi.nn.actor_critic import flatten_agent_obs
    from teamhoi.rl.batch import RolloutChunk

    P, A = model.cfg.proprio_dim, model.cfg.action_dim
    rng = np.random.default_rng(seed)
    g = torch.Generator().manual_seed(seed)
    chunks = []
    for n in team_sizes:
        obs = dict(
            proprio=rng.normal(size=(T, E, n, P)),
            object=rng.normal(size=(T, E, n, 201)),
            goal=rng.normal(size=(T, E, n, 3)),
            teammates=rng.normal(size=(T, E, n, n - 1, 9)),
        )
        obs = {k: v.astype(np.float32) for k, v in obs.items()}
        out = model.act(flatten_agent_obs(obs["proprio"], obs["object"], obs["goal"], obs["teammates"]), generator=g)
        actions = out.actions.numpy().reshape(T, E, n, A)
        rewards = (reward_fn(actions) if reward_fn else rng.normal(size=(T, E, n))).astype(np.float32)
        chunks.append(
            RolloutChunk(
                team_size=n,
                table="square",
                policy_version=0,
                discriminator_version=0,
                obs_proprio=obs["proprio"],
                obs_object=obs["object"],
                obs_goal=obs["goal"],
                obs_teammates=obs["teammates"],
                actions=actions,
                log_probs=out.log_probs.numpy().reshape(T, E, n),
                values=out.values.numpy().reshape(T, E, n),
                task_rewards=rewards,
                style_rewards=np.zeros_like(rewards),
                rewards=rewards,
                dones=rng.random((T, E)) < 0.2,
                bootstrap_values=rng.normal(size=(E, n)).astype(np.float32),
                amp_windows=None,
                np_dist_windows=None,
            )
        )
    return chunks


def _mover_scene(n, table, root_xy, yaw):
    import mujoco

    from teamhoi.sim.bodies import build_scene
    from teamhoi.sim.mover import MoverBatch
    from teamhoi.sim.raw_state import RawStateBuffers

    m = build_scene(n, table, "mover")
    b = MoverBatch.create(m, n, 1)
    d = mujoco.MjData(m)
    raw = RawStateBuffers(m, 1)
    b.write_reset(d, np.asarray(root_xy, float), np.asarray(yaw, float), np.array([0.0, 0.0, 0.85]))
    raw.read([d])
    return m, b, d, raw


@pytest.fixture
def net_cfg():
    return _net_cfg


@pytest.fixture
def make_chunks():
    return _make_chunks


@pytest.fixture
def mover_scene():
    return _mover_scene


def _scrape(port: int) -> str:
    return urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()


def _metric(text: str, line_prefix: str) -> float:
    for line in text.splitlines():
        if line.startswith(line_prefix):
            return float(line.rsplit(" ", 1)[1])
    raise AssertionError(f"{line_prefix} not exported")


@pytest.fixture
def scrape():
    return _scrape


@pytest.fixture
def metric():
    return _metric


def _local_ray(num_cpus: int):
    """A local Ray whose workers import this repository, as the launcher's own session does."""
    ray = pytest.importorskip("ray")
    import services.run.launcher as launcher

    os.environ["PYTHONPATH"] = os.pathsep.join([str(launcher.REPO_ROOT), os.environ.get("PYTHONPATH", "")])
    ray.init(num_cpus=num_cpus, include_dashboard=False, logging_level="WARNING")
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def ray_session():
    """A local Ray of one CPU for a test module."""
    yield from _local_ray(1)


@pytest.fixture(scope="module")
def ray_session_two_cpus():
    """A local Ray of two CPUs, for a module whose runs hold two actors at once."""
    yield from _local_ray(2)
