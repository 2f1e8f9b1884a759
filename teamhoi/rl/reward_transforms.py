"""What the sampler makes of the environment's rewards before they reach GAE: one place.

The PPO reward of one agent step (spec 5, 6, 8):

    r = w_task r_task + w_style r_style  [+ gamma V(s_T) at a time-limit truncation]

- the task / style weighting of spec 5 (`ppo.task_reward_weight`, `ppo.style_reward_weight`;
  0.5 / 0.5; the mover, which has no style reward, uses 1 / 0);
- partial-episode bootstrapping (`ppo.bootstrap_truncated`, Pardo et al. 2018): an episode cut
  by the time limit (not a fall) gets gamma times the critic's value of its last observation
  added to its last reward, which is what the reference's next value x (1 - terminated) does;
  false ends the return there as after a fall.

The chunk carries both the raw task / style rewards and this combined reward; the learner's
GAE (teamhoi.rl.advantages) reads only the combined one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class RewardTransform:
    task_weight: float
    style_weight: float
    gamma: float
    bootstrap_truncated: bool

    @classmethod
    def from_config(cls, ppo: Any) -> RewardTransform:
        """From a run config's PPO section."""
        return cls(
            float(ppo.task_reward_weight),
            float(ppo.style_reward_weight),
            float(ppo.gamma),
            bool(ppo.bootstrap_truncated),
        )

    def combined(self, task: np.ndarray, style: np.ndarray, truncation_values: np.ndarray | None) -> np.ndarray:
        """(E, n) float32 PPO reward of one step; `truncation_values`: V(last observation) of the
        environments the time limit cut (zeros elsewhere), None when none was cut or
        bootstrapping is off."""
        reward = self.task_weight * task + self.style_weight * style
        if truncation_values is not None:
            reward = reward + self.gamma * truncation_values
        return reward.astype(np.float32)

    def combined_mean(self, task_mean: float, style_mean: float) -> float:
        """The weighted reward of the means (the logged `reward/combined`, no bootstrap)."""
        return self.task_weight * task_mean + self.style_weight * style_mean
