"""The unit of experience exchanged between samplers and learners: one `RolloutChunk` per
environment group (one team size, one table) per iteration.

Shared by the single-process trainer, the Ray rollout actor (which serialises chunks to the
learner and discriminator services, `proto/teamhoi/v1`) and the PPO / AMP learners. Column
names are the dataclass field names; `teamhoi.rl.columns` lists them for the proto codec.

Shapes: T = horizon (spec 8: 32), E = environments in the group, n = team size,
P = proprio width (223 for the humanoid), A = action width (28 for the humanoid).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass
class RolloutChunk:
    team_size: int
    table: str
    policy_version: int  # version of the policy weights that produced the actions
    discriminator_version: int  # version of the discriminators that gave the style reward
    obs_proprio: np.ndarray  # (T, E, n, P) float32, raw (un-normalised) observations
    obs_object: np.ndarray  # (T, E, n, 201)
    obs_goal: np.ndarray  # (T, E, n, 3)
    obs_teammates: np.ndarray  # (T, E, n, n-1, 9)
    actions: np.ndarray  # (T, E, n, A) float32 sampled actions (before clipping to [-1, 1])
    log_probs: np.ndarray  # (T, E, n) log pi(a|s) under policy_version
    values: np.ndarray  # (T, E, n) critic values, de-normalised (reward units)
    task_rewards: np.ndarray  # (T, E, n) raw weighted task reward (spec 5)
    style_rewards: np.ndarray  # (T, E, n) blended style reward (spec 6)
    rewards: np.ndarray  # (T, E, n) combined reward 0.5 task + 0.5 style (spec 5), + gamma V(final obs) at time-limit truncations with ppo.bootstrap_truncated
    dones: np.ndarray  # (T, E) bool: the episode ended with step t (terminated or truncated)
    bootstrap_values: np.ndarray  # (E, n) de-normalised values of the observation after step T-1
    amp_windows: np.ndarray | None  # (T, E, n, 625) agent AMP windows, newest frame first
    np_dist_windows: np.ndarray | None  # (T, E, n, 5) d_np of the window's frames
    # The object state obs_object and obs_teammates are functions of (teamhoi.rl.wire):
    # what the wire carries instead of them; None for chunks not made by a sampler.
    table_pose: np.ndarray | None = None  # (T, E, 7) float64 position | quaternion
    agent_roots: np.ndarray | None = None  # (T, E, n, 4) float64 root position | heading yaw
    hand_vectors: np.ndarray | None = None  # (T, E, n, 6) float32
    rim_roll: np.ndarray | None = None  # (T, E, n) uint8 perimeter index shown first

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[0])

    @property
    def num_envs(self) -> int:
        return int(self.actions.shape[1])

    @property
    def num_agent_steps(self) -> int:
        return int(self.actions.shape[0] * self.actions.shape[1] * self.actions.shape[2])

    def array_fields(self) -> dict[str, np.ndarray]:
        """Every array column by name (None columns left out)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                out[f.name] = v
        return out
