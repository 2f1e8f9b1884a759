"""The batch of one training iteration, computed without training (`teamhoi config show
--schedule`, issue 33): how many environments a config steps, the rows and agent steps one
iteration yields, how the PPO learner splits them into minibatches and how many discriminator
steps follow.

It is a dry run of the learner's own code, not a second formula: the environment layout is
`EnvGroupsConfig.group_envs` (the sampler's groups), the batch's rows are laid out as
`teamhoi.rl.ppo.build_batch` lays them (chunk by chunk, horizon x environments rows of n
agents each), the minibatch count is `teamhoi.rl.ppo.minibatches_per_epoch` and one epoch is
split by `row_minibatches` (or the agent-sample permutation) exactly as `PPOLearner.update_batch`
splits it; the discriminator steps are `ppo_gradient_steps`, which
`DiscriminatorLearner.ppo_steps` returns for the per-PPO-minibatch schedule.

The reference (sail-sg/TeamHOI: its README trains --num_envs 1024, cfg/teamhoi.yaml
horizon_length 32 and minibatch_size 16384, learning/common_agent.py 8192 when more than four
agents): 32768 rows per iteration, 2 / 2 / 4 minibatches per epoch in stage 1 / 2 / fine-tune,
6 epochs, one discriminator step per minibatch: 12 / 12 / 24.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from teamhoi.rl.ppo import minibatches_per_epoch, ppo_gradient_steps, row_minibatches


@dataclass(frozen=True)
class IterationSchedule:
    """One iteration of a config (module docstring)."""

    groups: tuple[tuple[int, str, int], ...]  # (team size, table, environments)
    envs: int
    rows: int  # environment rows (one environment at one step, all its agents)
    agent_steps: int  # agent samples
    minibatches_per_epoch: int
    minibatch_rows: tuple[int, ...]  # rows of each minibatch of one (dry-run) epoch
    minibatch_agent_steps: tuple[int, ...]  # agent samples of each
    ppo_steps: int  # gradient steps of the PPO update
    discriminator_steps: int  # D_masked's steps (D_full's at most as many); 0 without AMP

    def line(self) -> str:
        return (
            f"schedule: envs {self.envs}, rows per iteration {self.rows}, agent-steps per iteration "
            f"{self.agent_steps}, minibatches per epoch {self.minibatches_per_epoch}, discriminator steps per "
            f"iteration {self.discriminator_steps}"
        )


def batch_rows(groups: list[tuple[int, str, int]], horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(row_starts, row_sizes) of one iteration's batch, in `build_batch`'s order."""
    sizes = np.concatenate([np.full(horizon * e, n, dtype=np.int64) for n, _, e in groups])
    return torch.as_tensor(np.cumsum(sizes) - sizes), torch.as_tensor(sizes)


def iteration_schedule(cfg, seed: int = 0) -> IterationSchedule:
    """The schedule of one iteration of run config `cfg` (a `teamhoi.config.TrainConfig`);
    `seed` only picks the dry run's permutation (the counts do not depend on it)."""
    groups = cfg.envs.group_envs()
    T = int(cfg.ppo.horizon)
    starts, sizes = batch_rows(groups, T)
    rows, samples = int(sizes.shape[0]), int(sizes.sum())
    ppo, step = cfg.ppo, cfg.ppo_step_minibatch()
    num_mb = minibatches_per_epoch(rows, samples, step, ppo.minibatch_unit)
    gen = torch.Generator().manual_seed(int(seed))
    if ppo.minibatch_unit == "env_rows":
        splits = row_minibatches(starts, sizes, num_mb, gen)
    else:
        splits = list(torch.tensor_split(torch.randperm(samples, generator=gen), num_mb))
    mb_rows = tuple(int(torch.isin(idx, starts).sum()) for idx in splits)
    mb_samples = tuple(int(idx.numel()) for idx in splits)
    amp = cfg.amp
    if not amp.enabled:
        d_steps = 0
    elif amp.schedule == "per_ppo_minibatch":
        d_steps = ppo_gradient_steps(ppo.epochs, rows, samples, step, ppo.minibatch_unit)
    else:  # "epochs": passes over the iteration's agent windows (DiscriminatorLearner._train_epochs)
        d_steps = amp.epochs * max(1, math.ceil(samples / amp.minibatch_size))
    return IterationSchedule(
        groups=tuple(groups),
        envs=sum(e for _, _, e in groups),
        rows=rows,
        agent_steps=samples,
        minibatches_per_epoch=num_mb,
        minibatch_rows=mb_rows,
        minibatch_agent_steps=mb_samples,
        ppo_steps=ppo_gradient_steps(ppo.epochs, rows, samples, step, ppo.minibatch_unit),
        discriminator_steps=d_steps,
    )
