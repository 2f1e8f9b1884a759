"""Plain helpers for learner tests, importable as `chunk_factory` (tests/ is on sys.path under
pytest): `_net_cfg(**kw)`, a small NetworkConfig, and `_make_chunks(...)`, RolloutChunks whose
actions, log-probs and values come from a model, as a sampler's would. tests/conftest.py
serves them as the fixtures `net_cfg` / `make_chunks`; modules whose spawned replicas unpickle
functions that call them import them from here."""

from __future__ import annotations

import numpy as np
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
