"""The environment's settings, declared once (spec 3, 9, 11): `EnvSettings` holds what every
environment of a run shares; `EnvConfig` is one `CarryEnv` (teamhoi.task.env: one team size,
one table, E environments), `EnvGroupsConfig` the run config's `envs` section (teamhoi.config:
one CarryEnv per (team size, table) group). Both extend `EnvSettings`, so a setting such as
`fall_grace_steps` has one declaration, one help text and one set of limits, and
`EnvGroupsConfig.env_config` hands it to each group's environment unchanged.

Free of MuJoCo and torch, so that building and validating a run config stays light.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

from teamhoi.constants import BODY_KINDS, EPISODE_LENGTH, GOAL_DISTANCE_RANGE, MAX_TEAM_SIZE, REWARD_TERMS, STAGES
from teamhoi.schema import ConfigError, validate_fields
from teamhoi.schema import config_field as _f
from teamhoi.sim.tables import DEFAULT_TABLES, is_table_path, list_tables

# Task rewards: TeamHOI (spec 5) or the CooHOI* baseline (spec 11: fixed designated contact
# points, approach-angle reward instead of the formation and walking-position terms).
TASK_VARIANTS = ("teamhoi", "coohoi_star")
# How an environment gets its team size: kept for the run, or redrawn at each reset (spec 3).
TEAM_SIZE_DRAWS = ("fixed", "per_reset")
MIN_EPISODE_LENGTH = 3  # an episode outlasts the longest fall grace of spec 3 (two steps)


@dataclass(kw_only=True)
class EnvSettings:
    """What every environment of a run shares."""

    body: str = _f(
        "humanoid",
        choices=BODY_KINDS,
        help="agent body: 'humanoid' (spec 1, AMP style reward) or 'mover' (fast "
        "point-mass test body without AMP: style reward 0)",
    )
    stage: str = _f(
        "stage1",
        choices=STAGES,
        help="curriculum stage (spec 9): selects reward weights, goal multiplier "
        "and default episode length in the environment",
    )
    episode_length: int | None = _f(
        None,
        min=MIN_EPISODE_LENGTH,
        max=100000,
        help="control steps per episode; null = the stage's default (spec 3: 400 in stage 1, 600 otherwise)",
    )
    task_variant: str = _f(
        "teamhoi",
        choices=TASK_VARIANTS,
        help="task rewards/observations: 'teamhoi' (spec 5) or 'coohoi_star' (spec 11: fixed "
        "contact point per agent, approach-angle reward instead of formation and walking "
        "position)",
    )
    table_leg_friction: float | None = _f(
        None,
        min=0.0,
        max=10.0,
        help="friction of the table legs; null = spec 1 (1.0); 0 = frictionless (CooHOI* stage 1, spec 11)",
    )
    mover_hand_gain: float = _f(
        1.0,
        min=0.25,
        max=8.0,
        help="body 'mover' only: scale of its hand slide servo's stiffness and damping together (kp 4000 N/m, "
        "kv 400 N s/m at 1: same speed and time constant at any scale). The servo's target leads the hand by at "
        "most 0.08 m, so at 1 a hand pushes up with at most 4000 x 0.08 = 320 N, not its 500 N force limit: two "
        "movers (2 x 300 N net) cannot lift a 64 kg square table (631 N). 2 reaches the limit (480 N net per "
        "mover; `teamhoi bench mover-script`, docs/results/README.md)",
    )
    mover_hand_forward: float = _f(
        0.30,
        min=0.20,
        max=0.30,
        help="body 'mover' only: distance (m) of its hands in front of its root axis (0.30 as built, "
        "teamhoi.sim.mover HAND_FORWARD). A mover walked into a table rests with its disc on the edge (d_np 0.22), "
        "its hands 0.30 forward then 0.08 m inside the perimeter points, out of spec 5's contact; 0.25 puts them "
        "0.03 m inside a box table's points and on a round table's (teamhoi.sim.mover set_hand_forward)",
    )
    mover_grip_height: float = _f(
        0.0,
        min=0.0,
        max=0.04,
        help="body 'mover' only: height (m) above each hand sphere's centre of the point reported as the hand's "
        "position (observations, spec 5's e_k, spec 10's metrics); the sphere and its contacts stay. 0 = the "
        "centre. 0.03 puts a hand pressing on the top's underside level with the perimeter points (0.01 m below "
        "it, spec 2), so spec 5's contact (e_k < 0.04) leaves it +-4 cm instead of +-2.6 cm "
        "(teamhoi.sim.mover GRIP_HEIGHT_LEVEL, docs/results/mover_carry.md)",
    )
    table_mass_scale: float = _f(
        1.0, min=0.01, max=100.0, help="scale of every table mass (CooHOI* stage 1 uses 0.5, spec 11)"
    )
    fall_grace_steps: int = _f(
        1,
        min=0,
        max=100,
        help="steps at the start of an episode in which a fall does not end it: 1 = the "
        "reference (falls count from the second step, `progress_buf > 1` in its "
        "humanoid_multi_amp_teamhoi_task.py); 2 = spec 3's older text (from the third)",
    )
    reward_weights: dict[str, float] = _f(
        factory=dict,
        keys=REWARD_TERMS,
        item_min=0.0,
        item_max=100.0,
        help="task-reward weights by term name (spec 5), each replacing the "
        "stage's weight of that term (spec 9), e.g. {form: 1.2, lift: 0} or "
        "--set envs.reward_weights.form=1.2 (that term only; a whole "
        "mapping given replaces the preset's); terms not named keep the "
        "stage's weight; a zero weight's term is not computed; {} = the "
        "stage's weights",
    )

    @property
    def resolved_episode_length(self) -> int:
        return int(self.episode_length) if self.episode_length is not None else EPISODE_LENGTH[self.stage]


def shared_settings(settings: EnvSettings) -> dict:
    """The `EnvSettings` fields of any of its extensions, by name."""
    return {f.name: getattr(settings, f.name) for f in fields(EnvSettings)}


@dataclass(frozen=True)
class BodyOptions:
    """The settings of EnvSettings that change the body's physics or what it reports. A policy
    acts on the body it was trained with, so evaluation, play and video take these from its
    checkpoint (or policy.json), never from their defaults."""

    mover_hand_gain: float = 1.0
    mover_hand_forward: float = 0.30
    mover_grip_height: float = 0.0

    @classmethod
    def from_envs(cls, envs: Mapping[str, Any]) -> BodyOptions:
        """From a run config's `envs` section (or policy.json's `body_options`); absent keys
        (checkpoints from before an option existed) at their defaults."""
        return cls(**{f.name: float(envs.get(f.name, f.default)) for f in fields(cls)})

    def as_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}

    def describe(self) -> str:
        """The options that differ from the defaults, e.g. 'mover_hand_gain 2' ('' when none)."""
        return ", ".join(
            f"{f.name} {getattr(self, f.name):g}" for f in fields(self) if getattr(self, f.name) != f.default
        )


@dataclass(kw_only=True)
class EnvConfig(EnvSettings):
    """One CarryEnv: one team size, one table, E environments."""

    team_size: int = _f(min=1, max=MAX_TEAM_SIZE, help="agents per environment")
    table: str = _f(help="table name (assets/tables/<name>.yaml)")
    num_envs: int = _f(min=1, max=1 << 20, help="environments E stepped together")
    seed: int = _f(0, min=0, help="seed of the reset draws (spawn angles, headings, goals)")
    auto_reset: bool = _f(
        True,
        help="reset finished environments inside step(); false: their observations are "
        "the episode's final ones and the caller resets (the RLlib wrapper, which "
        "needs the terminal observation)",
    )
    amp_frame_clip: float | None = _f(
        None, min=1e-6, help="agent AMP frames clamped to [-c, c] (spec 6 / the reference: 10); null = not clamped"
    )
    # Not in the method, so not a key of the run config's `envs` section: a run sets it from
    # `shaping.grace_table_height`; the evaluation environments, which end no episode early,
    # set it with fall_grace_steps = NO_TERMINATION_STEPS.
    grace_table_height: bool = _f(
        False,
        help="apply fall_grace_steps to the table-height test too (table centre below "
        "0.70 m / above 1.30 m); false = the reference, which tests the table from "
        "the first step",
    )
    # Not in the method either: a run sets it from `shaping.goal_distance_range`; the
    # evaluation environments keep spec 3's draw.
    goal_distance_range: list[float] | None = _f(
        None,
        item_min=0.0,
        item_max=GOAL_DISTANCE_RANGE[1],
        help="[low, high] m of the uniform draw of the goal's distance from the table; null = spec 3's 3..10 m",
    )

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        validate_fields(self, "EnvConfig.")
        check_goal_distance_range(self.goal_distance_range, "EnvConfig.goal_distance_range")
        tables = list_tables()
        if not is_table_path(self.table) and self.table not in tables:  # a table file: loaded by the env
            raise ConfigError(
                f"EnvConfig.table: {self.table!r} is not allowed; allowed values "
                "(assets/tables/*.yaml): " + ", ".join(tables)
            )


def check_goal_distance_range(value: list[float] | None, name: str) -> None:
    """A goal-distance draw is null or [low, high] with low <= high (each item's bounds are
    its field's)."""
    if value is not None and (len(value) != 2 or value[0] > value[1]):
        raise ConfigError(
            f"{name}: {list(value)} is not allowed; allowed: null (spec 3's {GOAL_DISTANCE_RANGE[0]:g}.."
            f"{GOAL_DISTANCE_RANGE[1]:g} m) or [low, high] with 0 <= low <= high <= {GOAL_DISTANCE_RANGE[1]:g}"
        )


def _even_split(total: int, parts: int) -> list[int]:
    """`total` as `parts` integers differing by at most 1, the larger first."""
    base, extra = divmod(total, parts)
    return [base + (1 if i < extra else 0) for i in range(parts)]


def _weighted_split(total: int, weights: list[float]) -> list[int]:
    """`total` in proportion to `weights` (largest remainder; ties to the earlier entry);
    equal weights give `_even_split`."""
    exact = [total * w / sum(weights) for w in weights]
    out = [int(x) for x in exact]
    by_remainder = sorted(range(len(weights)), key=lambda i: (-(exact[i] - out[i]), i))
    for i in by_remainder[: total - sum(out)]:
        out[i] += 1
    return out


@dataclass(kw_only=True)
class EnvGroupsConfig(EnvSettings):
    """The environment groups: one CarryEnv per (team size, table) pair (spec 3)."""

    team_sizes: list[int] = _f(
        factory=lambda: [1, 2, 3, 4],
        item_min=1,
        item_max=MAX_TEAM_SIZE,
        nonempty=True,
        help="team sizes trained; one env group per (team size, table). The "
        "reference samples n per reset (spec 3): see team_size_draw",
    )
    tables: list[str] = _f(
        factory=lambda: list(DEFAULT_TABLES),
        nonempty=True,
        help="tables: names under assets/tables (square, ...) or paths of table YAML files "
        "(teamhoi.sim.tables), one group per table and team size",
    )
    envs_per_group: int = _f(
        64,
        min=1,
        max=65536,
        help="parallel environments in each (team size, table) group (unused when "
        "agents_per_group or total_envs is set)",
    )
    agents_per_group: int | None = _f(
        None,
        min=1,
        max=1 << 20,
        help="balance the team sizes: when set, a group of team size n gets "
        "ceil(agents_per_group / n) environments (about the same number of "
        "agent samples per team size) instead of envs_per_group; null = "
        "envs_per_group environments in every group",
    )
    total_envs: int | None = _f(
        None,
        min=1,
        max=1 << 20,
        help="environments of one iteration in all, split as evenly as possible over the team "
        "sizes, then each size's over the tables (`group_envs`; where they do not "
        "divide, the first sizes / tables get one more); the reference trains 1024 "
        "(its README's --num_envs); null = envs_per_group (or agents_per_group) per group. A "
        "per-group size given with --set or a YAML file replaces a preset's total_envs "
        "unless total_envs is given too",
    )
    team_size_share: list[float] | None = _f(
        None,
        item_min=0.1,
        item_max=10.0,
        help="one factor per entry of team_sizes (same order): with "
        "agents_per_group it scales that team size's agents, e.g. [2, 1, 1] "
        "gives the first size twice the samples; with total_envs the "
        "environments are split over the sizes in these proportions (e.g. "
        "their mean episode lengths: the share the reference's uniform "
        "draw at each reset gives a size in the long run, which "
        "team_size_draw='per_reset' follows instead); null = all 1",
    )
    team_size_draw: str = _f(
        "fixed",
        choices=TEAM_SIZE_DRAWS,
        help="how environments get their team size: 'fixed' = every environment stays in "
        "its (team size, table) group, so each size keeps the share `group_envs` gives "
        "it; 'per_reset' = the reference's rule (spec 3): an environment that resets "
        "draws its next team size uniformly from team_sizes and moves to that size's "
        "group at the end of the iteration (teamhoi.rl.team_size_draw), so a size's "
        "share of environments grows with its episode length. per_reset runs with "
        "--single-process or --pipelined (the services' groups have static shapes)",
    )
    stagger_episodes: bool = _f(
        True,
        help="start each environment's FIRST episode at a random step of its length, "
        "so resets spread over time (IsaacGym practice); otherwise every "
        "environment resets together and each iteration's batch holds one "
        "phase of the episode (e.g. only the approach)",
    )
    eval_team_sizes: list[int] = _f(
        factory=list,
        item_min=1,
        item_max=MAX_TEAM_SIZE,
        help="extra team sizes evaluated zero-shot (not trained), e.g. [8]",
    )

    def group_envs(self) -> list[tuple[int, str, int]]:
        """(team size, table, environments) of every group, team size major: the one place
        the environments of a run are laid out (the sampler's groups, the schedule of
        `teamhoi config show --schedule`, the services' size limits)."""
        if self.total_envs is None:
            return [(n, t, self._envs_per_size(n)) for n in self.team_sizes for t in self.tables]
        out = []
        shares = [1.0] * len(self.team_sizes) if self.team_size_share is None else self.team_size_share
        for n, per_size in zip(self.team_sizes, _weighted_split(int(self.total_envs), shares)):
            out += [(n, t, e) for t, e in zip(self.tables, _even_split(per_size, len(self.tables)))]
        return out

    def agents_per_row(self) -> float:
        """Mean agents per environment row of one iteration (`group_envs`): every row of a
        group of n agents holds n (the reference's rows hold its padded slots, of which the
        real ones average this); sizes the AMP replay in windows."""
        groups = self.group_envs()
        return sum(n * e for n, _, e in groups) / sum(e for _, _, e in groups)

    def envs_for_team_size(self, team_size: int) -> int:
        """The most environments of any group of this team size (`group_envs`; a size that
        is not trained: `envs_per_group` / `agents_per_group`'s)."""
        counts = [e for n, _, e in self.group_envs() if n == team_size]
        return max(counts) if counts else self._envs_per_size(team_size)

    def _envs_per_size(self, team_size: int) -> int:
        """Environments of a group of this team size without `total_envs` (see `agents_per_group`)."""
        if self.agents_per_group is None:
            return self.envs_per_group
        agents = self.agents_per_group
        if self.team_size_share is not None and team_size in self.team_sizes:
            agents = int(round(agents * self.team_size_share[self.team_sizes.index(team_size)]))
        return max(1, -(-agents // team_size))

    def env_config(
        self,
        team_size: int,
        table: str,
        num_envs: int,
        seed: int,
        episode_length: int | None = None,
        amp_frame_clip: float | None = None,
        grace_table_height: bool = False,
        goal_distance_range: list[float] | None = None,
    ) -> EnvConfig:
        """The EnvConfig of one group: these settings, for `team_size` agents at `table`."""
        shared = shared_settings(self)
        if episode_length is not None:
            shared["episode_length"] = episode_length
        return EnvConfig(
            **shared,
            team_size=team_size,
            table=table,
            num_envs=num_envs,
            seed=seed,
            amp_frame_clip=amp_frame_clip,
            grace_table_height=grace_table_height,
            goal_distance_range=goal_distance_range,
        )
