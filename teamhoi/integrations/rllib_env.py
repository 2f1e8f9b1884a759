"""RLlib MultiAgentEnv wrapper of the carrying task (imported on demand: needs ray[rllib]).

`TeamHOIMultiAgentEnv(config)` exposes one carrying episode at a time to RLlib (new API
stack, ray 2.60): agents "agent_0" .. "agent_{n-1}", with the team size n sampled uniformly
from `team_sizes` at every reset, so `agents` varies per episode within `possible_agents`
("agent_0" .. "agent_{max_team_size-1}"). It holds one CarryEnv (num_envs = 1,
auto_reset = False) per team size, built once.

Observation of each agent: one flat float32 Box (the same for every agent and team size):

    [ proprio (P) | object (201) | goal (3) | teammates ((N-1) x 9) | mask (N-1) | count (1) ]

with N = max_team_size, P = 223 (humanoid) or 10 (mover). The teammate blocks are the
agent's n-1 teammates in index order (self dropped, spec 4.4) followed by zero padding up to
N-1 blocks (the reference's zero-padding scheme, spec 7); mask[j] = 1 for a real teammate
block and 0 for padding; count = n / N. Action: Box(-1, 1, (A,)) with A = 28 (humanoid) or
4 (mover). Reward: the task reward r_task of spec 5 only (the style reward needs the
discriminators, which live in the training service, not in this wrapper). Infos per agent:
"d_np" (the agent's distance to the nearest table perimeter point, spec 5) and "team_size";
on the last step of an episode also "episode_metrics" (spec 10, a dict).

Config keys (RLlib EnvContext or dict): team_sizes (list of int, default [2, 3, 4]),
max_team_size (default max(team_sizes)), table ("round"), stage ("stage2"),
body ("humanoid" | "mover", default "humanoid"), seed (0), episode_length (None = stage's).
Unknown keys are an error.

Seeds. Every copy of the environment draws its own episodes: its generators (team size,
reset distribution, CarryEnv) are seeded from (seed, worker_index, vector_index, ordinal),
with seed the config's at construction and the argument of `reset(seed=...)` later;
worker_index and vector_index come from the RLlib EnvContext, and ordinal counts the copies
this process built from an EnvContext with the same (config seed, worker_index,
vector_index). RLlib 2.60 needs all three:

- its MultiAgentEnvRunner hands every sub-environment of its vector env the SAME
  EnvContext (vector_index 0), so only the ordinal tells them apart;
- its environment check (on by default) resets every copy with seed=42, and with
  `.debugging(seed=s)` the first reset of sub-environment i of runner w gets s + w + i,
  values that repeat across runners; mixed with (worker_index, ordinal) they do not.

A plain dict config counts as worker 0, vector 0, ordinal 0: reproducible as given
(`reset(seed=s)` draws the same episode on every such copy).
"""

from __future__ import annotations

import dataclasses
import logging
from collections import Counter
from typing import Any

import gymnasium as gym
import numpy as np
from ray.rllib.env.env_context import EnvContext
from ray.rllib.env.multi_agent_env import MultiAgentEnv

from teamhoi.task.env import NO_TERMINATION_STEPS, AgentObs, CarryEnv, EnvConfig

CONFIG_KEYS = ("team_sizes", "max_team_size", "table", "stage", "body", "seed", "episode_length")
DEFAULTS: dict[str, Any] = {
    "team_sizes": [2, 3, 4],
    "table": "round",
    "stage": "stage2",
    "body": "humanoid",
    "seed": 0,
    "episode_length": None,
}

INFO_D_NP = "d_np"  # per-agent info key: distance to the nearest perimeter point (spec 5)
INFO_TEAM_SIZE = "team_size"
INFO_EPISODE_METRICS = "episode_metrics"

log = logging.getLogger(__name__)

# Copies built per (seed, worker_index, vector_index) from an RLlib EnvContext in this process.
_CONTEXT_COPIES: Counter = Counter()


def copy_seed_sequence(seed: int, worker_index: int, vector_index: int, ordinal: int) -> np.random.SeedSequence:
    """The seed sequence of one environment copy for a construction or reset seed (module
    docstring, "Seeds")."""
    return np.random.SeedSequence([int(seed), int(worker_index), int(vector_index), int(ordinal)])


def agent_id(i: int) -> str:
    return f"agent_{i}"


def flat_obs_dim(proprio: int, object_dim: int, goal: int, teammate: int, max_team_size: int) -> int:
    return proprio + object_dim + goal + (max_team_size - 1) * (teammate + 1) + 1


def flatten_agent_obs(obs: AgentObs, max_team_size: int) -> np.ndarray:
    """(n, D) flat observations of environment 0 of `obs` (layout: module docstring)."""
    n = obs.object.shape[1]
    N = max_team_size
    tm = np.zeros((n, N - 1, obs.teammates.shape[-1]), dtype=np.float32)
    tm[:, : n - 1] = obs.teammates[0]
    mask = np.zeros((n, N - 1), dtype=np.float32)
    mask[:, : n - 1] = 1.0
    count = np.full((n, 1), n / N, dtype=np.float32)
    return np.concatenate([obs.proprio[0], obs.object[0], obs.goal[0], tm.reshape(n, -1), mask, count], axis=-1).astype(
        np.float32
    )


class TeamHOIMultiAgentEnv(MultiAgentEnv):
    """The carrying task as an RLlib multi-agent environment (see module docstring)."""

    def __init__(self, config: dict | None = None):
        super().__init__()
        cfg = dict(config or {})
        unknown = sorted(set(cfg) - set(CONFIG_KEYS))
        if unknown:
            raise ValueError(f"TeamHOIMultiAgentEnv: unknown config keys {unknown}; allowed keys: {list(CONFIG_KEYS)}")
        defaulted = {k: v for k, v in DEFAULTS.items() if k not in cfg}
        if defaulted:
            log.info("TeamHOIMultiAgentEnv: using defaults for %s", defaulted)
        cfg = {**DEFAULTS, **cfg}
        team_sizes = [int(n) for n in cfg["team_sizes"]]
        if not team_sizes:
            raise ValueError("TeamHOIMultiAgentEnv: team_sizes must list at least one team size in 1..16")
        self.max_team_size = int(cfg.get("max_team_size", max(team_sizes)))
        if self.max_team_size < max(team_sizes):
            raise ValueError(
                f"TeamHOIMultiAgentEnv: max_team_size ({self.max_team_size}) must be >= max(team_sizes) ({max(team_sizes)})"
            )
        self.team_sizes = sorted(set(team_sizes))
        seed = int(cfg["seed"])
        if seed < 0:
            raise ValueError(f"TeamHOIMultiAgentEnv: seed must be >= 0, got {seed}")
        if isinstance(config, EnvContext):
            self.worker_index, self.vector_index = int(config.worker_index or 0), int(config.vector_index or 0)
            key = (seed, self.worker_index, self.vector_index)
            self.copy_ordinal = _CONTEXT_COPIES[key]
            _CONTEXT_COPIES[key] += 1
        else:
            self.worker_index = self.vector_index = self.copy_ordinal = 0
        seeds = copy_seed_sequence(seed, self.worker_index, self.vector_index, self.copy_ordinal)
        self._rng, env_seeds = self._generators(seeds)
        self._envs: dict[int, CarryEnv] = {}
        for n in self.team_sizes:
            self._envs[n] = CarryEnv(
                EnvConfig(
                    team_size=n,
                    table=cfg["table"],
                    stage=cfg["stage"],
                    num_envs=1,
                    body=cfg["body"],
                    seed=env_seeds[n],
                    episode_length=cfg["episode_length"],
                    auto_reset=False,
                    fall_grace_steps=NO_TERMINATION_STEPS,
                    grace_table_height=True,
                )
            )
        any_env = self._envs[self.team_sizes[0]]
        d = any_env.obs_dims
        self.obs_dim = flat_obs_dim(d.proprio, d.object, d.goal, d.teammate, self.max_team_size)
        self.possible_agents = [agent_id(i) for i in range(self.max_team_size)]
        self.agents: list[str] = []
        obs_space = gym.spaces.Box(-np.inf, np.inf, (self.obs_dim,), np.float32)
        act_space = gym.spaces.Box(-1.0, 1.0, (any_env.action_dim,), np.float32)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: act_space for a in self.possible_agents}
        self._env: CarryEnv | None = None

    def _generators(self, seeds: np.random.SeedSequence) -> tuple[np.random.Generator, dict[int, int]]:
        """The team-size generator and one CarryEnv seed per team size, from one sequence."""
        children = seeds.spawn(1 + len(self.team_sizes))
        env_seeds = {n: int(c.generate_state(1)[0] % (2**31 - 1)) for n, c in zip(self.team_sizes, children[1:])}
        return np.random.default_rng(children[0]), env_seeds

    @property
    def team_size(self) -> int:
        return len(self.agents)

    def _obs_dict(self, obs: AgentObs) -> dict[str, np.ndarray]:
        flat = flatten_agent_obs(obs, self.max_team_size)
        return {a: flat[i] for i, a in enumerate(self.agents)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            if int(seed) < 0:
                raise ValueError(f"TeamHOIMultiAgentEnv.reset: seed must be >= 0, got {seed}")
            self._rng, env_seeds = self._generators(
                copy_seed_sequence(seed, self.worker_index, self.vector_index, self.copy_ordinal)
            )
            for n, env in self._envs.items():
                env.seed(env_seeds[n])
        n = int(self._rng.choice(self.team_sizes))
        self._env = self._envs[n]
        self.agents = [agent_id(i) for i in range(n)]
        step = self._env.reset()
        return self._obs_dict(step.obs), self._infos(step)

    def _infos(self, step) -> dict[str, dict[str, Any]]:
        n = self.team_size
        return {a: {INFO_D_NP: float(step.np_dist[0, i]), INFO_TEAM_SIZE: n} for i, a in enumerate(self.agents)}

    def step(self, action_dict: dict[Any, Any]):  # MultiAgentEnv's signature: keyed by agent id
        if self._env is None:
            raise RuntimeError("call reset() before step()")
        missing = [a for a in self.agents if a not in action_dict]
        extra = [a for a in action_dict if a not in self.agents]
        if missing or extra:
            raise ValueError(f"actions needed for exactly {self.agents}; missing {missing}, unexpected {extra}")
        actions = np.stack([np.asarray(action_dict[a], dtype=np.float32) for a in self.agents])[None]
        step = self._env.step(actions)
        obs = self._obs_dict(step.obs)
        rewards = {a: float(step.task_reward[0, i]) for i, a in enumerate(self.agents)}
        term, trunc = bool(step.terminated[0]), bool(step.truncated[0])
        terminateds = {a: term for a in self.agents}
        truncateds = {a: trunc for a in self.agents}
        terminateds["__all__"], truncateds["__all__"] = term, trunc
        infos = self._infos(step)
        if step.episode_metrics:
            m = dataclasses.asdict(step.episode_metrics[0])
            for a in self.agents:
                infos[a][INFO_EPISODE_METRICS] = m
        return obs, rewards, terminateds, truncateds, infos
