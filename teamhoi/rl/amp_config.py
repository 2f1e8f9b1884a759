"""The AMP section's schema (spec 6): declared once here, used by the run config
(teamhoi.config composes it as `TrainConfig.amp`), the discriminator learner
(teamhoi.rl.amp.DiscriminatorLearner) and the samplers (style reward, frame clamp).

Defaults are the method's (spec 6 / the reference). The learner also reads fields that are
not keys of the section: `device` and `seed` (run-level, from train.*) and the PPO
minibatching that the per-PPO-minibatch schedule follows (`ppo_*`, derived from the `ppo`
section); `AMPConfig.from_config` is the one builder that fills them in.

Torch-free, so that building and validating a config stays light.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from teamhoi.rl.group_config import ReplicaGroupConfig
from teamhoi.rl.ppo_config import AUTOCASTS, MINIBATCH_UNITS, PPOConfig, check_device
from teamhoi.schema import config_field as _f
from teamhoi.schema import validate_fields, with_run_values

SCHEDULES = ("per_ppo_minibatch", "epochs")


@dataclass
class AMPConfig(ReplicaGroupConfig):
    """The `amp` section of the run config and the settings of `DiscriminatorLearner` (spec 6);
    its learner-group fields (`replicas`, `group_address`, `group_timeout_s`) are
    `ReplicaGroupConfig`'s, shared with the `learner` section."""

    enabled: bool = _f(
        True,
        help="train D_full / D_masked and add the style reward; must be false for the mover body (no AMP features)",
    )
    far_motions: str = _f(
        "far_table_stage1.yaml",
        help="reference set of D_full: YAML under assets/motions/ (or a path); stage 1 "
        "uses far_table_stage1.yaml, later stages far_table.yaml (spec 6, 9)",
    )
    near_motions: str = _f(
        "near_table_stage1.yaml",
        help="reference set of D_masked: near_table_stage1.yaml in stage 1, near_table.yaml later (spec 6, 9)",
    )
    hidden_sizes: list[int] = _f(
        factory=lambda: [1024, 512],
        item_min=1,
        item_max=65536,
        nonempty=True,
        help="discriminator MLP hidden widths (spec 6: 1024-512, ReLU)",
    )
    learning_rate: float = _f(
        2e-5, min=1e-8, max=1e-1, help="discriminator Adam learning rate (the reference uses the policy's)"
    )
    loss_weight: float = _f(5.0, min=0.0, max=1e4, help="discriminator loss weight (spec 6: 5)")
    gradient_penalty: float = _f(5.0, min=0.0, max=1e4, help="gradient penalty on demo inputs (spec 6: 5)")
    logit_reg: float = _f(0.01, min=0.0, max=1e3, help="logit-layer weight regularisation (spec 6: 0.01)")
    weight_decay: float = _f(1e-4, min=0.0, max=1.0, help="discriminator weight decay (spec 6: 1e-4)")
    minibatch_size: int = _f(4096, min=1, max=1 << 22, help="discriminator minibatch (spec 6: 4096)")
    epochs: int = _f(6, min=1, max=100, help="schedule 'epochs': discriminator passes per iteration")
    schedule: str = _f(
        "per_ppo_minibatch",
        choices=SCHEDULES,
        help="'per_ppo_minibatch' (spec 6 / 8, the reference): one step per PPO minibatch, on the "
        "agents of ppo_rows_factor x minibatch_size random environment rows plus as many replay "
        "samples, against minibatch_size demo windows; 'epochs': `epochs` passes over the "
        "iteration's agent windows in minibatches of minibatch_size",
    )
    ppo_rows_factor: float = _f(
        1.5,
        min=0.01,
        max=100.0,
        help="schedule 'per_ppo_minibatch': environment rows per step as a multiple of "
        "minibatch_size (the reference's amp_multiplier 1.5)",
    )
    full_min_samples: int = _f(
        500,
        min=0,
        max=1 << 22,
        help="schedule 'per_ppo_minibatch': D_full steps only when more than this many of the "
        "step's current AND replay samples are far from the table (the reference: 500)",
    )
    max_grad_norm: float = _f(
        0.0,
        min=0.0,
        max=1e6,
        help="gradient-norm clip of the discriminator steps; 0 = none (the reference trains "
        "them in the PPO step, which is never clipped)",
    )
    agent_frame_clip: float | None = _f(
        10.0,
        min=1e-3,
        max=1e6,
        help="agent AMP frames clamped to [-c, c] before the discriminators and the "
        "style reward (the reference: 10); null = not clamped",
    )
    logit_init_scale: float | None = _f(
        1.0,
        min=1e-6,
        max=100.0,
        help="the reference's discriminator init: the logit layer's weights start "
        "uniform in [-s, s], its bias and every trunk bias at 0 (the reference: "
        "1.0); null = torch's default init",
    )
    replay_size: int = _f(
        200000,
        min=1,
        max=1 << 24,
        help="agent replay capacity in environment rows (spec 6 / the reference: 200k rows of "
        "its team slots): one buffer for both discriminators of replay_size x the run's mean "
        "agents per row windows, each flagged far / near",
    )
    replay_keep_prob: float = _f(
        0.01,
        min=0.0,
        max=1.0,
        help="once the replay has been filled, the probability that an environment row (all "
        "its agents' windows) enters it (spec 6 / the reference: 0.01)",
    )
    demo_buffer_size: int = _f(200000, min=1, max=1 << 24, help="reference-window buffer (spec 6: 200k)")
    demo_refresh: int = _f(
        512, min=0, max=1 << 22, help="new reference windows drawn into the demo buffer per epoch (spec 6: 512)"
    )
    style_reward_scale: float = _f(2.0, min=0.0, max=1e3, help="r = -log(max(1 - D, 1e-4)) * scale (spec 6: 2)")
    autocast: str = _f(
        "none",
        choices=AUTOCASTS,
        help="mixed precision of the discriminator learner's forward passes and losses: none (fp32) "
        "or bf16 (torch.autocast; a GPU throughput option, like ppo.autocast)",
    )
    # Not keys of the section: set by from_config for a run.
    ppo_epochs: int = _f(
        6,
        min=1,
        max=100,
        derived=True,
        help="schedule 'per_ppo_minibatch': PPO epochs of the iteration (from ppo.epochs)",
    )
    ppo_minibatch_size: int = _f(
        16384,
        min=1,
        max=1 << 22,
        derived=True,
        help="schedule 'per_ppo_minibatch': PPO minibatch size (from the PPO learner's step, PPOConfig.step_minibatch)",
    )
    ppo_minibatch_unit: str = _f(
        "env_rows",
        choices=MINIBATCH_UNITS,
        derived=True,
        help="schedule 'per_ppo_minibatch': what the PPO minibatch counts (from ppo.minibatch_unit)",
    )
    replay_agents_per_row: float = _f(
        1.0,
        min=1.0,
        max=1024.0,
        derived=True,
        help="mean agents per environment row of one iteration (from the envs "
        "section's groups): sizes the replay in windows",
    )
    device: str = _f(
        "cpu",
        run_level=True,
        help="torch device of the discriminator learner (from train.device): cpu, cuda, cuda:N or auto",
    )
    seed: int = _f(
        0, min=0, max=2**31 - 1, run_level=True, help="seed of the learner's minibatch and demo draws (from train.seed)"
    )

    def __post_init__(self) -> None:
        # Widths given as a tuple (code) are the declared list.
        if isinstance(self.hidden_sizes, tuple):
            self.hidden_sizes = list(self.hidden_sizes)
        self.validate()

    def validate(self) -> AMPConfig:
        validate_fields(self, "amp.")
        check_device("amp.device", self.device)
        return self

    @classmethod
    def from_config(
        cls, section: AMPConfig, *, ppo: PPOConfig, agents_per_row: float = 1.0, **run_level: Any
    ) -> AMPConfig:
        """The discriminator learner's copy of a run config's `amp` section: the PPO
        minibatching from its `ppo` section, the mean agents per environment row of the run
        (`agents_per_row`, from `EnvGroupsConfig.group_envs`) and the run-level settings
        (device, seed) filled in, e.g.
        `AMPConfig.from_config(cfg.amp, ppo=cfg.ppo, agents_per_row=2.5, device=..., seed=cfg.seed)`."""
        return with_run_values(
            cls,
            section,
            ppo_epochs=ppo.epochs,
            ppo_minibatch_size=ppo.step_minibatch(),
            ppo_minibatch_unit=ppo.minibatch_unit,
            replay_agents_per_row=float(agents_per_row),
            **run_level,
        )
