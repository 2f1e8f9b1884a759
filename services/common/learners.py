"""Building the learners of a run exactly as the single-process trainer does.

With the same seed the service must start from the same weights as
`teamhoi.train.single_process.SingleProcessTrainer` (issue #5 part 6: equal PPO batch
statistics in the first iteration). The trainer seeds the global RNGs, builds its Sampler
(whose inference copies of the policy and the discriminators draw from the global torch
RNG), then the learner's actor-critic, then the discriminators. We replay that order,
with a one-environment-per-group probe sampler (environments use their own generators, so
their count does not change the global RNG stream), and keep the probe's dimensions.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)


@dataclass
class RunLearners:
    ppo: Any  # teamhoi.rl.ppo.PPOLearner
    disc: Any | None  # teamhoi.rl.amp.DiscriminatorLearner (None without AMP)
    proprio_dim: int
    action_dim: int
    device: str


def build_run_learners(cfg) -> RunLearners:
    from teamhoi.rl.rollout import Sampler, build_actor_critic
    from teamhoi.train.single_process import build_discriminator_learner, build_ppo_learner, seed_everything

    device = cfg.resolved_device()
    if cfg.select_best_window:
        # The judge needs every finished episode's end-of-episode r_form, which rollout
        # chunks do not carry; the service keeps the average / last weights only.
        log.warning("select_best_window=%d is a single-process / pipelined trainer setting: the distributed "
                    "service does not keep a best snapshot; its checkpoints hold the averaged and last weights",
                    cfg.select_best_window)
    seed_everything(cfg.seed)
    probe = Sampler(cfg, num_envs=1)
    model = build_actor_critic(cfg, probe.obs_dims.proprio, probe.action_dim)
    ppo = build_ppo_learner(cfg, model, device)
    disc = build_discriminator_learner(cfg, device) if probe.use_amp else None
    dims = (int(probe.obs_dims.proprio), int(probe.action_dim))
    del probe
    return RunLearners(ppo, disc, dims[0], dims[1], device)
