"""The PPO section's schema (spec 8): declared once here, used by the run config
(teamhoi.config composes it as `TrainConfig.ppo`), the learner (teamhoi.rl.ppo) and the
sampler (teamhoi.rl.rollout).

Torch-free, so that building and validating a config stays light.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from teamhoi.rl.schedule import SCHEDULE_KINDS
from teamhoi.schema import ConfigError, validate_fields, with_run_values
from teamhoi.schema import config_field as _f

ADVANTAGE_NORMS = ("team_size", "global", "none")
DEVICES = ("cpu", "cuda", "auto")
# Mixed precision of the learners' forward passes and losses (torch.autocast): "none" = fp32
# throughout, "bf16" = bfloat16 matmuls. With bf16 the actor's mean carries ~3 significant
# digits, so the first minibatch's probability ratio is no longer exactly 1 (the samplers
# evaluate in fp32): a GPU throughput option, off in every preset.
AUTOCASTS = ("none", "bf16")
MINIBATCH_UNITS = ("env_rows", "agent_samples")
VALUE_NORM_UPDATES = ("values_and_returns", "returns")
OBS_NORM_UPDATES = ("per_minibatch", "per_update")
VALUES_FROM = ("sampler", "learner")


def check_device(path: str, device: str) -> None:
    """A learner's torch device: cpu, cuda, cuda:N or auto; ConfigError naming `path` otherwise."""
    if not (device in DEVICES or device.startswith("cuda:")):
        raise ConfigError(f"{path}: {device!r} is not allowed; allowed values: " + ", ".join(DEVICES) + ", cuda:N")


@dataclass
class PPOConfig:
    """The `ppo` section of the run config and the settings of `PPOLearner` (spec 8).

    The learner reads the update's figures; the sampler reads `horizon` and the reward weighting
    and truncation bootstrap (teamhoi.rl.reward_transforms). `advantage_norm`, `device` and `seed` are run-level settings
    (`train.*`): a run's learner gets them through `from_config`.
    """

    horizon: int = _f(32, min=1, max=4096, help="control steps per environment per iteration (spec 8: 32)")
    gamma: float = _f(0.99, min=0.0, max=1.0, help="discount (spec 8: 0.99)")
    gae_lambda: float = _f(0.95, min=0.0, max=1.0, help="GAE lambda (spec 8: 0.95)")
    bootstrap_truncated: bool = _f(
        True,
        help="an episode cut by the time limit (not a fall) gets gamma * V(its last observation) added to "
        "its last reward (partial-episode bootstrapping, Pardo et al. 2018, 'Time limits in RL'); true = "
        "spec 8 / the reference (next value x (1 - terminated)); false: the return ends there as after a fall",
    )
    clip: float = _f(0.2, min=1e-6, max=1.0, help="PPO ratio clip epsilon (spec 8: 0.2)")
    epochs: int = _f(6, min=1, max=100, help="passes over each iteration's samples (spec 8: 6)")
    minibatch_size: int = _f(
        16384,
        min=1,
        max=1 << 22,
        help="size of one gradient step's minibatch in `minibatch_unit`s (spec 8: 16384 "
        "environment rows; 8192 in fine-tune)",
    )
    minibatch_unit: str = _f(
        "env_rows",
        choices=MINIBATCH_UNITS,
        help="what minibatch_size counts: 'env_rows' (spec 8 / the reference: one row = one "
        "environment at one step with all its agents, so ~2 steps per epoch at paper "
        "sizes) or 'agent_samples' (each agent sample counted)",
    )
    learning_rate: float = _f(
        2e-5, min=1e-8, max=1e-1, help="Adam learning rate at the start (spec 8: 2e-5 for the humanoid, constant)"
    )
    learning_rate_schedule: str = _f(
        "constant",
        choices=SCHEDULE_KINDS,
        help="'constant' (spec 8) or 'linear': from learning_rate down to "
        "learning_rate * learning_rate_final over the run (progress = "
        "iteration / iterations, or the wall-clock budget's fraction in "
        "`bench mover-formation`)",
    )
    learning_rate_final: float = _f(
        0.1,
        min=0.0,
        max=1.0,
        help="end of the linear schedule as a fraction of learning_rate (teamhoi.rl.schedule.Schedule)",
    )
    adam_eps: float = _f(1e-8, min=1e-12, max=1.0, help="Adam epsilon (rl_games: 1e-8)")
    max_grad_norm: float = _f(
        0.0,
        min=0.0,
        max=1e6,
        help="gradient-norm clip of the PPO step; 0 = none (spec 8 / the reference: grad_norm "
        "1.0 with truncate_grads False, never applied)",
    )
    critic_coef: float = _f(5.0, min=0.0, max=1e4, help="critic loss weight (spec 8: 5)")
    bounds_loss_coef: float = _f(
        10.0,
        min=0.0,
        max=1e4,
        help="weight of the penalty on action means outside [-bounds_soft_limit, bounds_soft_limit] (spec 8: 10)",
    )
    bounds_soft_limit: float = _f(
        1.0, min=1e-3, max=100.0, help="action means beyond +-this are penalised (spec 8: 1, the action range)"
    )
    value_normalization: bool = _f(True, help="running normalisation of value targets (spec 8)")
    value_norm_update: str = _f(
        "values_and_returns",
        choices=VALUE_NORM_UPDATES,
        help="what updates the value normaliser's running statistics each iteration: the "
        "sampled values then the returns (spec 8 / the reference's value_mean_std), or "
        "the returns only",
    )
    value_norm_clip: float | None = _f(
        5.0, min=1e-6, max=1e6, help="clamp of normalised value targets (spec 8 / rl_games: 5); null = none"
    )
    obs_normalization: bool = _f(True, help="running mean/std normalisation of observations (spec 4, 8)")
    obs_norm_update: str = _f(
        "per_minibatch",
        choices=OBS_NORM_UPDATES,
        help="when the learner folds observations into the observation normaliser: "
        "'per_minibatch' (the reference: each minibatch's observations, just before its "
        "loss, common_agent.py / trans_agent.py calc_gradients in training mode; the "
        "first ratio is then not exactly 1) or 'per_update' (the whole batch once, after "
        "the epochs: the first minibatch's ratio is exactly 1)",
    )
    task_reward_weight: float = _f(0.5, min=0.0, max=1.0, help="weight of r_task in the combined reward (spec 5: 0.5)")
    style_reward_weight: float = _f(
        0.5,
        min=0.0,
        max=1.0,
        help="weight of r_style in the combined reward (spec 5: 0.5); unused for the mover body, which has no AMP",
    )
    advantage_norm: str = _f(
        "team_size",
        choices=ADVANTAGE_NORMS,
        run_level=True,
        help="advantage normalisation (from train.advantage_norm; spec 8: per team size)",
    )
    device: str = _f(
        "cpu", run_level=True, help="torch device of the learner (from train.device): cpu, cuda, cuda:N or auto"
    )
    seed: int = _f(0, min=0, max=2**31 - 1, run_level=True, help="seed of the minibatch shuffling (from train.seed)")
    step_minibatch_size: int = _f(
        0,
        min=0,
        max=1 << 32,
        derived=True,
        help="units of one gradient step over the whole learner (from TrainConfig.ppo_step_minibatch: "
        "learner.minibatch_per_replica x learner.replicas); 0 = minibatch_size",
    )
    values_from: str = _f(
        "sampler",
        choices=VALUES_FROM,
        help="who evaluates the critic on the sampled observations (RolloutChunk.values, GAE's V(s_t), spec 8): "
        "'sampler' (every control step, beside the actor) or 'learner' (once per update, in batches, "
        "with the same weights: needs max_policy_lag 0; the samplers then run the actor alone, about "
        "half their inference, and chunks carry zeros as values). The values agree to float rounding "
        "(a different batch shape; bit-equal in this CPU's test), so a run is reproducible with either "
        "but not bit-identical across them. 'sampler' in every preset",
    )
    autocast: str = _f(
        "none",
        choices=AUTOCASTS,
        help="mixed precision of the PPO learner's forward passes and losses: none (fp32) or bf16 "
        "(torch.autocast; weights, Adam state and gradients stay fp32; the first ratio is no "
        "longer exactly 1). A GPU throughput option; spec 8 trains in fp32",
    )

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> PPOConfig:
        validate_fields(self, "ppo.")
        check_device("ppo.device", self.device)
        return self

    def step_minibatch(self) -> int:
        """Units (minibatch_unit) of one gradient step over the whole learner: a learner group
        whose replicas each keep a full minibatch steps over more (`step_minibatch_size`)."""
        return int(self.step_minibatch_size or self.minibatch_size)

    @classmethod
    def from_config(cls, section: PPOConfig, **run_level: Any) -> PPOConfig:
        """The learner's copy of a run config's `ppo` section with the run-level settings
        (advantage_norm, device, seed) filled in, e.g.
        `PPOConfig.from_config(cfg.ppo, advantage_norm=cfg.advantage_norm, device=..., seed=cfg.seed)`."""
        return with_run_values(cls, section, **run_level)
