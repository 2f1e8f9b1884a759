"""Typed training configuration: presets, YAML / command-line overrides, one validation pass.

`TrainConfig` composes the sections, each declared once by its component with help text and
limits in the field metadata (teamhoi.schema): `envs` = teamhoi.task.env_config.EnvGroupsConfig,
`ppo` = teamhoi.rl.ppo_config.PPOConfig, `amp` = teamhoi.rl.amp_config.AMPConfig and `network` =
teamhoi.nn.network_config.NetworkConfig; each is also its component's settings (the PPO learner,
the discriminator learner, the actor-critic), whose `from_config` adds what the run supplies
beside the section's keys (run-level train.* values, the body's dimensions, the stage, another
section's values). `learner` and `shaping` (the mechanisms that are not in the method, which
only the mover presets switch on: `ShapingConfig`) are declared here. This module keeps the
cross-field validation, the overrides and the presets; validation, error messages and
`teamhoi config show` all come from the declarations. A config is validated once, when it is
built by `load_config` (and again by `TrainConfig.validate()` if a caller mutates it by hand);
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
  mover_stage1, _stage2, _finetune  the curriculum on movers (issue 35): spec 9's stages with
                                    mover_formation's learner; `teamhoi train --curriculum mover`
  mover_coohoi_star_<n>_<stage>     CooHOI*-n (n = 2, 4, 8) on movers, the same three stages
                                    (spec 11: stage 1 a single agent); `--curriculum mover_coohoi_star_<n>`

Override syntax: `section.field=value` (e.g. `ppo.learning_rate=1e-4`,
`envs.team_sizes=[2,3,4]`, `train.seed=3`; top-level fields may also be given without the
`train.` prefix); one entry of a mapping field as `section.field.name=value` (e.g.
`envs.reward_weights.form=1.2`). Values are parsed by the field's declared type.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import difflib
import logging
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from teamhoi.constants import BODIES, GOAL_DISTANCE_RANGE, REWARD_TERMS, body_kind
from teamhoi.nn.network_config import NetworkConfig
from teamhoi.rl.amp_config import AMPConfig
from teamhoi.rl.group_config import ReplicaGroupConfig
from teamhoi.rl.ppo_config import PPOConfig
from teamhoi.schema import ConfigError, describe_limits, field_type, is_key, unwrap_optional, validate_fields
from teamhoi.schema import config_field as _f
from teamhoi.sim.tables import DEFAULT_TABLES, is_table_path, list_tables, load_table
from teamhoi.task.env_config import EnvGroupsConfig, check_goal_distance_range

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parent.parent
MOTIONS_DIR = REPO_ROOT / "assets" / "motions"
# Actors from which a service run is a large cluster (docs/services.md "Large clusters"): one
# slow actor then holds every synchronous round, so lag 1 with a straggler cut-off is the
# documented setting, and the learner service says so when a run this large has neither.
LARGE_CLUSTER_ACTORS = 64


# --------------------------------------------------------------------------- sections


@dataclass
class LearnerGroupConfig(ReplicaGroupConfig):
    """The PPO learner as a group of replica processes (issue 27, docs/services.md); its
    fields are `teamhoi.rl.group_config.ReplicaGroupConfig`'s, which the `amp` section shares,
    and the minibatch of each replica."""

    minibatch_per_replica: int = _f(
        0,
        min=0,
        max=1 << 22,
        help="learner group: units (ppo.minibatch_unit) each of the `replicas` replicas keeps per "
        "gradient step, so one step covers minibatch_per_replica x replicas and K GPUs each keep "
        "a full minibatch (issue 36; an epoch then has ~1/K as many steps, and the discriminator's "
        "per-PPO-minibatch schedule as many as the PPO learner). Every layout, --single-process "
        "included, runs that same step, so the update does not depend on the layout. 0 = the "
        "step is ppo.minibatch_size split over the replicas (spec 8's update whatever the "
        "replica count; beyond K ~ 8-16 each replica's share is too small to fill a GPU)",
    )


# Frames of the team component of the correlated exploration noise (teamhoi.rl.exploration).
TEAM_NOISE_FRAMES = ("heading", "table")


@dataclass
class ShapingConfig:
    """The `shaping` section: mechanisms that are not in the method (spec 1-13) and that only
    the mover presets switch on (`MoverShaping`). Every default is off, i.e. the method, so
    the other sections hold what the spec defines and a reader sees the departures here, in
    one place. The components that implement them read `cfg.shaping` (the sampler's noise,
    the trainer callbacks, the environments' termination, the network builder's mirror).
    Why the mover uses each, and what it was measured against: docs/results/README.md
    ("mover-formation design choices")."""

    team_noise_correlation: float = _f(
        0.0,
        min=0.0,
        max=1.0,
        help="correlation rho of the exploration noise between the agents of one environment: "
        "eps = sqrt(rho) z_team + sqrt(1 - rho) z_agent, in each agent's heading frame (every "
        "agent's marginal stays N(mean, std), so log-probs are unchanged). 0 (spec 8): independent "
        "noise; > 0 makes agents facing the table turn round it together (teamhoi.rl.exploration)",
    )
    team_noise_frame: str = _f(
        "heading",
        choices=TEAM_NOISE_FRAMES,
        help="frame of the team component of the correlated noise: 'heading' (every action dim in each "
        "agent's heading frame), or 'table' (mover only: the planar velocity dims' team component is "
        "drawn as radial / tangential about the table centre and rotated into each agent's heading "
        "frame, so one draw moves the whole team round the table the same way whichever way each agent "
        "faces; the other dims as 'heading')",
    )
    team_noise_team_sizes: list[int] | None = _f(
        None,
        item_min=1,
        item_max=16,
        help="team sizes whose environments get the correlated noise (the others independent noise); "
        "null = every team size",
    )
    mirror_symmetry: bool = _f(
        False,
        help="make the actor mirror-equivariant and the critic mirror-invariant by construction "
        "(left-right reflection of the scene, teamhoi.nn.mirror; the network's "
        "NetworkConfig.mirror_symmetry, stored with its checkpoints); mover body only. false (spec 7): off",
    )
    policy_average_decay: float = _f(
        0.0,
        min=0.0,
        max=0.999,
        help="exponential moving average of the actor-critic's weights and normalisers, updated after "
        "every PPO iteration with this decay (Polyak averaging of the iterates, teamhoi.train.callbacks); "
        "the average is what evaluation uses (checkpoint field learner.average) while training samples "
        "with the current weights. 0 (spec 8 has none): off",
    )
    select_best_window: int = _f(
        0,
        min=0,
        max=100000,
        help="keep the best snapshot of the run (teamhoi.train.selection): after every iteration, score "
        "the training episodes that ended in the last W iterations by the minimum over team sizes "
        "of the mean over tables of end-of-episode r_form / best achievable, and keep the evaluated "
        "weights (the average when shaping.policy_average_decay > 0) whenever the score is the best so "
        "far; checkpoints carry them (selection.best_state) and evaluation uses them. Training "
        "continues from the current weights. 0 (spec 8 has none): off",
    )
    grace_table_height: bool = _f(
        False,
        help="apply envs.fall_grace_steps to the table-height test too (table centre below 0.70 m / "
        "above 1.30 m; the environments' EnvConfig.grace_table_height); false = spec 3 as corrected "
        "on 2026-12-18 (the reference tests the table from the first step)",
    )
    goal_distance_range: list[float] | None = _f(
        None,
        item_min=0.0,
        item_max=GOAL_DISTANCE_RANGE[1],
        help="[low, high] m: the training environments draw the goal's distance from the table uniformly "
        "in this range (the environments' EnvConfig.goal_distance_range; a curriculum over goal distances, "
        "the mover stages' MOVER_STAGE_GOAL_DISTANCE); evaluation keeps spec 3's draw. null = spec 3's "
        "3..10 m",
    )

    def validate(self) -> None:
        check_goal_distance_range(self.goal_distance_range, "shaping.goal_distance_range")


@dataclass
class TrainConfig:
    """One training run: the sections above plus run-level settings."""

    preset: str = _f("custom", help="name of the preset this config was built from (informational)")
    seed: int = _f(0, min=0, max=2**31 - 1, help="seed of every RNG (torch, numpy, envs, sampler)")
    device: str = _f(
        "cpu", choices=("cpu", "cuda", "auto"), help="torch device of the learner; 'auto' = cuda when available"
    )
    iterations: int = _f(
        1000, min=1, max=10**9, help="training iterations (one rollout of every env group + one update each)"
    )
    checkpoint_interval: int = _f(
        50, min=0, max=10**9, help="write a checkpoint every K iterations (and at the end); 0 = only at the end"
    )
    keep_checkpoints: int = _f(3, min=1, max=1000, help="checkpoints kept in the run folder (oldest deleted)")
    output_dir: str = _f("runs/default", help="run folder for checkpoints, metrics, logs and plots")
    advantage_norm: str = _f(
        "team_size",
        choices=("team_size", "global"),
        help="advantage normalisation: per team size (TeamHOI, spec 8) or global (ablation)",
    )
    max_policy_lag: int = _f(
        0,
        min=0,
        max=1000,
        help="accepted policy-version lag of a chunk (service), or 1 = collect the next batch while updating "
        "(pipelined trainer); 0 = synchronous PPO. 1 (the decoupled objective, spec 8) with round_quorum < 1 "
        "is the default for large clusters (docs/services.md 'Large clusters'): a warning says so from "
        f"{LARGE_CLUSTER_ACTORS} actors",
    )
    round_quorum: float = _f(
        1.0,
        min=0.01,
        max=1.0,
        help="(service) straggler cut-off: a round closes once this fraction of the counted actors' "
        "(actor, env group) chunks arrived; the rest stay registered and, with max_policy_lag >= 1, "
        "their late chunks go into the next round (services/update/assembler.py 'Stragglers'). 1 = "
        "every round waits for every actor (up to $TEAMHOI_ACTOR_TIMEOUT_S). Large clusters "
        "(docs/services.md 'Large clusters'): max_policy_lag 1 with round_quorum 0.95",
    )
    straggler_deadline_s: float = _f(
        0.0,
        min=0.0,
        max=86400.0,
        help="(service) straggler cut-off by time: a round closes this many seconds after its first "
        "chunk with whatever arrived (the late actors stay registered, as with round_quorum); 0 = none",
    )
    num_actors: int = _f(2, min=1, max=4096, help="(service) number of Ray rollout actors")
    torch_threads: int = _f(0, min=0, max=256, help="torch intra-op threads; 0 = leave torch's default")
    init_from: str | None = _f(
        None,
        help="start from another run's learners (a run folder or checkpoint: actor-critic, normalisers, Adam, "
        "both discriminators; their buffers with init_from_buffers; fresh environments, counters at 0; "
        "spec 9's stage chaining, teamhoi.train.init_from); null = fresh weights",
    )
    init_from_buffers: bool = _f(
        False,
        help="with init_from: also take the source's AMP agent replay and (same motion sets) demo buffers; "
        "false = the reference's stage change: an empty replay and fresh demo draws",
    )
    tracker: str = _f(
        "none",
        choices=("none", "mlflow"),
        help="experiment tracker the run is also logged to (teamhoi.train.tracking): 'mlflow' "
        "(pip install 'teamhoi[tracking]') logs the config, every iteration's metrics, the "
        "learning curves and the run's status; 'none' = the run folder only",
    )
    tracker_uri: str | None = _f(
        None,
        help="with tracker=mlflow: the MLflow tracking URI (sqlite:///..., http://..., "
        "...); null = the run's own SQLite store <run>/mlflow/mlflow.db",
    )
    envs: EnvGroupsConfig = field(default_factory=EnvGroupsConfig, metadata={"help": "environment groups"})
    ppo: PPOConfig = field(default_factory=PPOConfig, metadata={"help": "PPO"})
    amp: AMPConfig = field(default_factory=AMPConfig, metadata={"help": "AMP discriminators"})
    network: NetworkConfig = field(default_factory=NetworkConfig, metadata={"help": "actor/critic network"})
    learner: LearnerGroupConfig = field(
        default_factory=LearnerGroupConfig, metadata={"help": "PPO learner group (replica processes)"}
    )
    shaping: ShapingConfig = field(
        default_factory=ShapingConfig, metadata={"help": "mechanisms not in the method (mover presets only)"}
    )

    # ------------------------------------------------------------------ helpers
    def validate(self) -> TrainConfig:
        _sync_run_level(self)
        validate_fields(self, "")
        for sec in SECTIONS:  # a section's own checks beyond its fields' (e.g. network.heads)
            section_check = getattr(getattr(self, sec), "validate", None)
            if section_check is not None:
                section_check()
        _validate_cross_fields(self)
        return self

    def to_dict(self) -> dict:
        """Every key of the config (the sections' run-level fields, copies of train.*, and their
        derived fields, set by the components' builders, left out)."""
        out = dataclasses.asdict(self)
        for sec, cls in SECTIONS.items():
            for f in dataclasses.fields(cls):
                if not is_key(f):
                    out[sec].pop(f.name, None)
        return out

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        cfg = cls()
        _apply_mapping(cfg, data, "")
        return cfg.validate()

    def ppo_step_minibatch(self) -> int:
        """Units (ppo.minibatch_unit) of one PPO gradient step over the whole learner: spec 8's
        ppo.minibatch_size, or learner.minibatch_per_replica x learner.replicas (each replica
        keeps a full minibatch, LearnerGroupConfig). The PPO learner, the discriminator's
        per-PPO-minibatch schedule and the dry run (`config show --schedule`) all count with it."""
        per_replica = int(self.learner.minibatch_per_replica)
        return per_replica * int(self.learner.replicas) if per_replica else int(self.ppo.minibatch_size)

    def uses_amp(self) -> bool:
        """Whether the run trains with the AMP style prior (spec 6): amp.enabled and a body that
        has one (`BodyKind.has_amp`; validation refuses amp.enabled for any other)."""
        return bool(self.amp.enabled) and body_kind(self.envs.body).has_amp

    def resolved_device(self) -> str:
        if self.device != "auto":
            return self.device
        # deferred: torch: heavy, loaded only where this runs (the module imports without it)
        import torch

        dev = "cuda" if torch.cuda.is_available() else "cpu"
        log.info("device 'auto' resolved to %s", dev)
        return dev

    def motion_path(self, name: str) -> Path:
        """Motion-set YAML: a bare file name is looked up in assets/motions/."""
        p = Path(name)
        return p if p.is_absolute() or p.parent != Path(".") else MOTIONS_DIR / p


SECTIONS = {
    "envs": EnvGroupsConfig,
    "ppo": PPOConfig,
    "amp": AMPConfig,
    "network": NetworkConfig,
    "learner": LearnerGroupConfig,
    "shaping": ShapingConfig,
}


def _run_level_fields(cls) -> list[str]:
    """Fields of a section that take the run-level field of the same name (schema `run_level`)."""
    return [f.name for f in dataclasses.fields(cls) if f.metadata.get("run_level")]


def _sync_run_level(cfg: TrainConfig) -> None:
    """Copy train.<name> into every section field declared run-level (e.g. ppo.seed)."""
    for sec in SECTIONS:
        obj = getattr(cfg, sec)
        for name in _run_level_fields(type(obj)):
            setattr(obj, name, getattr(cfg, name))


# --------------------------------------------------------------------------- validation


def _validate_cross_fields(cfg: TrainConfig) -> None:
    """Constraints that involve more than one field, checked in this order (the first broken
    one is the error raised)."""
    _check_values_from(cfg)
    _check_team_sizes_and_tables(cfg.envs)
    _check_team_size_share(cfg.envs)
    _check_total_envs(cfg.envs)
    _check_body_shaping(cfg.envs, cfg.shaping)
    _check_network(cfg.envs, cfg.network)
    _check_group_addresses(cfg)
    _check_amp(cfg)
    _warn_whole_batch_minibatch(cfg)


def _check_values_from(cfg: TrainConfig) -> None:
    if cfg.ppo.values_from == "learner" and cfg.max_policy_lag != 0:
        # The learner's critic is the one that sampled only for chunks of its own version.
        raise ConfigError(
            f"ppo.values_from='learner' needs max_policy_lag 0 (got {cfg.max_policy_lag}): a chunk of an older "
            "policy version would get a newer critic's values; allowed: max_policy_lag=0, or ppo.values_from=sampler"
        )


def _check_team_sizes_and_tables(e: EnvGroupsConfig) -> None:
    if len(set(e.team_sizes)) != len(e.team_sizes):
        raise ConfigError(f"envs.team_sizes: duplicate team sizes in {e.team_sizes}")
    _check_tables(e)  # first: it makes table files' paths absolute, so duplicates compare equal
    if len(set(e.tables)) != len(e.tables):
        raise ConfigError(f"envs.tables: duplicate tables in {e.tables}")


def _check_team_size_share(e: EnvGroupsConfig) -> None:
    if e.team_size_share is not None:
        if len(e.team_size_share) != len(e.team_sizes):
            raise ConfigError(
                f"envs.team_size_share: {e.team_size_share} has {len(e.team_size_share)} entries; "
                f"expected one per envs.team_sizes entry ({len(e.team_sizes)}) or null"
            )
        if e.agents_per_group is None and e.total_envs is None:
            raise ConfigError(
                "envs.team_size_share: needs envs.agents_per_group or envs.total_envs (it scales "
                "agents or environments per team size); allowed: null, or set one of them"
            )
    if e.team_size_draw == "per_reset" and e.team_size_share is not None:
        raise ConfigError(
            f"envs.team_size_share: {e.team_size_share} fixes each team size's share, but "
            "envs.team_size_draw='per_reset' lets the episode lengths set it; allowed: null with "
            "per_reset, or envs.team_size_draw='fixed'"
        )


def _check_total_envs(e: EnvGroupsConfig) -> None:
    if e.total_envs is None:
        return
    if e.agents_per_group is not None:
        raise ConfigError(
            f"envs.total_envs: {e.total_envs} and envs.agents_per_group {e.agents_per_group} both "
            "size the groups; allowed: one of them, the other null"
        )
    groups = len(e.team_sizes) * len(e.tables)  # every group needs one environment
    if e.total_envs < groups:
        raise ConfigError(
            f"envs.total_envs: {e.total_envs} is fewer than the {groups} (team size, table) groups; "
            f"allowed: at least {groups}, or null"
        )
    empty = [(n, t) for n, t, envs in e.group_envs() if envs == 0]
    if empty:
        raise ConfigError(
            f"envs.team_size_share: {e.team_size_share} leaves the groups {empty} of "
            f"envs.total_envs={e.total_envs} without an environment; allowed: shares that give "
            "every (team size, table) group at least one"
        )


def _check_body_shaping(e: EnvGroupsConfig, s: ShapingConfig) -> None:
    """The shaping mechanisms that only some bodies support."""
    body = body_kind(e.body)
    planar = [k for k, b in BODIES.items() if b.planar_actions]
    if s.team_noise_frame == "table" and not body.planar_actions:
        raise ConfigError(
            f"shaping.team_noise_frame: 'table' needs a body whose actions 0 and 1 are planar velocities "
            f"({', '.join(planar)}), got envs.body={e.body!r}; allowed: 'heading', or envs.body "
            + " / ".join(repr(k) for k in planar)
        )
    mirrored = [k for k, b in BODIES.items() if b.mirror]
    if s.mirror_symmetry and not body.mirror:
        raise ConfigError(
            f"shaping.mirror_symmetry: true needs a body with a left/right map "
            f"({', '.join(mirrored)}; the {e.body}'s is not implemented), got envs.body={e.body!r}; "
            "allowed: false, or envs.body " + " / ".join(repr(k) for k in mirrored)
        )


def _check_network(e: EnvGroupsConfig, n: NetworkConfig) -> None:
    largest = max(e.team_sizes + e.eval_team_sizes)
    if n.max_team_size < largest:
        raise ConfigError(
            f"network.max_team_size: {n.max_team_size} is smaller than the largest "
            f"trained/evaluated team size {largest}; allowed range [{largest}, 64]"
        )
    # CooHOI* (spec 11) has no teammate tokens, so its network must not be asked to read
    # formation cues, and the TeamHOI network gets the TeamHOI task: the two go together.
    if (n.architecture == "coohoi_star") != (e.task_variant == "coohoi_star"):
        raise ConfigError(
            f"envs.task_variant: {e.task_variant!r} does not match network.architecture="
            f"{n.architecture!r}; allowed: both 'coohoi_star' (spec 11) or both 'teamhoi'"
        )


def _check_group_addresses(cfg: TrainConfig) -> None:
    for key, group in (("learner.group_address", cfg.learner), ("amp.group_address", cfg.amp)):
        problem = group_address_problem(group.group_address)
        if problem:
            raise ConfigError(
                f"{key}: {group.group_address!r} {problem}; allowed: null (local followers) or "
                "HOST:PORT with a port in [1, 65535]"
            )


def _check_amp(cfg: TrainConfig) -> None:
    e, a = cfg.envs, cfg.amp
    if a.enabled and not body_kind(e.body).has_amp:
        raise ConfigError(
            f"amp.enabled: True is not allowed with envs.body={e.body!r} (the {e.body} has no AMP "
            "features); allowed values: False"
        )
    if a.enabled:
        for key in ("far_motions", "near_motions"):
            p = cfg.motion_path(getattr(a, key))
            if not p.exists():
                raise ConfigError(f"amp.{key}: motion set {str(p)!r} does not exist")


def _warn_whole_batch_minibatch(cfg: TrainConfig) -> None:
    rows = cfg.ppo.minibatch_unit == "env_rows"
    samples = cfg.ppo.horizon * sum((1 if rows else n) * envs for n, _, envs in cfg.envs.group_envs())
    step = cfg.ppo_step_minibatch()
    if step > samples:
        # A preset run with fewer environments than the paper's (a CPU box): the whole batch
        # is then one minibatch per epoch. Said once, loudly, rather than refused, so that a
        # paper preset can be sized down in environments alone.
        what = (
            "environment rows of one iteration (horizon x envs)"
            if rows
            else "agent samples of one iteration (horizon x envs x sum(team sizes))"
        )
        log.warning(
            "the PPO minibatch (%s) %d exceeds the %d %s: every epoch is ONE minibatch of the whole batch",
            "learner.minibatch_per_replica x learner.replicas"
            if cfg.learner.minibatch_per_replica
            else "ppo.minibatch_size",
            step,
            samples,
            what,
        )


def _check_tables(e: EnvGroupsConfig) -> None:
    """Every envs.tables entry names a table of assets/tables or a table file that loads
    (teamhoi.sim.tables). A table file's path is made absolute here, once: the rollout actors
    and services that build its environments may run in another working directory."""

    known = list_tables()
    for i, t in enumerate(e.tables):
        if not is_table_path(t):
            if t not in known:
                raise ConfigError(
                    f"envs.tables[{i}]: {t!r} is not allowed{did_you_mean(t, known) or ';'} allowed "
                    "values (assets/tables/*.yaml): " + ", ".join(known) + ", or the path of a "
                    "table YAML file"
                )
        else:
            e.tables[i] = t = str(Path(t).expanduser().resolve())
        try:
            load_table(t)
        except ValueError as err:
            raise ConfigError(f"envs.tables[{i}]: {err}") from err


def did_you_mean(word: str, choices: typing.Iterable[str]) -> str:
    """'; did you mean X?' (or 'X or Y?') for the choices closest to a mistyped word (difflib), else ''."""

    choices = list(choices)
    close = difflib.get_close_matches(word, choices, n=3, cutoff=0.6)
    if not close and "." in word:  # the right field name under another section, e.g. ppo.seed
        tail = word.rsplit(".", 1)[1]
        close = [c for c in choices if difflib.get_close_matches(tail, [c.rsplit(".", 1)[-1]], cutoff=0.8)][:3]
    return f"; did you mean {' or '.join(close)}?" if close else ""


def group_address_problem(address: str | None) -> str | None:
    """Why `address` is not a learner group's HOST:PORT (None: it is, or it is null). Only
    the form is checked here: the library opens no sockets (services.update.learner_group)."""
    if address is None:
        return None
    host, sep, port = str(address).rpartition(":")
    if not sep or not host or any(c.isspace() for c in host):
        return "is not HOST:PORT"
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        return f"has port {port!r}, not an integer in [1, 65535]"
    return None


def envs_for_team_size(e: EnvGroupsConfig, team_size: int) -> int:
    """Environments of a group of this team size (`EnvGroupsConfig.envs_for_team_size`)."""
    return e.envs_for_team_size(team_size)


# --------------------------------------------------------------------------- overrides


def _valid_keys() -> list[str]:
    keys = [f"train.{f.name}" for f in dataclasses.fields(TrainConfig) if f.name not in SECTIONS]
    for sec, cls in SECTIONS.items():
        keys += [f"{sec}.{f.name}" for f in dataclasses.fields(cls) if is_key(f)]
    return keys


# Fields retired in issue 25 (experiments no preset used) and issue 34 (train.eval_episodes:
# nothing read it, no final evaluation ever ran), with the value at which each was a no-op.
# A run's saved config.yaml from before may still carry them: at that value they are skipped
# (logged); any other value, and any `--set` of them, is an error (with the closest valid keys).
RETIRED_KEYS: dict[str, Any] = {
    "envs.still_weight": 0.0,
    "envs.spawn_radius": [8.0, 8.0],
    "ppo.clip_final": None,
    "ppo.log_std_final": None,
    "ppo.spread_shaping": 0.0,
    "train.eval_episodes": 0,
}


# Keys moved in issue 34 from the recipe's sections into `shaping` (ShapingConfig: mechanisms
# not in the method), old key -> new key. A run's saved config.yaml from before still loads,
# each value at its new key (logged); a `--set` of an old key is an error naming the new one.
MOVED_KEYS: dict[str, str] = {
    "ppo.team_noise_correlation": "shaping.team_noise_correlation",
    "ppo.team_noise_frame": "shaping.team_noise_frame",
    "ppo.team_noise_team_sizes": "shaping.team_noise_team_sizes",
    "network.mirror_symmetry": "shaping.mirror_symmetry",
    "ppo.policy_average_decay": "shaping.policy_average_decay",
    "train.select_best_window": "shaping.select_best_window",
    "envs.grace_table_height": "shaping.grace_table_height",
}


# Where the valid keys are listed, instead of listing ~100 of them in an error.
KEYS_HINT = "`teamhoi config show` prints every key with its value"


def _unknown_key_error(key: str) -> ConfigError:
    """The closest valid keys (difflib); with none close, the keys of the section named (or
    the sections), so the message stays one readable line instead of ~100 keys."""
    key = key.strip()
    hint = did_you_mean(key, _valid_keys())
    if not hint:
        sec = key.split(".")[0] if "." in key else "train"
        keys = [k for k in _valid_keys() if k.split(".")[0] == sec]
        hint = (
            f"; the keys of {sec}: " + ", ".join(k.split(".", 1)[1] for k in keys)
            if keys
            else "; the sections: " + ", ".join(["train", *SECTIONS])
        )
    return ConfigError(f"unknown config key {key!r}{hint} ({KEYS_HINT})")


def _listed_key(key: str, listed: dict[str, Any]) -> str | None:
    """The entry of `listed` (RETIRED_KEYS, MOVED_KEYS) that `key` names (a top-level field
    may be given without `train.`)."""
    key = key.strip()
    for k in (key, f"train.{key}"):
        if k in listed:
            return k
    return None


def _retired_error(key: str) -> ConfigError:
    return ConfigError(
        f"config key {key!r} was retired (no preset used it; every run now has its no-op "
        f"value {RETIRED_KEYS[key]!r}){did_you_mean(key, _valid_keys())} ({KEYS_HINT})"
    )


def _resolve_key(cfg: TrainConfig, key: str):
    """(object holding the field, field name, dotted path) for an override key."""
    retired = _listed_key(key, RETIRED_KEYS)
    if retired is not None:
        raise _retired_error(retired)
    moved = _listed_key(key, MOVED_KEYS)
    if moved is not None:
        raise ConfigError(
            f"config key {moved!r} moved to {MOVED_KEYS[moved]!r} (a mechanism not in the method: the "
            f"`shaping` section); give {MOVED_KEYS[moved]} instead ({KEYS_HINT})"
        )
    parts = key.strip().split(".")
    if len(parts) == 1:
        parts = ["train", parts[0]]
    if len(parts) != 2:
        raise _unknown_key_error(key)
    sec, name = parts
    if sec in SECTIONS and name in _run_level_fields(SECTIONS[sec]):
        raise ConfigError(f"config key {key!r} is set from train.{name}; give train.{name} instead")
    derived = (
        {f.name: f.metadata["help"] for f in dataclasses.fields(SECTIONS[sec]) if f.metadata.get("derived")}
        if sec in SECTIONS
        else {}
    )
    if name in derived:
        raise ConfigError(f"config key {key!r} is not set in the run config: {derived[name]} ({KEYS_HINT})")
    obj = cfg if sec == "train" else getattr(cfg, sec, None) if sec in SECTIONS else None
    names = {f.name for f in dataclasses.fields(obj) if is_key(f)} if obj is not None else set()
    if obj is None or name not in names or (sec == "train" and name in SECTIONS):
        raise _unknown_key_error(key)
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
    inner, optional = unwrap_optional(tp)
    if optional and text.strip().lower() in ("none", "null", "~", ""):
        return None
    if typing.get_origin(inner) is dict:  # a YAML flow mapping, e.g. {form: 1.2, lift: 0}
        try:
            value = yaml.safe_load(text) if text.strip() else {}
        except yaml.YAMLError:
            raise ConfigError(
                f"{path}: cannot parse {text!r} as a mapping; expected e.g. {{name: 1.0}}, or "
                f"give one entry as {path}.NAME=VALUE"
            ) from None
        return _coerce_yaml(path, {} if value is None else value, tp)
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
    inner, _ = unwrap_optional(tp)
    if typing.get_origin(inner) is dict:
        _, item_tp = typing.get_args(inner)
        if path == "envs.reward_weights" and value is None:  # a config.yaml from before issue 34
            return {}
        if path == "envs.reward_weights" and isinstance(value, list) and len(value) == len(REWARD_TERMS):
            # Before issue 34 the weights were a positional list in spec 5's order: a saved
            # config.yaml of such a run still loads (the ten names given, each its own value).
            log.info("envs.reward_weights: positional list %s read as the mapping by term name", value)
            value = dict(zip(REWARD_TERMS, value))
        if isinstance(value, dict):
            return {k: _coerce_yaml(f"{path}.{k}", v, item_tp) for k, v in value.items()}
        return value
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
    head, _, entry = key.strip().rpartition(".")
    if head.count(".") == 1 and head.split(".")[0] in SECTIONS and _is_mapping_field(cfg, head):
        # one entry of a mapping field, e.g. envs.reward_weights.form=1.2 (its name checked at validation)
        obj, name, path = _resolve_key(cfg, head)
        item_tp = typing.get_args(unwrap_optional(field_type(type(obj), name))[0])[1]
        setattr(obj, name, {**(getattr(obj, name) or {}), entry: _parse_scalar(f"{path}.{entry}", value, item_tp)})
        return
    obj, name, path = _resolve_key(cfg, key)
    setattr(obj, name, parse_value(path, value, field_type(type(obj), name)))


def _is_mapping_field(cfg: TrainConfig, key: str) -> bool:
    """Whether `section.field` names a field of mapping type (e.g. envs.reward_weights)."""
    sec, name = key.split(".")
    cls = SECTIONS[sec]
    if name not in {f.name for f in dataclasses.fields(cls)}:
        return False
    return typing.get_origin(unwrap_optional(field_type(cls, name))[0]) is dict


def _apply_mapping(cfg: TrainConfig, data: dict, source: str) -> None:
    if not isinstance(data, dict):
        raise ConfigError(f"{source or 'config'}: expected a mapping of sections, got {type(data).__name__}")
    for key, value in data.items():
        if key in SECTIONS:
            if not isinstance(value, dict):
                raise ConfigError(f"{key}: expected a mapping of fields, got {value!r}")
            for sub, v in value.items():
                _apply_saved_key(cfg, f"{key}.{sub}", v, source)
        else:
            _apply_saved_key(cfg, key if key.startswith("train.") else f"train.{key}", value, source)


def _apply_saved_key(cfg: TrainConfig, key: str, value: Any, source: str) -> None:
    """One `section.field` of a YAML mapping (a --config file, a saved config.yaml, a config
    dict): a retired key at its no-op value is skipped and a moved key goes to its new place
    (both logged, so that an older run's config still loads); any other key is set."""
    if key in RETIRED_KEYS and value == RETIRED_KEYS[key]:
        log.info("%s: retired key %s at its no-op value %r skipped", source or "config", key, value)
        return
    if key in MOVED_KEYS:
        log.info("%s: key %s moved to %s (issue 34): %r set there", source or "config", key, MOVED_KEYS[key], value)
        key = MOVED_KEYS[key]
    obj, name, path = _resolve_key(cfg, key)
    setattr(obj, name, _coerce_yaml(path, value, field_type(type(obj), name)))


# --------------------------------------------------------------------------- presets


def _humanoid_stage(stage: str, team_sizes: list[int], episode_length: int, minibatch: int) -> TrainConfig:
    stage1 = stage == "stage1"
    cfg = TrainConfig(preset=stage)
    # The reference's batch (its README: --num_envs 1024; horizon 32): 1024 environments split
    # as evenly as possible over the (team size, table) groups (`EnvGroupsConfig.group_envs`),
    # so one iteration is 32768 rows, 2 minibatches of 16384 (4 of 8192 in fine-tune) per epoch.
    # Team sizes stay fixed per group (envs.team_size_draw 'fixed', equal shares): it runs in
    # every mode, the services included; 'per_reset' is the reference's draw at each reset
    # (spec 3, docs/method.md sections 3 and 14), in the local modes only.
    cfg.envs = EnvGroupsConfig(
        body="humanoid",
        stage=stage,
        team_sizes=team_sizes,
        tables=list(DEFAULT_TABLES),
        total_envs=REFERENCE_ENVS,
        episode_length=episode_length,
    )
    cfg.ppo = PPOConfig(minibatch_size=minibatch)
    cfg.amp = AMPConfig(
        far_motions="far_table_stage1.yaml" if stage1 else "far_table.yaml",
        near_motions="near_table_stage1.yaml" if stage1 else "near_table.yaml",
    )
    # Spec 7: the reference zero-pads teammates to the stage's training maximum (3 tokens in
    # stages 1-2, 7 in fine-tune) and attends the padded tokens.
    cfg.network = NetworkConfig(teammate_padding="zero", max_team_size=max(team_sizes))
    cfg.output_dir = f"runs/{stage}"
    return cfg


# Environments of the reference's training commands (sail-sg/TeamHOI README: --num_envs 1024).
REFERENCE_ENVS = 1024


def preset_stage1() -> TrainConfig:
    """Spec 9 stage 1: 1..4 agents, 400 steps, walk/formation/hand/contact/lift rewards."""
    return _humanoid_stage("stage1", [1, 2, 3, 4], 400, 16384)


def preset_stage2() -> TrainConfig:
    """Spec 9 stage 1+2: 2..4 agents, 600 steps, all rewards, goal multiplier 1."""
    return _humanoid_stage("stage2", [2, 3, 4], 600, 16384)


def preset_finetune() -> TrainConfig:
    """Spec 9 fine-tune: 2..8 agents, 600 steps, minibatch 8192 rows. Zero-pad teammates to 7."""
    return _humanoid_stage("finetune", [2, 3, 4, 5, 6, 7, 8], 600, 8192)


def _preset_coohoi(n: int) -> TrainConfig:
    """Spec 11 CooHOI*: one model per team size, self-attention only, no teammate tokens."""
    cfg = _humanoid_stage("finetune", [n], 600, 16384 if n <= 4 else 8192)
    cfg.preset = f"coohoi_star_{n}"
    cfg.network.architecture = "coohoi_star"
    cfg.envs.task_variant = "coohoi_star"
    cfg.network.max_team_size = n
    cfg.output_dir = f"runs/coohoi_star_{n}"
    return cfg


def preset_coohoi_star_2() -> TrainConfig:
    """Spec 11 CooHOI* baseline: one model for 2 agents, self-attention only, no teammate tokens."""
    return _preset_coohoi(2)


def preset_coohoi_star_4() -> TrainConfig:
    """Spec 11 CooHOI* baseline: one model for 4 agents, self-attention only, no teammate tokens."""
    return _preset_coohoi(4)


def preset_coohoi_star_8() -> TrainConfig:
    """Spec 11 CooHOI* baseline: one model for 8 agents, self-attention only, no teammate tokens."""
    return _preset_coohoi(8)


def preset_smoke() -> TrainConfig:
    """Humanoid, CPU-sized: 2 groups (n = 1, 2) of 2 envs, horizon 8, small networks.

    Exercises every path of the full trainer (AMP on, both discriminators, checkpoints) in
    seconds; its numbers mean nothing.
    """
    # One torch thread: on a shared CPU box two threads per process spin against each other.
    cfg = TrainConfig(preset="smoke", iterations=3, checkpoint_interval=2, output_dir="runs/smoke", torch_threads=1)
    cfg.envs = EnvGroupsConfig(
        body="humanoid", stage="stage1", team_sizes=[1, 2], tables=["square"], envs_per_group=2, episode_length=64
    )
    cfg.ppo = PPOConfig(horizon=8, epochs=2, minibatch_size=16, learning_rate=1e-4)
    # Discriminator lr 1e-3: three tiny updates must already separate agent from demo windows.
    # full_min_samples 8: the reference's 500 far samples per step never occur at these sizes.
    cfg.amp = AMPConfig(
        hidden_sizes=[128, 64],
        minibatch_size=32,
        epochs=2,
        learning_rate=1e-3,
        replay_size=2048,
        replay_keep_prob=0.5,
        demo_buffer_size=2048,
        demo_refresh=64,
        full_min_samples=8,
    )
    cfg.network = NetworkConfig(
        tokenizer_hidden=[64, 32], ffn_dim=64, num_layers=2, head_hidden=[64, 64], max_team_size=2
    )
    return cfg


def _shaping(key: str, value: Any, why: str):
    """A field of `MoverShaping`: the value the mover preset gives the run-config key `key`
    and why; its limits are the key's own (declared once, in its section)."""
    sec, name = key.split(".")
    target = {f.name: f for f in dataclasses.fields(TrainConfig if sec == "train" else SECTIONS[sec])}[name]
    meta = {**target.metadata, "help": why, "key": key}
    if isinstance(value, (list, dict)):
        return field(default_factory=lambda: copy.deepcopy(value), metadata=meta)
    return field(default=value, metadata=meta)


@dataclass
class MoverShaping:
    """The `mover_formation` preset's departures from the paper recipe (spec 8 / 9) beyond its
    sizes: the knobs that only this preset moves, each with what it is and why, as one named
    component of the preset. Each field is the value of the run-config key in its metadata
    (`MoverShaping.keys()`), with that key's limits; `apply` writes them into a config. The
    mechanisms that are not in the method are keys of the `shaping` section (ShapingConfig,
    off by default); the rest are values of spec-defined keys of their own sections (the
    learning rate, the critic weight, ...). Each is an ordinary key, so
    `--set shaping.team_noise_correlation=0` ablates one.

    Sized for a 20-minute budget on 2 CPU cores (the humanoid presets assume days on a GPU) and
    aimed at the one thing the benchmark scores, the formation. What each was measured against
    is in docs/results/README.md ("mover-formation design choices"), the figures of the preset
    itself in its benchmark table (`teamhoi bench mover-formation`, teamhoi.bench.mover).
    """

    # rewards and episodes
    reward_weights: dict[str, float] = _shaping(
        "envs.reward_weights",
        {"form": 1.2, "hand": 0.0, "contact": 0.0, "lift": 0.0},
        "stage 1's walking terms (r_pos 0.2, r_vel 0.4, sqrt(r_face r_ang) 0.2) and r_form at 1.2, twice stage 1's "
        "0.6: for a pair every opposite placement is a local maximum for one agent's move, so the formation's "
        "signal is weak next to the walking terms'. Hand / contact / lift off (weight 0: not computed), so only "
        "the formation distinguishes places round the table",
    )
    fall_grace_steps: int = _shaping(
        "envs.fall_grace_steps", 2, "the grace the benchmark was tuned with (the paper recipe's, spec 3, is 1)"
    )
    grace_table_height: bool = _shaping(
        "shaping.grace_table_height",
        True,
        "the grace applied to the table-height test too, as the benchmark was tuned (the recipe: false)",
    )
    # samples
    agents_per_group: int | None = _shaping(
        "envs.agents_per_group", 32, "32 agents per (team size, table) group, scaled per team size by team_size_share"
    )
    team_size_share: list[float] | None = _shaping(
        "envs.team_size_share",
        [2.0, 1.0, 1.0, 0.7, 0.5],
        "pairs, the hardest size, get twice the samples of three or four agents",
    )
    minibatch_unit: str = _shaping(
        "ppo.minibatch_unit", "agent_samples", "minibatches of 2048 agent samples (not environment rows)"
    )
    # optimisation
    learning_rate: float = _shaping(
        "ppo.learning_rate",
        2e-4,
        "not spec 8's 2e-5, tuned for a 28-DoF body and days of updates: the mover has 4 action dims and ~200 "
        "updates in the budget",
    )
    learning_rate_schedule: str = _shaping(
        "ppo.learning_rate_schedule",
        "linear",
        "annealed linearly to 2e-5 (learning_rate_final 0.1), against a late drift away from a formation found earlier",
    )
    policy_average_decay: float = _shaping(
        "shaping.policy_average_decay",
        0.95,
        "the weights averaged over iterations (about the last 20), against the same late drift",
    )
    select_best_window: int = _shaping(
        "shaping.select_best_window",
        20,
        "the best snapshot of the run kept (teamhoi.train.selection): the run's "
        "product is its best window of training episodes, not its last iterate",
    )
    max_grad_norm: float = _shaping("ppo.max_grad_norm", 1.0, "gradients clipped at norm 1 (spec 8: none)")
    critic_coef: float = _shaping("ppo.critic_coef", 2.0, "critic loss weight 2 (spec 8: 5)")
    value_norm_update: str = _shaping(
        "ppo.value_norm_update", "returns", "the value normaliser follows the returns only"
    )
    value_norm_clip: float | None = _shaping("ppo.value_norm_clip", None, "normalised values not clipped")
    obs_norm_update: str = _shaping(
        "ppo.obs_norm_update", "per_update", "observation statistics updated once per update, not per minibatch"
    )
    # exploration
    team_noise_correlation: float = _shaping(
        "shaping.team_noise_correlation",
        0.8,
        "pairs explore with noise correlated between teammates (teamhoi.rl.exploration; not in the spec): a pair "
        "standing opposite climbs only by turning round the table together, and independent tangential pushes "
        "cancel on average",
    )
    team_noise_frame: str = _shaping(
        "shaping.team_noise_frame",
        "table",
        "that noise in the table frame (the mover's actions 0 and 1 are planar velocities)",
    )
    team_noise_team_sizes: list[int] | None = _shaping("shaping.team_noise_team_sizes", [2], "for pairs only")
    # network
    log_std: float = _shaping(
        "network.log_std", -1.0, "the humanoid's -2.9 is for PD targets; the mover's actions are velocity commands"
    )
    obs_norm_parts: list[str] = _shaping(
        "network.obs_norm_parts",
        ["proprio", "object", "goal", "teammates"],
        "every observation part normalised (spec 4 normalises the humanoid's proprioception and the table; the "
        "teammate parts, metres up to ~9, would dominate the mover's input)",
    )
    mirror_symmetry: bool = _shaping(
        "shaping.mirror_symmetry",
        True,
        "a mirror-symmetric actor and critic (teamhoi.nn.mirror; not in the spec): without it trained teams "
        "turned round the table one way wherever they stood",
    )
    teammate_padding: str = _shaping(
        "network.teammate_padding",
        "mask",
        "absent teammates masked out of attention (the reference attends zero tokens)",
    )
    tokenizer_final_relu: bool = _shaping(
        "network.tokenizer_final_relu", False, "no ReLU after the tokenizers' last layer"
    )
    init: str = _shaping("network.init", "torch", "torch's default initialisation (not the reference's)")

    def __post_init__(self) -> None:
        validate_fields(self, "MoverShaping.")  # once, against each key's limits

    @classmethod
    def keys(cls) -> dict[str, str]:
        """field name -> the run-config key it sets."""
        return {f.name: f.metadata["key"] for f in dataclasses.fields(cls)}

    def apply(self, cfg: TrainConfig) -> TrainConfig:
        """Write every value into `cfg` (in place; validated with the config)."""
        for name, key in self.keys().items():
            sec, field_name = key.split(".")
            setattr(cfg if sec == "train" else getattr(cfg, sec), field_name, copy.deepcopy(getattr(self, name)))
        return cfg


def preset_mover_formation() -> TrainConfig:
    """Formation-learning test with point-mass 'mover' bodies (`teamhoi bench mover-formation`).

    Team sizes 2..6 on the three default tables, zero-shot evaluation at 8. Sizes here: 240-step
    episodes (walk 7-8 m, then spread), horizon 32, minibatches of 2048 agent samples, 4 epochs; a
    small transformer (token 32, 2 layers, MLPs 64 / 128): on a CPU the update is the cost per
    sample, and the task needs little capacity; AMP off (the mover has no style prior), so the
    task reward alone. Time-limit truncations are bootstrapped (`ppo.bootstrap_truncated`, the
    default): the critic cannot see the time. Every other departure from the recipe is
    `MoverShaping`, with its reason.
    """
    cfg = TrainConfig(
        preset="mover_formation",
        iterations=100000,
        checkpoint_interval=0,
        output_dir="runs/mover_formation",
        torch_threads=1,
    )
    cfg.envs = EnvGroupsConfig(
        body="mover",
        stage="stage1",
        team_sizes=[2, 3, 4, 5, 6],
        tables=list(DEFAULT_TABLES),
        envs_per_group=8,
        episode_length=240,
        eval_team_sizes=[8],
    )
    cfg.ppo = PPOConfig(
        horizon=32,
        epochs=4,
        minibatch_size=2048,
        learning_rate_final=0.1,
        bounds_loss_coef=10.0,
        task_reward_weight=1.0,
        style_reward_weight=0.0,
        bootstrap_truncated=True,
    )
    cfg.amp = AMPConfig(enabled=False)
    cfg.network = NetworkConfig(
        token_dim=32, tokenizer_hidden=[64], ffn_dim=64, num_layers=2, head_hidden=[128, 128], max_team_size=8
    )
    return MoverShaping().apply(cfg)


PRESETS: dict[str, typing.Callable[[], TrainConfig]] = {
    "stage1": preset_stage1,
    "stage2": preset_stage2,
    "finetune": preset_finetune,
    "coohoi_star_2": preset_coohoi_star_2,
    "coohoi_star_4": preset_coohoi_star_4,
    "coohoi_star_8": preset_coohoi_star_8,
    "smoke": preset_smoke,
    "mover_formation": preset_mover_formation,
}


def preset_summary(name: str) -> str:
    """One line about a preset (`teamhoi config list`): its sizes, read from the config it
    builds, and the first line of its function's docstring."""
    cfg = PRESETS[name]()
    e = cfg.envs
    sizes = e.team_sizes
    teams = (
        f"n={sizes[0]}"
        if len(sizes) == 1
        else f"n={sizes[0]}..{sizes[-1]}"
        if sizes == list(range(sizes[0], sizes[-1] + 1))
        else "n=" + ",".join(map(str, sizes))
    )
    per_group = f"{e.agents_per_group} agents" if e.agents_per_group else f"{e.envs_per_group} envs"
    doc = (PRESETS[name].__doc__ or "").strip().splitlines()
    return (
        f"{e.body}, {teams}, {len(e.tables)} table(s), {per_group}/group, {cfg.iterations} it, "
        f"AMP {'on' if cfg.amp.enabled else 'off'} -- {doc[0] if doc else ''}"
    )


# ------------------------------------------------------------- the curriculum on movers (issue 35)

# Team sizes and episode lengths of spec 9's three stages, the humanoid presets' (above).
MOVER_STAGES: dict[str, tuple[list[int], int]] = {
    "stage1": ([1, 2, 3, 4], 400),
    "stage2": ([2, 3, 4], 600),
    "finetune": ([2, 3, 4, 5, 6, 7, 8], 600),
}


# The mover body as the carry needs it (issue 35, docs/results/mover_carry.md "body options"):
# - hand servo gain 2: at 1 a hand pushes up with at most 320 N (kp x the 0.08 m target lead),
#   so a pair (601 N net) cannot lift the square table (631 N); at 2 each mover lifts 480 N net
#   (`teamhoi bench mover-script --hand-gains 1,2`);
# - grip point level with the perimeter points (teamhoi.sim.mover GRIP_HEIGHT_LEVEL): with the
#   sphere's centre, a hand pressing on the underside is in spec 5's contact only within
#   +-2.6 cm, and the first full run reached r_hand 0.6 but r_contact and r_lift about 0.1.
# - hands 0.25 m forward (teamhoi.sim.mover set_hand_forward): a mover walked into the table
#   rests with its disc on the edge (d_np 0.22), its hands at 0.30 m then 0.08 m inside the
#   points: e 0.085, r_contact 0 with no slope and r_hand's proximity ~0.65 (the first run's
#   r_hand 0.57). At 0.25 they rest 0.03 m inside a box table's points (r_contact ~0.5, contact
#   one step back) and on a round table's (its rim curves 0.03 m away over the hands' 0.25 m);
#   0.22 would put them on a box's points but outside the round rim (the scripted team lifts
#   no round table at 0.22, every one at 0.25: docs/results/README.md).
MOVER_CARRY_HAND_GAIN = 2.0
MOVER_CARRY_HAND_FORWARD = 0.25
MOVER_CARRY_GRIP_HEIGHT = 0.03

# Each stage's exploration std (network.log_std; spec 7 fixes it, the humanoid's -2.9 in every
# stage, and `--init-from` gives each stage its own, teamhoi.train.init_from). mover_formation's
# -1.0 (std 0.37 on each action in [-1, 1]) jitters a hand by several cm, against spec 5's 4 cm
# contact: a scripted team that knows the task (`teamhoi bench mover-script --carry-body
# --hand-gains 2 --action-noise ...`, docs/results/README.md "exploration noise against the
# contact tolerance") never has every hand in contact at 0.37, and no 8-team reaches its stands
# at 0.2; at 0.1 it lifts and carries (transport window) every table at n = 2..8. Stage 1
# (walking, formation, first contact; 1..4 agents) at 0.2, where n <= 4 still lift; the stages
# that carry (r_transport and r_align are gated on every hand in contact) at 0.1.
MOVER_STAGE_LOG_STD: dict[str, float] = {"stage1": -1.6, "stage2": -2.3, "finetune": -2.3}

# Each stage's goal distances (shaping.goal_distance_range; spec 3 draws 3..10 m in every
# stage). r_transport = exp(-0.15 d^2) pays 0.26 at 3 m, 0.024 at 5 m, 6e-4 at 7 m: run 4 of
# `bench mover-carry` (docs/results/README.md) learned to lift at every size but a team holding
# the table was paid almost nothing for moving it toward a goal beyond ~4 m, and its final
# distances were the spawn draw's. So stage 2, the first that pays the carry, draws goals where
# the term has a slope from the start (0.5..3 m: 0.96..0.26, and the put-down phase within
# reach), and fine-tune the whole range below spec 3's upper end, where the short carries stay
# in the mix while the far ones are learned from them (the return of a carry that ends near the
# goal is the critic's from the start). Stage 1 pays no carry: spec 3.
MOVER_STAGE_GOAL_DISTANCE: dict[str, list[float] | None] = {
    "stage1": None,
    "stage2": [0.5, 3.0],
    "finetune": [0.5, GOAL_DISTANCE_RANGE[1]],
}


def _mover_stage(stage: str) -> TrainConfig:
    """Spec 9's `stage` on mover bodies: the mover_formation preset's learner and network,
    the stage's recipe for everything the task is made of.

    - what is learned is the humanoid stage's: its team sizes, episode length, stage (goal
      multiplier of spec 9) and spec 5's weights of that stage (`envs.reward_weights` empty: the
      stage's own; mover_formation's doubled r_form and switched-off hand / contact / lift terms
      were for a benchmark that scores the formation only); AMP off and no style reward (the
      mover has no motion prior: spec 6 needs a humanoid);
    - the tables and their termination are the humanoid stages' (spec 2 / 3): the three default
      tables, fall grace and the table-height test at the recipe's values, not
      mover_formation's benchmark settings (grace 2 on the table height too);
    - the learner, network and exploration are mover_formation's (teamhoi.config
      preset_mover_formation gives each one's reason and docs/results/README.md its
      measurement): they are about the body (4 action dims, velocity commands, a CPU
      budget), not about the task, with two exceptions:
      * no best-snapshot selection (`select_best_window` 0): teamhoi.train.selection scores
        the formation only, and a carrying policy is not judged by its formation;
      * `envs.team_size_share` None (every team size the same agents per group) and the
        correlated pair noise kept for pairs: the shares were tuned for sizes 2..6 and are not
        defined for this stage's sizes; nothing about them is measured on the carry yet;
    - masked teammate padding (mover_formation's) and `network.max_team_size` 16 in every
      stage: the evaluation runs 12 and 16 movers zero-shot (spec 12, Table 4's large tables),
      and a masked network pads nothing, so the bound costs nothing; the parameters do not
      depend on it, so every stage starts from the previous one's weights (`train.init_from`),
      as the humanoid curriculum does;
    - the mover body as the carry needs it (MOVER_CARRY_HAND_GAIN, _HAND_FORWARD,
      _GRIP_HEIGHT): hands strong enough for a pair to lift a table, on the perimeter points
      where a mover walked into the table rests, with a grip point where spec 5's contact can be
      held;
    - exploration narrowed stage by stage (MOVER_STAGE_LOG_STD, not mover_formation's -1.0):
      noise that a team which knows the task can still hold contact under;
    - goals nearer in the stages that pay the carry (MOVER_STAGE_GOAL_DISTANCE): a curriculum
      over spec 3's goal distances, so that r_transport has a slope where the team holds the
      table; the evaluation draws spec 3's;
    - iterations: a placeholder (the budget is the run's: `teamhoi bench mover-carry` sets each
      stage's from its share of an agent-step budget, `--iterations-per-stage` for
      `teamhoi train --curriculum mover`).
    """
    team_sizes, episode_length = MOVER_STAGES[stage]
    cfg = preset_mover_formation()
    cfg.preset = f"mover_{stage}"
    cfg.output_dir = f"runs/mover_{stage}"
    cfg.iterations = 200
    cfg.shaping.select_best_window = 0
    cfg.envs.stage = stage
    cfg.envs.team_sizes = list(team_sizes)
    cfg.envs.episode_length = episode_length
    cfg.envs.team_size_share = None
    cfg.envs.reward_weights = {}  # empty mapping: every term at the stage's weight (spec 5)
    cfg.envs.eval_team_sizes = []
    cfg.network.max_team_size = 16
    cfg.envs.fall_grace_steps = 1  # spec 3, the humanoid stages' (EnvGroupsConfig's default)
    cfg.shaping.grace_table_height = False
    cfg.envs.mover_hand_gain = MOVER_CARRY_HAND_GAIN
    cfg.envs.mover_hand_forward = MOVER_CARRY_HAND_FORWARD
    cfg.envs.mover_grip_height = MOVER_CARRY_GRIP_HEIGHT
    cfg.network.log_std = MOVER_STAGE_LOG_STD[stage]
    cfg.shaping.goal_distance_range = copy.deepcopy(MOVER_STAGE_GOAL_DISTANCE[stage])
    return cfg


def preset_mover_stage1() -> TrainConfig:
    """Spec 9 stage 1 on movers: 1..4 agents, 400 steps, stage-1 rewards (no style reward)."""
    return _mover_stage("stage1")


def preset_mover_stage2() -> TrainConfig:
    """Spec 9 stage 1+2 on movers: 2..4 agents, 600 steps, all ten task rewards."""
    return _mover_stage("stage2")


def preset_mover_finetune() -> TrainConfig:
    """Spec 9 fine-tune on movers: 2..8 agents, 600 steps: the one policy for 2..8 movers."""
    return _mover_stage("finetune")


PRESETS.update(
    {"mover_stage1": preset_mover_stage1, "mover_stage2": preset_mover_stage2, "mover_finetune": preset_mover_finetune}
)

# The team sizes of spec 11's CooHOI* models (one model each, Table 1).
COOHOI_TEAM_SIZES = (2, 4, 8)


def mover_coohoi_preset(n: int, stage: str) -> str:
    """Name of CooHOI*-n's preset of mover curriculum stage `stage` (e.g. mover_coohoi_star_4_stage2)."""
    return f"mover_coohoi_star_{n}_{stage}"


def _mover_coohoi_stage(n: int, stage: str) -> TrainConfig:
    """Spec 11's CooHOI*-n baseline on movers, stage `stage` of the mover curriculum: the same
    learner, network sizes, rewards of the stage and tables as TeamHOI's mover stage (so that
    Table 1's comparison differs in the method only), with spec 11's changes:

    - the CooHOI* network (self-attention only, no teammate tokens) and task (fixed contact
      points assigned one-to-one, the approach-angle reward instead of the formation and
      walking-position terms);
    - stage 1 trains a single agent with frictionless table legs and half the table mass;
      stage 2 and fine-tune train team size n only (one model per team size).
    """
    cfg = _mover_stage(stage)
    cfg.preset = mover_coohoi_preset(n, stage)
    cfg.output_dir = f"runs/{cfg.preset}"
    cfg.network.architecture = "coohoi_star"
    cfg.envs.task_variant = "coohoi_star"
    if stage == "stage1":
        cfg.envs.team_sizes = [1]
        cfg.envs.table_leg_friction = 0.0
        cfg.envs.table_mass_scale = 0.5
    else:
        cfg.envs.team_sizes = [n]
    return cfg


def _coohoi_preset_function(n: int, stage: str) -> typing.Callable[[], TrainConfig]:
    def preset() -> TrainConfig:
        return _mover_coohoi_stage(n, stage)

    what = "a single agent, frictionless legs, half table mass" if stage == "stage1" else f"{n} agents"
    preset.__doc__ = f"Spec 11 CooHOI*-{n} on movers, mover curriculum {stage}: {what}."
    return preset


PRESETS.update(
    {
        mover_coohoi_preset(n, stage): _coohoi_preset_function(n, stage)
        for n in COOHOI_TEAM_SIZES
        for stage in MOVER_STAGES
    }
)


# --------------------------------------------------------------------------- loading


def load_config(preset: str, yaml_path: str | Path | None = None, overrides: list[str] | None = None) -> TrainConfig:
    """Build a preset, apply a YAML file then KEY=VALUE overrides, validate once."""
    check_preset(preset)
    return apply_overrides(PRESETS[preset](), yaml_path, overrides)


def check_preset(name: str, flag: str = "--preset") -> None:
    """A ConfigError naming the flag, the closest presets and all of them, unless `name` is one."""
    if name not in PRESETS:
        raise ConfigError(
            f"{flag}: unknown preset {name!r}{did_you_mean(name, PRESETS) or ';'} allowed values: "
            + ", ".join(PRESETS)
            + " (`teamhoi config list` describes them)"
        )


def apply_overrides(
    cfg: TrainConfig, yaml_path: str | Path | None = None, overrides: list[str] | None = None
) -> TrainConfig:
    """Apply a YAML file then KEY=VALUE overrides to `cfg` in place; validate once.

    Sizing a preset by groups (`envs.envs_per_group` or `envs.agents_per_group` given here)
    replaces its `envs.total_envs` unless that is given too: a per-group size would
    otherwise be ignored in silence (the paper presets lay out 1024 environments in all)."""
    given: set[str] = set()
    if yaml_path is not None:
        data = read_yaml_file(yaml_path, "--config")
        _apply_mapping(cfg, data, str(yaml_path))
        envs = data.get("envs") if isinstance(data, dict) else None
        given |= {f"envs.{k}" for k in envs} if isinstance(envs, dict) else set()
    for text in overrides or []:
        apply_override(cfg, text)
        given.add(text.split("=", 1)[0].strip())
    if (
        ("envs.envs_per_group" in given or "envs.agents_per_group" in given)
        and "envs.total_envs" not in given
        and cfg.envs.total_envs is not None
    ):
        log.info(
            "envs.total_envs=%d of the preset replaced by the per-group size given (envs.total_envs=null)",
            cfg.envs.total_envs,
        )
        cfg.envs.total_envs = None
    return cfg.validate()


def read_yaml_file(path: str | Path, what: str) -> Any:
    """The YAML document of a file the user named (`what`: the flag), or one ConfigError line:
    the file is missing or not a file, or the parser's problem and its line and column."""

    p = Path(path)
    if not p.is_file():
        raise ConfigError(
            f"{what} {str(path)!r}: "
            + (
                "is a folder; expected a YAML file"
                if p.is_dir()
                else "no such file; expected a YAML file of config overrides"
            )
        )
    try:
        with open(p) as fh:
            return yaml.safe_load(fh) or {}
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark is not None else "?"
        raise ConfigError(f"{what} {str(path)!r}: not valid YAML at {where}: {e.problem}") from e
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise ConfigError(f"{what} {str(path)!r}: not valid YAML ({' '.join(str(e).split())})") from e


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The config of `teamhoi train`: preset + --config YAML + --set overrides + dedicated flags.

    Dedicated flags (--seed, --device, --iterations, --output, --num-actors,
    --advantage-norm, --init-from) are applied last, as overrides, so they win over the YAML file.
    """
    return load_config(getattr(args, "preset", "smoke") or "smoke", getattr(args, "config", None), args_overrides(args))


def args_overrides(args: argparse.Namespace) -> list[str]:
    """`--set` overrides followed by the dedicated flags' (see `config_from_args`)."""
    overrides = list(getattr(args, "overrides", None) or [])
    flag_map = {
        "seed": "train.seed",
        "device": "train.device",
        "iterations": "train.iterations",
        "output": "train.output_dir",
        "num_actors": "train.num_actors",
        "advantage_norm": "train.advantage_norm",
        "init_from": "train.init_from",
        "learner_replicas": "learner.replicas",
    }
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
        if not is_key(f):
            continue
        tp = field_type(cfg_cls, f.name)
        lines.append(
            f"{prefix}{f.name} ({getattr(tp, '__name__', str(tp))}; {describe_limits(f.metadata)}): "
            f"{f.metadata.get('help', '')}"
        )
    return lines


def clone(cfg: TrainConfig) -> TrainConfig:
    return copy.deepcopy(cfg)
