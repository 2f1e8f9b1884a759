"""What the services accept from the network: caps, value bounds and the message limit
(docs/reliability.md "Bounded memory on every input", "Poisoning guard").

A service reachable by many actors must keep its memory bounded whatever arrives, and must
not let a well-formed but absurd chunk reach the learner:

- `InputLimits`: caps on registered actors, env groups per actor, id lengths, buffered rounds
  and rollout-metric maps (RESOURCE_EXHAUSTED / INVALID_ARGUMENT beyond them);
- `value_bounds(cfg)`: the range every float column of `teamhoi.rl.columns` may take, derived
  from the configuration (spec 5 reward weights, spec 6 style reward cap, spec 7 log-std;
  observations per element from the body and the task, teamhoi.task.observation_bounds);
- `message_limit(cfg, ...)`: the gRPC receive limit, twice the largest message this
  configuration can produce (instead of a fixed 256 MiB).
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, fields, replace

import numpy as np

from services.wire.codec import ChunkSpec
from teamhoi.config import envs_for_team_size
from teamhoi.constants import body_kind
from teamhoi.rl.columns import FIXED_SIZES
from teamhoi.task.observation_bounds import observation_bounds
from teamhoi.task.rewards import RewardWeights

MiB = 1 << 20
STYLE_PROB_FLOOR = 1e-4  # spec 6: r_style = -log(max(1 - D, 1e-4)) x scale


@dataclass(frozen=True)
class InputLimits:
    """Caps per service (each read from $TEAMHOI_<NAME upper-cased> when set, `from_env`)."""

    max_actors: int = 256  # actors registered at once; a new one beyond: RESOURCE_EXHAUSTED
    max_groups_per_actor: int = 64  # env groups in one Register
    max_id_chars: int = 128  # actor id / env group / table name length
    # Rounds the discriminator buffers ahead of the one it assembles (it may lag the learner);
    # the learner accepts no future round at all. Per (actor, group) at most
    # max_policy_lag + 1 (+ max_future_rounds for the discriminator) chunks are buffered.
    max_future_rounds: int = 8
    max_rollout_metrics: int = 256  # entries of TrajectoryChunk.rollout_metrics
    # Bound of the sampled actions (a network's mean + noise: no physical figure bounds it).
    # Observations have per-element bounds from the body and the task instead
    # (teamhoi.task.observation_bounds).
    max_abs_action: float = 1.0e4
    message_floor_bytes: int = 4 * MiB  # the derived message limit is never below this

    ENV_PREFIX = "TEAMHOI_"

    def validate(self) -> InputLimits:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 1):
                raise ValueError(f"InputLimits.{f.name} must be a finite number >= 1, got {v!r}")
        return self

    @classmethod
    def from_env(cls, environ=os.environ, actors: int | None = None) -> InputLimits:
        """The caps of $TEAMHOI_<NAME>; `actors` (the run's actor count, when known): without
        $TEAMHOI_MAX_ACTORS the actor cap is sized from it (twice the count, at least the
        default), so a run of thousands of actors is not walled at 256 in any layout
        (issue 36) while a registration flood stays bounded."""
        changes = {}
        if actors is not None and int(actors) > 0:
            changes["max_actors"] = max(cls.max_actors, 2 * int(actors))
        for f in fields(cls):
            var = cls.ENV_PREFIX + f.name.upper()
            if var in environ:
                raw = environ[var]
                try:
                    changes[f.name] = float(raw) if f.type in (float, "float") else int(raw)
                except ValueError:
                    raise ValueError(f"${var}: {raw!r} is not a number") from None
        return replace(cls(), **changes).validate()


# ---------------------------------------------------------------------------------- value bounds


def _task_reward_weight_sum(cfg) -> float:
    """Largest possible raw task reward: every spec 5 term lies in [0, 1] (kernels, products
    of kernels, clipped ratios), so r_task <= sum of the weights in force."""
    return RewardWeights.for_config(cfg.envs.stage, cfg.envs.reward_weights).total


def value_bounds(
    cfg, log_std: float, action_dim: int, limits: InputLimits, proprio_dim: int | None = None
) -> dict[str, tuple]:
    """(low, high) per bound symbol of `teamhoi.rl.columns.BOUND_HELP` for this configuration;
    observation symbols hold per-element arrays over the last axis (`observation_bounds`).

    Reward bounds have a margin of 2x + 1 (the coohoi variant and the locking rules reorder
    terms but never exceed the weight sum); what they exist to stop is values orders of
    magnitude outside, which poison GAE and the advantage statistics (spec 8)."""
    ppo = cfg.ppo
    task = 2.0 * _task_reward_weight_sum(cfg) + 1.0
    style = -math.log(STYLE_PROB_FLOOR) * float(cfg.amp.style_reward_scale) * 1.01 + 1e-3
    per_step = ppo.task_reward_weight * task + ppo.style_reward_weight * style
    value = per_step / max(1.0 - float(ppo.gamma), 1e-3) + 1.0
    reward = per_step + float(ppo.gamma) * value
    # Gaussian log-density of A dimensions with the fixed log-std (spec 7): at most the peak
    # -A (log_std + log(2 pi)/2); below, -A/2 z^2 with |z| <= 10 (a 10-sigma sample in every
    # dimension is already impossible).
    peak = -action_dim * (float(log_std) + 0.5 * math.log(2 * math.pi))
    floor = peak - 0.5 * action_dim * 100.0
    act = float(limits.max_abs_action)
    ob = observation_bounds(cfg, proprio_dim if proprio_dim is not None else _body_proprio_dim(cfg))

    def sym(b):
        b = np.asarray(b, dtype=np.float64)
        return (-b, b)

    return {
        "obs_proprio": sym(ob.proprio),
        "obs_object": sym(ob.object),
        "obs_goal": sym(ob.goal),
        "obs_teammates": sym(ob.teammates),
        "amp_frame": sym(ob.amp_frame),
        "table_pose": sym(ob.table_pose),
        "agent_roots": sym(ob.agent_roots),
        "hand_vectors": (-ob.hand_vectors, ob.hand_vectors),
        "action": (-act, act),
        "log_prob": (floor, peak + 1e-3),
        "task_reward": (-task, task),
        "style_reward": (0.0 - 1e-3, style),
        "reward": (-reward, reward),
        "value": (-value, value),
        "distance": (0.0, ob.distance),
    }


def _body_proprio_dim(cfg) -> int:
    return body_kind(cfg.envs.body).proprio_dim


# ------------------------------------------------------------------------------- message limit


def largest_messages(cfg, proprio_dim: int, action_dim: int) -> tuple[int, int]:
    """Upper bounds (bytes) of one TrajectoryChunk and one AmpWindowBatch of this config."""
    T = int(cfg.ppo.horizon)
    chunk, amp = 0, 0
    for n in cfg.envs.team_sizes:
        E = envs_for_team_size(cfg.envs, n)
        per_agent = proprio_dim + FIXED_SIZES["O"] + FIXED_SIZES["G"] + FIXED_SIZES["M"] * (n - 1) + action_dim + 6
        # + 1 byte of dones per env-step, + E n bootstrap values, + ids and tags (<= 64 KiB)
        chunk = max(chunk, 4 * T * E * n * per_agent + T * E + 4 * E * n + 64 * 1024)
        # AMP frames (teamhoi.rl.wire): T newest frames, 4 history frames, at most one reset
        # frame per env-step, each 125 AMP + 1 d_np floats; + 1 byte of dones per env-step
        per_frame = 4 * n * (FIXED_SIZES["W"] + FIXED_SIZES["F"]) // FIXED_SIZES["F"]
        amp = max(amp, per_frame * E * (T + (FIXED_SIZES["F"] - 1) + (T - 1)) + T * E + 64 * 1024)
    return chunk, amp


def message_limit(cfg, proprio_dim: int, action_dim: int, limits: InputLimits, ceiling: int) -> int:
    """Twice the largest message this config produces, at least `message_floor_bytes`, at most
    `ceiling` (ServiceSettings.max_message_bytes)."""
    biggest = max(largest_messages(cfg, proprio_dim, action_dim))
    return int(min(max(2 * biggest, limits.message_floor_bytes), ceiling))


# --------------------------------------------------------------------------------- id / metrics

_ID = re.compile(r"^[A-Za-z0-9_./:@+-]+$")
_METRIC_KEY = re.compile(r"^[A-Za-z0-9_./-]{1,96}$")
# Names the learner and the launcher's record own: an actor's rollout metrics must not
# overwrite them (merge_rollout_metrics, ServiceRun._record).
RESERVED_METRIC_PREFIXES = ("ppo/", "service/", "disc/", "loss/", "rollout/agent_steps")
RESERVED_METRIC_NAMES = frozenset(
    {"iteration", "samples", "policy_version", "discriminator_version", "samples_per_second"}
)


def id_problem(value: str, limits: InputLimits) -> str | None:
    """Why an actor id / env group / table is not acceptable (None when it is)."""
    if not value:
        return "empty"
    if len(value) > limits.max_id_chars:
        return f"{len(value)} characters; at most {limits.max_id_chars}"
    if not _ID.match(value):
        return "characters outside [A-Za-z0-9_./:@+-]"
    return None


class MetricNames:
    """The rollout-metric names one service keeps over a run: at most `cap` distinct ones
    (InputLimits.max_rollout_metrics), admitted first come; within one batch the names more
    chunks carry come first, so honest actors' names (all of them send the same) win over one
    actor's inventions. A name beyond the cap is dropped (and counted), never a new permanent
    Prometheus label or a history field (issue 32 item 5)."""

    ALWAYS = frozenset({"agent_steps"})  # the weight of each actor's metrics (merge_rollout_metrics)

    def __init__(self, cap: int):
        self.cap = int(cap)
        self.names: set[str] = set()

    def admit(self, per_chunk: list[dict[str, float]]) -> tuple[list[dict[str, float]], int]:
        """The maps with only the admitted names, and how many names were dropped."""
        counts: dict[str, int] = {}
        for m in per_chunk:
            for k in m:
                counts[k] = counts.get(k, 0) + 1
        for k, _ in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])):
            if len(self.names) >= self.cap:
                break
            if k not in self.ALWAYS:
                self.names.add(k)
        keep = self.names | self.ALWAYS
        return [{k: v for k, v in m.items() if k in keep} for m in per_chunk], sum(k not in keep for k in counts)


def rollout_metrics_problem(metrics, limits: InputLimits) -> str | None:
    """Why a rollout_metrics map is not acceptable (None when it is)."""
    if len(metrics) > limits.max_rollout_metrics:
        return f"{len(metrics)} entries; at most {limits.max_rollout_metrics}"
    for k, v in metrics.items():
        if not _METRIC_KEY.match(k):
            return f"key {k[:40]!r} must match [A-Za-z0-9_./-]{{1,96}}"
        if k.startswith(RESERVED_METRIC_PREFIXES) or k in RESERVED_METRIC_NAMES:
            return f"key {k!r} is reserved for the services' own statistics"
        if not math.isfinite(v) or abs(v) > 1e12:
            return f"value of {k!r} is {v!r}; must be finite and within +-1e12"
    return None


# Finished episodes one chunk carries at most (the actor leaves out more, with a warning; the
# learner refuses more): an env group of E environments ends at most E episodes per step.
MAX_EPISODE_ENDS_PER_CHUNK = 128
# r_form is a convex combination of terms in [0, 1] (spec 5); the slack absorbs round-off.
_R_FORM_SLACK = 1e-6


def episode_ends_problem(values) -> str | None:
    """Why a chunk's `episode_end_r_form` is not acceptable (None when it is): at most
    MAX_EPISODE_ENDS_PER_CHUNK values, each in r_form's range [0, 1]. A forged value would
    steer the snapshot selection (docs/reliability.md "Poisoning guard")."""
    if len(values) > MAX_EPISODE_ENDS_PER_CHUNK:
        return f"{len(values)} values; at most {MAX_EPISODE_ENDS_PER_CHUNK}"
    for j, v in enumerate(values):
        if not (-_R_FORM_SLACK <= v <= 1.0 + _R_FORM_SLACK):  # NaN fails too
            return f"value {j} is {v!r}; r_form lies in [0, 1]"
    return None


def service_chunk_spec(cfg, proprio_dim: int, action_dim: int, log_std: float, limits: InputLimits) -> ChunkSpec:
    """What the services accept from this configuration: its team sizes, widths, horizon,
    group sizes and the value range of every column (docs/reliability.md)."""
    return ChunkSpec(
        team_sizes=tuple(cfg.envs.team_sizes),
        proprio_dim=proprio_dim,
        action_dim=action_dim,
        max_horizon=int(cfg.ppo.horizon),
        max_num_envs=max(envs_for_team_size(cfg.envs, n) for n in cfg.envs.team_sizes),
        bounds=value_bounds(cfg, log_std, action_dim, limits, proprio_dim),
        max_id_chars=limits.max_id_chars,
        tables=tuple(cfg.envs.tables),
    )
