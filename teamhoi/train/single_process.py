"""The single-process trainer: sampler and trainer core in one process
(`teamhoi train --single-process --preset P`).

It is the reference the distributed service must match: the service runs the same
`Sampler.collect()` on Ray actors and the same learners and callbacks
(`teamhoi.train.core`) in its gRPC services; here they are simply called in turn:

    for each iteration:
        result = sampler.collect()         # horizon T of every env group (spec 8)
        metrics = core.learn(result)       # GAE, per-team-size advantages, PPO; masked AMP
                                           # (spec 6, humanoid only); trainer callbacks
        sampler.set_policy(new weights, v+1); sampler.set_discriminators(new weights, w+1)

With `max_policy_lag = 0` this is synchronous PPO: every chunk is on-policy.

Run folder (`train.output_dir`, the layout of every mode: teamhoi.train.checkpoint_index):
`config.yaml`, `policy/ckpt_<it>.pt` + `discriminator/ckpt_<it>.pt` (see
`teamhoi.train.checkpoint`), `metrics.jsonl` / `metrics.csv`, `learning_curves.png`
(`teamhoi.train.loop`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import torch

from teamhoi.config import TrainConfig
from teamhoi.train.core import CoreHost, RunShape, TrainerCore, iteration_timing


class SingleProcessTrainer(CoreHost):
    """Sampler + trainer core of one run; `iteration()` does one collect + update."""

    def __init__(self, cfg: TrainConfig):
        # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
        from teamhoi.rl.rollout import Sampler

        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        self.sampler = Sampler(cfg)
        self.core = TrainerCore(cfg, RunShape.of_sampler(self.sampler))
        self.sync_sampler()

    def sync_sampler(self) -> None:
        """Hand the newest weights to the sampler (what Redis does in the service)."""
        policy, disc = self.core.weights()
        self.sampler.set_policy(policy, self.policy_version)
        if disc is not None:
            self.sampler.set_discriminators(disc, self.discriminator_version)

    # ------------------------------------------------------------------ one iteration
    def iteration(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        result = self.sampler.collect()
        t_collect = time.perf_counter() - t0
        metrics = self.core.learn(result)
        self.sync_sampler()
        metrics.update(iteration_timing(result.agent_steps, t_collect, time.perf_counter() - t0))
        return metrics

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return self.core.state_dict(self.sampler.state_dict())

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.core.load_learners(state)
        self.sampler.load_state_dict(state["sampler"])
        self.core.load_counters(state)
        # The sampler's weights come from the learner (not from the sampler's pickle) so
        # there is one source of truth; versions are part of the learner state.
        self.sync_sampler()

    def save(self, run_dir: str | Path) -> Path:
        return self.core.save(run_dir, self.sampler.state_dict())

    def close(self) -> None:
        """Nothing to stop (the pipelined trainer's interface)."""
