"""Typed training configuration: presets, YAML / command-line overrides, one validation pass.

Every field carries its help text and its limits in the dataclass field metadata
(`help`, and `min`/`max` or `choices`), so validation, error messages and the
documentation all come from one place. A config is validated once, when it is built by
`load_config` (and again by `TrainConfig.validate()` if a caller mutates it by hand);
an invalid value raises `ConfigError` naming the dotted field, the bad value and what is
allowed.

Presets (spec 8 / 9 / 11):
  stage1, stage2, finetune          the TeamHOI curriculum (humanoid, AMP on), with the reference
                                    implementation's recipe (tests/unit/test_recipe_reference.py);
                                    `teamhoi train --curriculum paper` chains them
  coohoi_star_2, _4, _8             the CooHOI* baseline: one team size, no cross-attention
  smoke                             humanoid, CPU-sized: 3 iterations in well under a minute
  mover_formation                   point-mass "mover" bodies, team sizes 2..6, formation
                                    learning test (`teamhoi bench mover-formation`)

Override syntax: `section.field=value` (e.g. `ppo.learning_rate=1e-4`,
`envs.team_sizes=[2,3,4]`, `train.seed=3`; top-level fields may also be given without the
`train.` prefix). Values are parsed by the field's declared type.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import logging
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parent.parent
MOTIONS_DIR = REPO_ROOT / "assets" / "motions"


class ConfigError(ValueError):
    """A config value is unknown, mistyped or out of range (message names the field)."""


def _f(default: Any = dataclasses.MISSING, *, help: str, min: float | None = None,
       max: float | None = None, choices: tuple | None = None, factory: Any = None,
       item_min: float | None = None, item_max: float | None = None,
       item_choices: tuple | None = None, nonempty: bool = False):
    """A dataclass field with its help text and limits in metadata.

    `min`/`max` bound a number; `choices` a string; `item_*` bound each element of a list;
    `nonempty` requires a list to have at least one element.
    """
    meta = {"help": help, "min": min, "max": max, "choices": choices, "item_min": item_min,
            "item_max": item_max, "item_choices": item_choices, "nonempty": nonempty}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


# --------------------------------------------------------------------------- sections

BODIES = ("humanoid", "mover")
STAGES = ("stage1", "stage2", "finetune")
DEFAULT_TABLES = ("square", "rectangle", "round")


@dataclass
class EnvGroupsConfig:
    """The environment groups: one CarryEnv per (team size, table) pair (spec 3)."""

    body: str = _f("humanoid", choices=BODIES,
                   help="agent body: 'humanoid' (spec 1, AMP style reward) or 'mover' (fast "
                        "point-mass test body without AMP: style reward 0)")
    stage: str = _f("stage1", choices=STAGES,
                    help="curriculum stage (spec 9): selects reward weights, goal multiplier "
                         "and default episode length in the environment")
    team_sizes: list[int] = _f(factory=lambda: [1, 2, 3, 4], item_min=1, item_max=16, nonempty=True,
                               help="team sizes trained; one env group per (team size, table). The "
                                    "reference samples n per reset (spec 3); fixed groups give every "
                                    "size the same share of samples and static array shapes")
    tables: list[str] = _f(factory=lambda: list(DEFAULT_TABLES), nonempty=True,
                           help="table names (assets/tables/<name>.yaml), one group per table and team size")
    envs_per_group: int = _f(64, min=1, max=65536,
                             help="parallel environments in each (team size, table) group")
    agents_per_group: int | None = _f(None, min=1, max=1 << 20,
                                      help="balance the team sizes: when set, a group of team size n gets "
                                           "ceil(agents_per_group / n) environments (about the same number of "
                                           "agent samples per team size) instead of envs_per_group; null = "
                                           "envs_per_group environments in every group")
    team_size_share: list[float] | None = _f(None, item_min=0.1, item_max=10.0,
                                             help="with agents_per_group: one factor per entry of team_sizes "
                                                  "(same order) scaling that team size's agents, e.g. [2, 1, 1] "
                                                  "gives the first size twice the samples; null = all 1")
    episode_length: int | None = _f(None, min=2, max=100000,
                                    help="control steps per episode; null = the stage's default "
                                         "(spec 3: 400 in stage 1, 600 otherwise)")
    reward_weights: list[float] | None = _f(None, item_min=0.0, item_max=100.0,
                                            help="override of the stage's ten task-reward weights, spec-5 order "
                                                 "[pos, vel, face_ang, form, hand, contact, lift, transport, "
                                                 "align, putdown]; a zero weight's term is not computed; null = "
                                                 "the stage's weights (spec 5 / 9)")
    still_weight: float = _f(0.0, min=0.0, max=100.0,
                             help="weight of r_still = exp(-2 |v_xy|) inside the walking gap band, added to the "
                                  "task reward; NOT part of spec 5 (0 = the spec): the mover preset's stand-in "
                                  "for the style reward that keeps a humanoid still once in place "
                                  "(teamhoi.task.rewards.r_still)")
    stagger_episodes: bool = _f(True,
                                help="start each environment's FIRST episode at a random step of its length, "
                                     "so resets spread over time (IsaacGym practice); otherwise every "
                                     "environment resets together and each iteration's batch holds one "
                                     "phase of the episode (e.g. only the approach)")
    task_variant: str = _f("teamhoi", choices=("teamhoi", "coohoi_star"),
                           help="task rewards/observations: 'teamhoi' (spec 5) or 'coohoi_star' (spec 11: fixed "
                                "contact point per agent, approach-angle reward instead of formation and walking "
                                "position)")
    table_leg_friction: float | None = _f(None, min=0.0, max=10.0,
                                          help="friction of the table legs; null = spec 1 (1.0); 0 = frictionless "
                                               "(CooHOI* stage 1, spec 11)")
    table_mass_scale: float = _f(1.0, min=0.01, max=100.0,
                                 help="scale of every table mass (CooHOI* stage 1 uses 0.5, spec 11)")
    eval_team_sizes: list[int] = _f(factory=list, item_min=1, item_max=16,
                                    help="extra team sizes evaluated zero-shot (not trained), e.g. [8]")
    fall_grace_steps: int = _f(1, min=0, max=100,
                               help="steps at the start of an episode in which a fall does not end it: 1 = the "
                                    "reference (falls count from the second step, `progress_buf > 1` in its "
                                    "humanoid_multi_amp_teamhoi_task.py); 2 = spec 3's older text (from the third)")
    grace_table_height: bool = _f(False,
                                  help="apply fall_grace_steps to the table-height test too (table centre below "
                                       "0.70 m / above 1.30 m); false = the reference, which tests the table from "
                                       "the first step")
    spawn_radius: list[float] = _f(factory=lambda: [8.0, 8.0], item_min=0.0, item_max=100.0,
                                   help="TRAINING spawn distance from the table centre [lo, hi] in m, each "
                                        "agent's uniform in it; [8, 8] = spec 3's circle. Nearer spawns are a "
                                        "curriculum choice; evaluation always spawns on spec 3's 8 m circle")


@dataclass
class PPOConfig:
    """PPO figures (spec 8)."""

    horizon: int = _f(32, min=1, max=4096, help="control steps per environment per iteration (spec 8: 32)")
    gamma: float = _f(0.99, min=0.0, max=1.0, help="discount (spec 8: 0.99)")
    gae_lambda: float = _f(0.95, min=0.0, max=1.0, help="GAE lambda (spec 8: 0.95)")
    bootstrap_truncated: bool = _f(
        True,
        help="an episode cut by the time limit (not a fall) gets gamma * V(its last observation) added to "
             "its last reward (partial-episode bootstrapping, Pardo et al. 2018, 'Time limits in RL'); true = "
             "spec 8 / the reference (next value x (1 - terminated)); false: the return ends there as after a fall")
    clip: float = _f(0.2, min=0.0, max=1.0, help="PPO ratio clip epsilon (spec 8: 0.2)")
    clip_final: float | None = _f(
        None, min=1e-6, max=1.0,
        help="null (spec 8): the clip epsilon stays `clip`. A number: it moves linearly from `clip` to "
             "this value over the run (the learning-rate schedule's progress), as PPO's original Atari "
             "setting anneals it with the learning rate")
    epochs: int = _f(6, min=1, max=100, help="passes over each iteration's samples (spec 8: 6)")
    minibatch_size: int = _f(16384, min=1, max=1 << 22,
                             help="size of one gradient step's minibatch in `minibatch_unit`s (spec 8: 16384 "
                                  "environment rows; 8192 in fine-tune)")
    minibatch_unit: str = _f("env_rows", choices=("env_rows", "agent_samples"),
                             help="what minibatch_size counts: 'env_rows' (spec 8 / the reference: one row = one "
                                  "environment at one step with all its agents, so ~2 steps per epoch at paper "
                                  "sizes) or 'agent_samples' (each agent sample counted)")
    learning_rate: float = _f(2e-5, min=1e-8, max=1e-1,
                              help="Adam learning rate at the start (spec 8: 2e-5 for the humanoid, constant)")
    learning_rate_schedule: str = _f("constant", choices=("constant", "linear"),
                                     help="'constant' (spec 8) or 'linear': from learning_rate down to "
                                          "learning_rate * learning_rate_final over the run (progress = "
                                          "iteration / iterations, or the wall-clock budget's fraction in "
                                          "`bench mover-formation`)")
    learning_rate_final: float = _f(0.1, min=0.0, max=1.0,
                                    help="end of the linear schedule as a fraction of learning_rate")
    log_std_final: float | None = _f(
        None, min=-20.0, max=2.0,
        help="null (spec 7): the actor's log-std stays network.log_std. A number: it moves linearly from "
             "network.log_std to this value over the run (the learning-rate schedule's progress), set "
             "after each update so every batch is collected and updated with one std; it travels with "
             "the weights (state key action_log_std)")
    max_grad_norm: float = _f(0.0, min=0.0, max=1e6,
                              help="gradient-norm clip of the PPO step; 0 = none (spec 8 / the reference: grad_norm "
                                   "1.0 with truncate_grads False, never applied)")
    policy_average_decay: float = _f(
        0.0, min=0.0, max=0.999,
        help="exponential moving average of the actor-critic's weights and normalisers, updated after "
             "every PPO iteration with this decay (Polyak averaging of the iterates); the average is "
             "what evaluation uses (checkpoint field learner.average) while training samples with the "
             "current weights. 0 (spec 8 has none): off")
    critic_coef: float = _f(5.0, min=0.0, max=1e4, help="critic loss weight (spec 8: 5)")
    bounds_loss_coef: float = _f(10.0, min=0.0, max=1e4,
                                 help="weight of the penalty on action means outside [-1, 1] (spec 8: 10)")
    value_normalization: bool = _f(True, help="running normalisation of value targets (spec 8)")
    value_norm_update: str = _f("values_and_returns", choices=("values_and_returns", "returns"),
                                help="what updates the value normaliser's running statistics each iteration: the "
                                     "sampled values then the returns (spec 8 / the reference's value_mean_std), or "
                                     "the returns only")
    value_norm_clip: float | None = _f(5.0, min=1e-6, max=1e6,
                                       help="clamp of normalised value targets (spec 8 / rl_games: 5); null = none")
    obs_normalization: bool = _f(True, help="running mean/std normalisation of observations (spec 4, 8)")
    task_reward_weight: float = _f(0.5, min=0.0, max=1.0,
                                   help="weight of r_task in the combined reward (spec 5: 0.5)")
    style_reward_weight: float = _f(0.5, min=0.0, max=1.0,
                                    help="weight of r_style in the combined reward (spec 5: 0.5); "
                                         "unused for the mover body, which has no AMP")
    spread_shaping: float = _f(
        0.0, min=0.0, max=100.0,
        help="weight k of potential-based shaping (Ng, Harada & Russell 1999; not in the spec) added to "
             "the PPO reward only: k (gamma Phi(s') - Phi(s)) with Phi the angular-spread potential "
             "(teamhoi.task.rewards.spread_potential, the exponent of r_ang; 0 after a fall). It leaves "
             "the optimal policy unchanged but gives a badly spread team a direction where r_ang and "
             "r_cov are flat at 0 (a pair less than ~100 degrees apart). 0 (spec 5): off; logged as "
             "reward/spread_shaping, never part of reward/task")
    team_noise_correlation: float = _f(
        0.0, min=0.0, max=1.0,
        help="correlation rho of the exploration noise between the agents of one environment: "
             "eps = sqrt(rho) z_team + sqrt(1 - rho) z_agent, in each agent's heading frame (every "
             "agent's marginal stays N(mean, std), so log-probs are unchanged). 0 (spec 8): independent "
             "noise; > 0 makes agents facing the table turn round it together (see "
             "teamhoi.rl.rollout.team_correlated_noise; 0.5 was no better on the mover benchmark, "
             "docs/results/README.md)")
    team_noise_frame: str = _f(
        "heading", choices=("heading", "table"),
        help="frame of the team component of the correlated noise: 'heading' (every action dim in each "
             "agent's heading frame), or 'table' (mover only: the planar velocity dims' team component is "
             "drawn as radial / tangential about the table centre and rotated into each agent's heading "
             "frame, so one draw moves the whole team round the table the same way whichever way each agent "
             "faces; the other dims as 'heading')")
    team_noise_team_sizes: list[int] | None = _f(
        None, item_min=1, item_max=16,
        help="team sizes whose environments get the correlated noise (the others independent noise); "
             "null = every team size")


@dataclass
class AMPConfig:
    """Masked AMP discriminators (spec 6)."""

    enabled: bool = _f(True, help="train D_full / D_masked and add the style reward; must be false for "
                                  "the mover body (no AMP features)")
    far_motions: str = _f("far_table_stage1.yaml",
                          help="reference set of D_full: YAML under assets/motions/ (or a path); stage 1 "
                               "uses far_table_stage1.yaml, later stages far_table.yaml (spec 6, 9)")
    near_motions: str = _f("near_table_stage1.yaml",
                           help="reference set of D_masked: near_table_stage1.yaml in stage 1, "
                                "near_table.yaml later (spec 6, 9)")
    hidden_sizes: list[int] = _f(factory=lambda: [1024, 512], item_min=1, item_max=65536, nonempty=True,
                                 help="discriminator MLP hidden widths (spec 6: 1024-512, ReLU)")
    learning_rate: float = _f(2e-5, min=1e-8, max=1e-1,
                              help="discriminator Adam learning rate (the reference uses the policy's)")
    loss_weight: float = _f(5.0, min=0.0, max=1e4, help="discriminator loss weight (spec 6: 5)")
    gradient_penalty: float = _f(5.0, min=0.0, max=1e4, help="gradient penalty on demo inputs (spec 6: 5)")
    logit_reg: float = _f(0.01, min=0.0, max=1e3, help="logit-layer weight regularisation (spec 6: 0.01)")
    weight_decay: float = _f(1e-4, min=0.0, max=1.0, help="discriminator weight decay (spec 6: 1e-4)")
    minibatch_size: int = _f(4096, min=1, max=1 << 22, help="discriminator minibatch (spec 6: 4096)")
    epochs: int = _f(6, min=1, max=100, help="schedule 'epochs': discriminator passes per iteration")
    schedule: str = _f("per_ppo_minibatch", choices=("per_ppo_minibatch", "epochs"),
                       help="'per_ppo_minibatch' (spec 6 / 8, the reference): one step per PPO minibatch, on the "
                            "agents of ppo_rows_factor x minibatch_size random environment rows plus as many replay "
                            "samples, against minibatch_size demo windows; 'epochs': `epochs` passes over the "
                            "iteration's agent windows in minibatches of minibatch_size")
    ppo_rows_factor: float = _f(1.5, min=0.01, max=100.0,
                                help="schedule 'per_ppo_minibatch': environment rows per step as a multiple of "
                                     "minibatch_size (the reference's amp_multiplier 1.5)")
    full_min_samples: int = _f(500, min=0, max=1 << 22,
                               help="schedule 'per_ppo_minibatch': D_full steps only when more than this many of the "
                                    "step's current AND replay samples are far from the table (the reference: 500)")
    max_grad_norm: float = _f(0.0, min=0.0, max=1e6,
                              help="gradient-norm clip of the discriminator steps; 0 = none (the reference trains "
                                   "them in the PPO step, which is never clipped)")
    agent_frame_clip: float | None = _f(10.0, min=1e-3, max=1e6,
                                        help="agent AMP frames clamped to [-c, c] before the discriminators and the "
                                             "style reward (the reference: 10); null = not clamped")
    logit_init_scale: float | None = _f(1.0, min=1e-6, max=100.0,
                                        help="the logit layer's weights start uniform in [-s, s] and its bias at 0 "
                                             "(the reference: 1.0); null = torch's default init")
    replay_size: int = _f(200000, min=1, max=1 << 24, help="agent replay buffer capacity (spec 6: 200k)")
    replay_keep_prob: float = _f(0.01, min=0.0, max=1.0,
                                 help="probability an agent sample enters the replay buffer (spec 6: 0.01)")
    demo_buffer_size: int = _f(200000, min=1, max=1 << 24, help="reference-window buffer (spec 6: 200k)")
    demo_refresh: int = _f(512, min=0, max=1 << 22,
                           help="new reference windows drawn into the demo buffer per epoch (spec 6: 512)")
    style_reward_scale: float = _f(2.0, min=0.0, max=1e3,
                                   help="r = -log(max(1 - D, 1e-4)) * scale (spec 6: 2)")
    replicas: int = _f(1, min=1, max=1024,
                       help="discriminator learner group: K replica processes share each update's windows and "
                            "all-reduce gradients and normaliser moments (the update equals one learner's; "
                            "docs/services.md 'Learner group'); local service mode only; 1 = one process")


@dataclass
class LearnerGroupConfig:
    """The PPO learner as a group of replica processes (issue 27, docs/services.md)."""

    replicas: int = _f(1, min=1, max=1024,
                       help="PPO learner group: K replica processes share each update's chunks and all-reduce "
                            "gradients, advantage statistics per team size and normaliser moments (the update "
                            "equals one learner's; docs/services.md 'Learner group'); local service mode only; "
                            "1 = one process")


@dataclass
class NetworkConfig:
    """Actor / critic transformer (spec 7, 11). Field names follow
    `teamhoi.nn.actor_critic.NetworkConfig`, which `network_config_for()` builds from this."""

    architecture: str = _f("teamhoi", choices=("teamhoi", "coohoi_star"),
                           help="'teamhoi': S C S C S C with teammate tokens (spec 7); 'coohoi_star': "
                                "self-attention only, no teammate tokens (spec 11)")
    token_dim: int = _f(64, min=1, max=4096, help="token width (spec 7: 64)")
    tokenizer_hidden: list[int] = _f(factory=lambda: [256, 128], item_min=1, item_max=65536,
                                     help="hidden widths of every tokeniser MLP (spec 7: 256-128)")
    heads: int = _f(2, min=1, max=64, help="attention heads (spec 7: 2); must divide token_dim")
    ffn_dim: int = _f(512, min=1, max=65536, help="attention-block feed-forward width (spec 7: 512)")
    num_layers: int = _f(6, min=1, max=64,
                         help="attention layers, alternating S, C (spec 7: 6 = three S/C stacks)")
    head_hidden: list[int] = _f(factory=lambda: [1024, 512], item_min=1, item_max=65536,
                                help="actor / critic head MLP widths (spec 7: 1024-512)")
    log_std: float = _f(-2.9, min=-20.0, max=2.0, help="fixed Gaussian log-std of the actor (spec 7: -2.9)")
    teammate_padding: str = _f("zero", choices=("mask", "zero"),
                               help="variable team size (spec 7): key-padding mask, or zero-pad teammate "
                                    "tokens up to max_team_size - 1 and attend them (the reference)")
    max_team_size: int = _f(8, min=1, max=64,
                            help="largest team the network accepts; 'zero' mode pads to it (>= every "
                                 "trained and evaluated team size)")
    obs_norm_parts: list[str] = _f(factory=lambda: ["proprio", "object", "goal"],
                                   item_choices=("proprio", "object", "goal", "teammates"),
                                   help="observation parts with running mean/std normalisation (spec 4: the "
                                        "reference normalises proprioception + object + goal, its 427 entries)")
    tokenizer_final_relu: bool = _f(True,
                                    help="a ReLU after each tokeniser's last (token_dim) layer too (spec 7 / rl_games, "
                                         "which builds an activation after every layer); false = that layer linear")
    init: str = _f("reference", choices=("reference", "torch"),
                   help="'reference' (spec 7): the tokenisers' and heads' biases start at 0 (weights torch's "
                        "default); 'torch': torch's default init everywhere")
    obs_norm_clip: float = _f(5.0, min=0.0, max=1e6, help="clip of normalised observations (rl_games: 5)")
    mirror_symmetry: bool = _f(False,
                               help="make the actor mirror-equivariant and the critic mirror-invariant by "
                                    "construction (left-right reflection of the scene, teamhoi.nn.mirror; "
                                    "not in the spec); mover body only")


@dataclass
class TrainConfig:
    """One training run: the sections above plus run-level settings."""

    preset: str = _f("custom", help="name of the preset this config was built from (informational)")
    seed: int = _f(0, min=0, max=2**31 - 1, help="seed of every RNG (torch, numpy, envs, sampler)")
    device: str = _f("cpu", choices=("cpu", "cuda", "auto"),
                     help="torch device of the learner; 'auto' = cuda when available")
    iterations: int = _f(1000, min=1, max=10**9,
                         help="training iterations (one rollout of every env group + one update each)")
    checkpoint_interval: int = _f(50, min=0, max=10**9,
                                  help="write a checkpoint every K iterations (and at the end); 0 = only at the end")
    keep_checkpoints: int = _f(3, min=1, max=1000, help="checkpoints kept in the run folder (oldest deleted)")
    output_dir: str = _f("runs/default", help="run folder for checkpoints, metrics, logs and plots")
    advantage_norm: str = _f("team_size", choices=("team_size", "global"),
                             help="advantage normalisation: per team size (TeamHOI, spec 8) or global (ablation)")
    max_policy_lag: int = _f(0, min=0, max=1000,
                             help="accepted policy-version lag of a chunk (service), or 1 = collect the next batch while updating (pipelined trainer); 0 = synchronous PPO")
    num_actors: int = _f(2, min=1, max=4096, help="(service) number of Ray rollout actors")
    torch_threads: int = _f(0, min=0, max=256,
                            help="torch intra-op threads; 0 = leave torch's default")
    eval_episodes: int = _f(0, min=0, max=10**6,
                            help="episodes per eval group at the end of training (0 = no final eval)")
    select_best_window: int = _f(
        0, min=0, max=100000,
        help="keep the best snapshot of the run (teamhoi.train.selection): after every iteration, score "
             "the training episodes that ended in the last W iterations by the minimum over team sizes "
             "of the mean over tables of end-of-episode r_form / best achievable, and keep the evaluated "
             "weights (the average when ppo.policy_average_decay > 0) whenever the score is the best so "
             "far; checkpoints carry them (selection.best_state) and evaluation uses them. Training "
             "continues from the current weights. 0 (spec 8 has none): off")
    init_from: str | None = _f(
        None,
        help="start from another run's learners (a run folder or checkpoint: actor-critic, normalisers, Adam, "
             "both discriminators and their buffers; fresh environments, counters at 0; spec 9's stage "
             "chaining, teamhoi.train.init_from); null = fresh weights")
    envs: EnvGroupsConfig = field(default_factory=EnvGroupsConfig, metadata={"help": "environment groups"})
    ppo: PPOConfig = field(default_factory=PPOConfig, metadata={"help": "PPO"})
    amp: AMPConfig = field(default_factory=AMPConfig, metadata={"help": "AMP discriminators"})
    network: NetworkConfig = field(default_factory=NetworkConfig, metadata={"help": "actor/critic network"})
    learner: LearnerGroupConfig = field(default_factory=LearnerGroupConfig,
                                        metadata={"help": "PPO learner group (replica processes)"})

    # ------------------------------------------------------------------ helpers
    def validate(self) -> "TrainConfig":
        _validate_dataclass(self, "")
        _validate_cross_fields(self)
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "TrainConfig":
        cfg = cls()
        _apply_mapping(cfg, data, "")
        return cfg.validate()

    def resolved_device(self) -> str:
        if self.device != "auto":
            return self.device
        import torch

        dev = "cuda" if torch.cuda.is_available() else "cpu"
        log.info("device 'auto' resolved to %s", dev)
        return dev

    def motion_path(self, name: str) -> Path:
        """Motion-set YAML: a bare file name is looked up in assets/motions/."""
        p = Path(name)
        return p if p.is_absolute() or p.parent != Path(".") else MOTIONS_DIR / p


SECTIONS = {"envs": EnvGroupsConfig, "ppo": PPOConfig, "amp": AMPConfig, "network": NetworkConfig,
            "learner": LearnerGroupConfig}


# --------------------------------------------------------------------------- validation

def _field_type(cls, name: str):
    hints = typing.get_type_hints(cls)
    return hints[name]


def _unwrap_optional(tp):
    """(inner type, optional?) for `X | None`."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def _describe_limits(meta: dict) -> str:
    parts = []
    if meta.get("choices"):
        parts.append("one of " + ", ".join(repr(c) for c in meta["choices"]))
    if meta.get("min") is not None or meta.get("max") is not None:
        parts.append(f"in [{meta.get('min', '-inf')}, {meta.get('max', 'inf')}]")
    if meta.get("item_min") is not None or meta.get("item_max") is not None:
        parts.append(f"each item in [{meta.get('item_min')}, {meta.get('item_max')}]")
    if meta.get("nonempty"):
        parts.append("non-empty")
    return "; ".join(parts) or "any value of the declared type"


def _check_value(path: str, value, tp, meta: dict) -> None:
    inner, optional = _unwrap_optional(tp)
    if value is None:
        if optional:
            return
        raise ConfigError(f"{path}: None is not allowed (expected {inner.__name__})")
    origin = typing.get_origin(inner)
    if origin is list:
        (item_tp,) = typing.get_args(inner)
        if not isinstance(value, list):
            raise ConfigError(f"{path}: expected a list of {item_tp.__name__}, got {value!r}")
        if meta.get("nonempty") and not value:
            raise ConfigError(f"{path}: must be a non-empty list")
        for i, item in enumerate(value):
            _check_scalar(f"{path}[{i}]", item, item_tp,
                          {"min": meta.get("item_min"), "max": meta.get("item_max"),
                           "choices": meta.get("item_choices")})
        return
    _check_scalar(path, value, inner, meta)


def _check_scalar(path: str, value, tp, meta: dict) -> None:
    if tp is bool:
        ok = isinstance(value, bool)
    elif tp is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif tp is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    elif tp is str:
        ok = isinstance(value, str)
    else:  # pragma: no cover - only the types above are declared
        ok = isinstance(value, tp)
    if not ok:
        raise ConfigError(f"{path}: expected {tp.__name__}, got {value!r} ({type(value).__name__})")
    lo, hi, choices = meta.get("min"), meta.get("max"), meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{path}: {value!r} is not allowed; allowed values: "
                          + ", ".join(repr(c) for c in choices))
    if lo is not None and value < lo or hi is not None and value > hi:
        raise ConfigError(f"{path}: {value!r} is out of range; allowed range [{lo}, {hi}]")


def _validate_dataclass(obj, prefix: str) -> None:
    for f in dataclasses.fields(obj):
        path = f"{prefix}{f.name}"
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            _validate_dataclass(value, path + ".")
            continue
        _check_value(path, value, _field_type(type(obj), f.name), f.metadata)


def _validate_cross_fields(cfg: TrainConfig) -> None:
    """Constraints that involve more than one field."""
    e, n, a = cfg.envs, cfg.network, cfg.amp
    if len(set(e.team_sizes)) != len(e.team_sizes):
        raise ConfigError(f"envs.team_sizes: duplicate team sizes in {e.team_sizes}")
    if e.reward_weights is not None and len(e.reward_weights) != 10:
        raise ConfigError(f"envs.reward_weights: {e.reward_weights} has {len(e.reward_weights)} entries; expected 10 "
                          "(pos, vel, face_ang, form, hand, contact, lift, transport, align, putdown) or null")
    if len(set(e.tables)) != len(e.tables):
        raise ConfigError(f"envs.tables: duplicate tables in {e.tables}")
    from teamhoi.sim.tables import list_tables  # stdlib + yaml only

    known = list_tables()
    for i, t in enumerate(e.tables):
        if t not in known:
            raise ConfigError(f"envs.tables[{i}]: {t!r} is not allowed; allowed values (assets/tables/*.yaml): "
                              + ", ".join(known))
    if e.team_size_share is not None:
        if len(e.team_size_share) != len(e.team_sizes):
            raise ConfigError(f"envs.team_size_share: {e.team_size_share} has {len(e.team_size_share)} entries; "
                              f"expected one per envs.team_sizes entry ({len(e.team_sizes)}) or null")
        if e.agents_per_group is None:
            raise ConfigError("envs.team_size_share: needs envs.agents_per_group (it scales agents per team "
                              "size); allowed: null, or set agents_per_group")
    if len(e.spawn_radius) != 2 or e.spawn_radius[0] > e.spawn_radius[1]:
        raise ConfigError(f"envs.spawn_radius: {e.spawn_radius} must be [lo, hi] with lo <= hi (m)")
    from teamhoi.task.env import MIN_SPAWN_CLEARANCE, table_circumradius  # numpy + mujoco only
    from teamhoi.sim.tables import load_table

    for t in e.tables:
        nearest = table_circumradius(load_table(t)) + MIN_SPAWN_CLEARANCE
        if e.spawn_radius[0] < nearest:
            raise ConfigError(f"envs.spawn_radius: lo {e.spawn_radius[0]} m is too near table {t!r}; allowed "
                              f"range [{nearest:.2f}, 100] (circumradius + {MIN_SPAWN_CLEARANCE} m)")
    if cfg.ppo.team_noise_frame == "table" and e.body != "mover":
        raise ConfigError(f"ppo.team_noise_frame: 'table' needs envs.body='mover' (its actions 0 and 1 are planar "
                          f"velocities), got envs.body={e.body!r}; allowed: 'heading', or body 'mover'")
    if n.mirror_symmetry and e.body != "mover":
        raise ConfigError(f"network.mirror_symmetry: true needs envs.body='mover' (the humanoid's left/right map "
                          f"is not implemented), got envs.body={e.body!r}; allowed: false, or body 'mover'")
    if n.token_dim % n.heads:
        raise ConfigError(f"network.heads: {n.heads} must divide network.token_dim={n.token_dim}")
    largest = max(e.team_sizes + e.eval_team_sizes)
    if n.max_team_size < largest:
        raise ConfigError(f"network.max_team_size: {n.max_team_size} is smaller than the largest "
                          f"trained/evaluated team size {largest}; allowed range [{largest}, 64]")
    # CooHOI* (spec 11) has no teammate tokens, so its network must not be asked to read
    # formation cues, and the TeamHOI network gets the TeamHOI task: the two go together.
    if (n.architecture == "coohoi_star") != (e.task_variant == "coohoi_star"):
        raise ConfigError(f"envs.task_variant: {e.task_variant!r} does not match network.architecture="
                          f"{n.architecture!r}; allowed: both 'coohoi_star' (spec 11) or both 'teamhoi'")
    if e.body == "mover" and a.enabled:
        raise ConfigError("amp.enabled: True is not allowed with envs.body='mover' (the mover has no AMP "
                          "features); allowed values: False")
    if a.enabled:
        for key in ("far_motions", "near_motions"):
            p = cfg.motion_path(getattr(a, key))
            if not p.exists():
                raise ConfigError(f"amp.{key}: motion set {str(p)!r} does not exist")
    rows = cfg.ppo.minibatch_unit == "env_rows"
    samples = cfg.ppo.horizon * len(e.tables) * sum((1 if rows else n) * envs_for_team_size(e, n)
                                                    for n in e.team_sizes)
    if cfg.ppo.minibatch_size > samples:
        # A preset run with fewer environments than the paper's (a CPU box): the whole batch
        # is then one minibatch per epoch. Said once, loudly, rather than refused, so that a
        # paper preset can be sized down in environments alone.
        what = ("environment rows of one iteration (horizon x envs)" if rows
                else "agent samples of one iteration (horizon x envs x sum(team sizes))")
        log.warning("ppo.minibatch_size %d exceeds the %d %s: every epoch is ONE minibatch of the whole batch",
                    cfg.ppo.minibatch_size, samples, what)


def envs_for_team_size(e: EnvGroupsConfig, team_size: int) -> int:
    """Environments of a group of this team size (see `agents_per_group`)."""
    if e.agents_per_group is None:
        return e.envs_per_group
    agents = e.agents_per_group
    if e.team_size_share is not None and team_size in e.team_sizes:
        agents = int(round(agents * e.team_size_share[e.team_sizes.index(team_size)]))
    return max(1, -(-agents // team_size))


# --------------------------------------------------------------------------- overrides

def _valid_keys() -> list[str]:
    keys = [f"train.{f.name}" for f in dataclasses.fields(TrainConfig) if f.name not in SECTIONS]
    for sec, cls in SECTIONS.items():
        keys += [f"{sec}.{f.name}" for f in dataclasses.fields(cls)]
    return keys


def _resolve_key(cfg: TrainConfig, key: str):
    """(object holding the field, field name, dotted path) for an override key."""
    parts = key.strip().split(".")
    if len(parts) == 1:
        parts = ["train", parts[0]]
    if len(parts) != 2:
        raise ConfigError(f"unknown config key {key!r}; valid keys: " + ", ".join(_valid_keys()))
    sec, name = parts
    obj = cfg if sec == "train" else getattr(cfg, sec, None) if sec in SECTIONS else None
    names = {f.name for f in dataclasses.fields(obj)} if obj is not None else set()
    if obj is None or name not in names or (sec == "train" and name in SECTIONS):
        raise ConfigError(f"unknown config key {key!r}; valid keys: " + ", ".join(_valid_keys()))
    return obj, name, f"{sec}.{name}" if sec != "train" else name


def _parse_scalar(path: str, text: str, tp):
    t = text.strip()
    try:
        if tp is bool:
            low = t.lower()
            if low in ("true", "1", "yes", "on"):
                return True
            if low in ("false", "0", "no", "off"):
                return False
            raise ValueError
        if tp is int:
            return int(t)
        if tp is float:
            return float(t)
        if tp is str:
            return t.strip("'\"")
    except ValueError:
        pass
    raise ConfigError(f"{path}: cannot parse {text!r} as {tp.__name__}")


def parse_value(path: str, text: str, tp):
    """Parse the text of a command-line override by the field's declared type."""
    inner, optional = _unwrap_optional(tp)
    if optional and text.strip().lower() in ("none", "null", "~", ""):
        return None
    if typing.get_origin(inner) is list:
        (item_tp,) = typing.get_args(inner)
        body = text.strip()
        if body.startswith("[") and body.endswith("]"):
            body = body[1:-1]
        items = [s for s in (x.strip() for x in body.split(",")) if s]
        return [_parse_scalar(f"{path}[{i}]", s, item_tp) for i, s in enumerate(items)]
    return _parse_scalar(path, text, inner)


def _coerce_yaml(path: str, value, tp):
    """YAML gives typed values already; only widen ints to floats (and ranges stay checked later)."""
    inner, _ = _unwrap_optional(tp)
    if inner is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if inner is float and isinstance(value, str):  # YAML 1.1 reads `1e-4` as a string
        return _parse_scalar(path, value, float)
    return value


def apply_override(cfg: TrainConfig, text: str) -> None:
    """Apply one `section.field=value` override in place (validated later, once)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected KEY=VALUE, e.g. ppo.learning_rate=1e-4")
    key, value = text.split("=", 1)
    obj, name, path = _resolve_key(cfg, key)
    setattr(obj, name, parse_value(path, value, _field_type(type(obj), name)))


def _apply_mapping(cfg: TrainConfig, data: dict, source: str) -> None:
    if not isinstance(data, dict):
        raise ConfigError(f"{source or 'config'}: expected a mapping of sections, got {type(data).__name__}")
    for key, value in data.items():
        if key in SECTIONS:
            if not isinstance(value, dict):
                raise ConfigError(f"{key}: expected a mapping of fields, got {value!r}")
            for sub, v in value.items():
                obj, name, path = _resolve_key(cfg, f"{key}.{sub}")
                setattr(obj, name, _coerce_yaml(path, v, _field_type(type(obj), name)))
        else:
            k = key if key.startswith("train.") else f"train.{key}"
            obj, name, path = _resolve_key(cfg, k)
            setattr(obj, name, _coerce_yaml(path, value, _field_type(type(obj), name)))


# --------------------------------------------------------------------------- presets

def _humanoid_stage(stage: str, team_sizes: list[int], episode_length: int, minibatch: int) -> TrainConfig:
    stage1 = stage == "stage1"
    cfg = TrainConfig(preset=stage)
    cfg.envs = EnvGroupsConfig(body="humanoid", stage=stage, team_sizes=team_sizes,
                               tables=list(DEFAULT_TABLES), envs_per_group=64, episode_length=episode_length)
    cfg.ppo = PPOConfig(minibatch_size=minibatch)
    cfg.amp = AMPConfig(far_motions="far_table_stage1.yaml" if stage1 else "far_table.yaml",
                        near_motions="near_table_stage1.yaml" if stage1 else "near_table.yaml")
    # Spec 7: the reference zero-pads teammates to the stage's training maximum (3 tokens in
    # stages 1-2, 7 in fine-tune) and attends the padded tokens.
    cfg.network = NetworkConfig(teammate_padding="zero", max_team_size=max(team_sizes))
    cfg.output_dir = f"runs/{stage}"
    return cfg


def preset_stage1() -> TrainConfig:
    """Spec 9 stage 1: 1..4 agents, 400 steps, walk/formation/hand/contact/lift rewards."""
    return _humanoid_stage("stage1", [1, 2, 3, 4], 400, 16384)


def preset_stage2() -> TrainConfig:
    """Spec 9 stage 1+2: 2..4 agents, 600 steps, all rewards, goal multiplier 1."""
    return _humanoid_stage("stage2", [2, 3, 4], 600, 16384)


def preset_finetune() -> TrainConfig:
    """Spec 9 fine-tune: 2..8 agents, 600 steps, minibatch 8192 rows. Zero-pad teammates to 7."""
    cfg = _humanoid_stage("finetune", [2, 3, 4, 5, 6, 7, 8], 600, 8192)
    cfg.envs.envs_per_group = 32
    return cfg


def _preset_coohoi(n: int) -> TrainConfig:
    """Spec 11 CooHOI*: one model per team size, self-attention only, no teammate tokens."""
    cfg = _humanoid_stage("finetune", [n], 600, 16384 if n <= 4 else 8192)
    cfg.preset = f"coohoi_star_{n}"
    cfg.envs.envs_per_group = max(64, 512 // n)
    cfg.network.architecture = "coohoi_star"
    cfg.envs.task_variant = "coohoi_star"
    cfg.network.max_team_size = n
    cfg.output_dir = f"runs/coohoi_star_{n}"
    return cfg


def preset_smoke() -> TrainConfig:
    """Humanoid, CPU-sized: 2 groups (n = 1, 2) of 2 envs, horizon 8, small networks.

    Exercises every path of the full trainer (AMP on, both discriminators, checkpoints) in
    seconds; its numbers mean nothing.
    """
    # One torch thread: on a shared CPU box two threads per process spin against each other
    # (a 10x slower discriminator step measured at load 12 on 2 cores).
    cfg = TrainConfig(preset="smoke", iterations=3, checkpoint_interval=2, output_dir="runs/smoke", torch_threads=1)
    cfg.envs = EnvGroupsConfig(body="humanoid", stage="stage1", team_sizes=[1, 2], tables=["square"],
                               envs_per_group=2, episode_length=64)
    cfg.ppo = PPOConfig(horizon=8, epochs=2, minibatch_size=16, learning_rate=1e-4)
    # Discriminator lr 1e-3: three tiny updates must already separate agent from demo windows.
    # full_min_samples 8: the reference's 500 far samples per step never occur at these sizes.
    cfg.amp = AMPConfig(hidden_sizes=[128, 64], minibatch_size=32, epochs=2, learning_rate=1e-3,
                        replay_size=2048, replay_keep_prob=0.5, demo_buffer_size=2048, demo_refresh=64,
                        full_min_samples=8)
    cfg.network = NetworkConfig(tokenizer_hidden=[64, 32], ffn_dim=64, num_layers=2, head_hidden=[64, 64],
                                max_team_size=2)
    return cfg


# Stage-1 weights of the walking and formation terms (spec 5); the hand, contact and lift
# terms are switched off for the mover, which is not meant to lift the table here.
MOVER_FORMATION_WEIGHTS = (0.2, 0.4, 0.2, 1.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def preset_mover_formation() -> TrainConfig:
    """Formation-learning test with point-mass 'mover' bodies (`teamhoi bench mover-formation`).

    Team sizes 2..6 on the three default tables (zero-shot eval at 8). Rewards: the stage-1
    weights of walking (r_pos 0.2, r_vel 0.4, sqrt(r_face r_ang) 0.2) and formation, r_form
    at 1.2 (twice stage 1's 0.6); hand / contact / lift are off (weight 0: not computed), so
    the only thing that distinguishes places around the table is the formation. Choices,
    each made for a 20-minute budget on 2 CPU cores instead of days on a GPU (measured in
    docs/results/README.md):

    - r_form weight 1.2: at 0.6 two agents stayed at opposite corners of box tables (n = 2
      reached 0.72 of best). For n = 2 every opposite pair is a strict local maximum for a
      single agent's move (only both moving together climbs), so the formation's learning
      signal is weak next to the walking terms'; doubling it raised n = 2 from 0.65-0.72 to
      0.68-0.90 of best (mean 0.78, six runs) but widened n = 3's spread (0.63-0.97);
    - learning rate 2e-4 (not the humanoid's 2e-5, spec 8): 2e-5 is tuned for a 28-DoF
      body, minibatches of 16k and days of updates; the mover has 4 action dims and ~200
      updates in the budget. 3e-4 collapsed once mid-run with the larger r_form weight
      (3..4 agents fell from 0.8 to 0.6 of best and had not recovered at 20 minutes);
    - every observation part normalised (the spec-4 default normalises only the humanoid's
      proprioception; the object / teammate parts are metres up to ~9 and dominate the
      mover's input);
    - a small transformer (token 32, 2 layers S C, MLPs 64 / 128): the update is the cost
      per sample on a CPU, and the task needs little capacity;
    - log-std -1.0 (std 0.37 of a velocity command in [-1, 1]; the humanoid's -2.9 is for PD
      targets), 240-step episodes (walk 7-8 m at 1.5-2.5 m/s, then spread), 2048-sample
      minibatches;
    - 32 agents per group scaled per team size by `envs.team_size_share` [2, 1, 1, 0.7, 0.5]
      (ceil(round(32 s) / n) environments: pairs get twice the samples of three or four
      agents, five and six agents 0.7 / 0.5; 16 512 agent samples per iteration). With equal
      shares pairs were the weakest size in most failing runs (stuck wherever they arrived);
      over six sessions the share passed 17 of 26 runs (mean min trained 0.859) against 3 of 11 (0.821);
    - the facing term sqrt(r_face r_ang) kept at stage 1's 0.2, although in about half of the
      runs the movers back up to the table and stand with their backs to it (r_face ~0.01):
      those runs pass as often as the facing ones. At 0 the formation learnt more slowly and
      two seeds ended at 0.747 / 0.565; a walking-forward prior that kept them facing slowed
      it too (0.661 / 0.799); at 0.4 one of two seeds passed, at 0.6 three of five;
    - 4 epochs. With the pipelined trainer 2 epochs balance the update against the
      collection (~2x the samples in the budget), but on two seeds that was no better: seed 2
      0.698 -> 0.711 min trained (n = 3..6 0.88-0.98), seed 0 0.869 -> 0.639 (the formation
      found at 3-4 M steps drifted away by 8 M); docs/results/README.md;
    - a mirror-symmetric actor and critic (`network.mirror_symmetry`, teamhoi.nn.mirror; not
      in the spec): without it trained teams kept turning round the table the same way
      wherever they stood, so where they stopped was chance. Four seeds: min trained
      0.826 / 0.747 / 0.737 / 0.877 (3..6 agents 0.78-0.99) against 0.58-0.87 before, at
      ~40% fewer samples (every forward sees the reflected batch too);
    - time-limit truncations bootstrapped (`ppo.bootstrap_truncated`; spec 8 is silent):
      with the return cut at the 240-step limit the critic, which cannot see the time, was
      asked for values from 1 to ~60 steps of reward in the same state, and a pair stood
      still wherever it arrived although a push towards the edge midpoints would have
      raised it from 0.81 to 1.0 of best. Two agents went
      from 0.747 / 0.737 to 0.934 / 0.894 (seeds 1 / 2). With both, min trained over seeds
      0..3 is 0.700 / 0.905 / 0.660 / 0.826: three to five agents slide late on some seeds;
    - the learning rate annealed linearly to 2e-5 over the budget and the weights averaged
      over iterations (`ppo.policy_average_decay` 0.95, about the last 20 iterations; the
      average is what is evaluated): against the late slide. Seeds 0..5: min trained
      0.812 / 0.917 / 0.888 / 0.735 / 0.902 / 0.830 (three to six agents 0.81-0.996; the
      pairs of seeds 3 and 5 stand wherever they arrive). The average alone (constant rate)
      gave 0.742 / 0.726 on seeds 0 / 2, the last iterate of those runs 0.679 / 0.561;
    - the best snapshot of the run kept (`select_best_window` 20, teamhoi.train.selection; not
      in the spec): judged on the training episodes of the last 20 iterations only, by the
      benchmark's criterion (min over team sizes of the mean over tables of end-of-episode
      r_form / best). On a fast box (~145 iterations) three to five agents of some seeds
      peak at iterations 60-95 and slide afterwards (r_ang falls: they bunch), with the clip
      annealed to 0.05 too (per-iteration KL 0.0003-0.0007 while sliding), so the product of
      the run is its best snapshot. Seeds 0..4: min trained 0.864 / 0.895 / 0.886 / 0.748 /
      0.888 (4 of 5 pass) against 0.745 / 0.867 / 0.842 / 0.677 / 0.894 for the same runs'
      final averages (2 of 5). It cannot help a run that never got there: seed 3's pairs
      stood at 0.68 of best from iteration 30 on.
    - no spread shaping (`ppo.spread_shaping` stays 0): on a slow box (66-93 iterations)
      k = 2 against the preset on the same seeds gave 0.892 / 0.787 / 0.872 / 0.806 against
      0.866 / 0.793 / 0.875 / 0.866 (seeds 1 / 3 / 0 / 2), which is within seed noise. Pairs
      ended opposite either way, and what failed was their turn onto the edge midpoints.
    - pairs explore with team-correlated noise in the table frame (`ppo.team_noise_correlation`
      0.8, `team_noise_frame` 'table', `team_noise_team_sizes` [2]; not in the spec): a pair
      standing opposite only climbs by turning round the table together (r_cov takes the min
      over the table's axes, so one agent moving alone loses), and with independent noise the
      two agents' tangential pushes cancel on average. One draw of the team component now moves
      both agents round the table the same way whichever way each faces; every agent's marginal
      noise is unchanged. Two threads, ~165-195 iterations: seeds 3 / 1 / 2 / 0 / 4 / 5 min
      trained 0.880 / 0.902 / 0.874 / 0.896 / 0.894 / 0.881 (pairs 0.880 / 0.902 / 0.878 /
      0.896 / 0.894 / 0.898; on seed 3 all 16 square pairs on edge midpoints) against the
      preset's 0.778 on seed 3 (pairs at arbitrary angles, their end-of-episode r_form in
      training 0.47-0.53 against 0.68). In each agent's heading frame the same noise
      (rho 0.8, pairs) was neutral (seeds 3 / 5: 0.881 / 0.865 against 0.883 / 0.888): a shared
      sideways push turns a pair the same way only if both face the table the same way.
    """
    cfg = TrainConfig(preset="mover_formation", iterations=100000, checkpoint_interval=0,
                      output_dir="runs/mover_formation", torch_threads=1, select_best_window=20)
    cfg.envs = EnvGroupsConfig(body="mover", stage="stage1", team_sizes=[2, 3, 4, 5, 6],
                               tables=list(DEFAULT_TABLES), envs_per_group=8, agents_per_group=32,
                               team_size_share=[2.0, 1.0, 1.0, 0.7, 0.5], episode_length=240,
                               eval_team_sizes=[8], reward_weights=list(MOVER_FORMATION_WEIGHTS))
    cfg.ppo = PPOConfig(horizon=32, epochs=4, minibatch_size=2048, learning_rate=2e-4,
                        learning_rate_schedule="linear", learning_rate_final=0.1, policy_average_decay=0.95,
                        critic_coef=2.0, max_grad_norm=1.0, bounds_loss_coef=10.0, task_reward_weight=1.0,
                        style_reward_weight=0.0, bootstrap_truncated=True,
                        team_noise_correlation=0.8, team_noise_frame="table", team_noise_team_sizes=[2],
                        minibatch_unit="agent_samples", value_norm_update="returns", value_norm_clip=None)
    cfg.amp = AMPConfig(enabled=False)
    cfg.network = NetworkConfig(token_dim=32, tokenizer_hidden=[64], ffn_dim=64, num_layers=2,
                                head_hidden=[128, 128], log_std=-1.0, max_team_size=8,
                                obs_norm_parts=["proprio", "object", "goal", "teammates"], mirror_symmetry=True,
                                teammate_padding="mask", tokenizer_final_relu=False, init="torch")
    # The mover's benchmark was tuned with these; the paper recipe's values (spec 3 / 8) are
    # not what `teamhoi bench mover-formation` measured, so it keeps them.
    cfg.envs.fall_grace_steps = 2
    cfg.envs.grace_table_height = True
    return cfg


PRESETS: dict[str, typing.Callable[[], TrainConfig]] = {
    "stage1": preset_stage1,
    "stage2": preset_stage2,
    "finetune": preset_finetune,
    "coohoi_star_2": lambda: _preset_coohoi(2),
    "coohoi_star_4": lambda: _preset_coohoi(4),
    "coohoi_star_8": lambda: _preset_coohoi(8),
    "smoke": preset_smoke,
    "mover_formation": preset_mover_formation,
}


# --------------------------------------------------------------------------- loading

def load_config(preset: str, yaml_path: str | Path | None = None, overrides: list[str] | None = None) -> TrainConfig:
    """Build a preset, apply a YAML file then KEY=VALUE overrides, validate once."""
    if preset not in PRESETS:
        raise ConfigError(f"preset: unknown preset {preset!r}; allowed values: " + ", ".join(PRESETS))
    return apply_overrides(PRESETS[preset](), yaml_path, overrides)


def apply_overrides(cfg: TrainConfig, yaml_path: str | Path | None = None,
                    overrides: list[str] | None = None) -> TrainConfig:
    """Apply a YAML file then KEY=VALUE overrides to `cfg` in place; validate once."""
    if yaml_path is not None:
        import yaml

        with open(yaml_path) as fh:
            data = yaml.safe_load(fh) or {}
        _apply_mapping(cfg, data, str(yaml_path))
    for text in overrides or []:
        apply_override(cfg, text)
    return cfg.validate()


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The config of `teamhoi train`: preset + --config YAML + --set overrides + dedicated flags.

    Dedicated flags (--seed, --device, --iterations, --output, --num-actors,
    --advantage-norm, --init-from) are applied last, as overrides, so they win over the YAML file.
    """
    return load_config(getattr(args, "preset", "smoke") or "smoke", getattr(args, "config", None),
                       args_overrides(args))


def args_overrides(args: argparse.Namespace) -> list[str]:
    """`--set` overrides followed by the dedicated flags' (see `config_from_args`)."""
    overrides = list(getattr(args, "overrides", None) or [])
    flag_map = {"seed": "train.seed", "device": "train.device", "iterations": "train.iterations",
                "output": "train.output_dir", "num_actors": "train.num_actors",
                "advantage_norm": "train.advantage_norm", "init_from": "train.init_from",
                "learner_replicas": "learner.replicas"}
    for attr, key in flag_map.items():
        v = getattr(args, attr, None)
        if v is not None:
            overrides.append(f"{key}={v}")
    return overrides


def describe(cfg_cls=TrainConfig, prefix: str = "") -> list[str]:
    """One line per field: `key (type, limits): help` (used by docs and error messages)."""
    lines = []
    for f in dataclasses.fields(cfg_cls):
        if f.name in SECTIONS and cfg_cls is TrainConfig:
            lines += describe(SECTIONS[f.name], f"{f.name}.")
            continue
        tp = _field_type(cfg_cls, f.name)
        lines.append(f"{prefix}{f.name} ({getattr(tp, '__name__', str(tp))}; {_describe_limits(f.metadata)}): "
                     f"{f.metadata.get('help', '')}")
    return lines


def clone(cfg: TrainConfig) -> TrainConfig:
    return copy.deepcopy(cfg)
