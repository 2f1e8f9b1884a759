"""The columns of a `RolloutChunk` (teamhoi/rl/batch.py): name, dtype and symbolic shape.

Shared by the trainer, the Ray actor and the proto codec (services/wire/codec.py), so a chunk can
be serialised column by column and checked on arrival without either side hard-coding the
list. Symbols: T horizon, E environments, n team size, m = n - 1 teammates, P proprio
width, O = 201 object width, G = 3 goal width, M = 9 teammate-cue width, A action width,
W = 625 AMP window width (5 frames x 125), F = 5 frames, Q = 7 table pose (position |
quaternion), R = 4 agent root (position | heading yaw), V = 6 hand vectors.

Object state. `table_pose`, `agent_roots`, `hand_vectors` and `rim_roll` are what
`obs_object` and `obs_teammates` are functions of (teamhoi.rl.wire): the sampler records
them, the wire carries them instead of those two columns and the learner rebuilds them.

Bounds. Every float column names the value range it must lie in (`Column.bound`, a symbol
resolved by the receiver from its configuration, `BOUND_HELP`): a finite but absurd value
(a reward of 1e38) would pass a finiteness check and still turn the weights into NaN one
update later, so receivers refuse a chunk whose values leave the range the producing code
can reach (spec 5 rewards, spec 6 style reward cap, spec 7 Gaussian log-density).

Observation bounds are per element (teamhoi.task.observation_bounds: the body and the task),
the others one range per column.

`check_chunk(chunk)` verifies a chunk against this table (dtypes and mutually consistent
sizes) and raises `ValueError` naming the column.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from teamhoi.rl.batch import RolloutChunk


@dataclass(frozen=True)
class Column:
    name: str
    dtype: np.dtype
    shape: tuple[str, ...]  # symbolic dimensions, e.g. ("T", "E", "n")
    optional: bool = False  # None allowed (AMP columns of the mover body)
    help: str = ""
    bound: str | None = None  # symbol of the allowed value range (BOUND_HELP); None: no range (bool)

    @property
    def rank(self) -> int:
        return len(self.shape)


F32 = np.dtype(np.float32)
F64 = np.dtype(np.float64)

# Scalar metadata of a chunk (not arrays).
META_FIELDS: tuple[str, ...] = ("team_size", "table", "policy_version", "discriminator_version")

COLUMNS: tuple[Column, ...] = (
    Column("obs_proprio", F32, ("T", "E", "n", "P"), help="raw proprioception (spec 4.1)", bound="obs_proprio"),
    Column("obs_object", F32, ("T", "E", "n", "O"), help="raw object-token input (spec 4.2)", bound="obs_object"),
    Column(
        "obs_goal",
        F32,
        ("T", "E", "n", "G"),
        help="goal-token input, goal multiplier applied (spec 4.3)",
        bound="obs_goal",
    ),
    Column(
        "obs_teammates",
        F32,
        ("T", "E", "n", "m", "M"),
        help="teammate cues, self dropped (spec 4.4)",
        bound="obs_teammates",
    ),
    Column("actions", F32, ("T", "E", "n", "A"), help="sampled actions, before clipping", bound="action"),
    Column("log_probs", F32, ("T", "E", "n"), help="log pi(a|s) under policy_version", bound="log_prob"),
    Column("values", F32, ("T", "E", "n"), help="critic values, de-normalised", bound="value"),
    Column("task_rewards", F32, ("T", "E", "n"), help="raw weighted task reward (spec 5)", bound="task_reward"),
    Column(
        "style_rewards",
        F32,
        ("T", "E", "n"),
        help="blended style reward (spec 6); 0 for the mover",
        bound="style_reward",
    ),
    Column("rewards", F32, ("T", "E", "n"), help="combined reward used by PPO (spec 5)", bound="reward"),
    Column("dones", np.dtype(np.bool_), ("T", "E"), help="episode ended with step t"),
    Column("bootstrap_values", F32, ("E", "n"), help="de-normalised values after the last step", bound="value"),
    Column(
        "amp_windows", F32, ("T", "E", "n", "W"), optional=True, help="agent AMP windows (spec 6)", bound="amp_frame"
    ),
    Column(
        "np_dist_windows", F32, ("T", "E", "n", "F"), optional=True, help="d_np of the window frames", bound="distance"
    ),
    Column(
        "table_pose",
        F64,
        ("T", "E", "Q"),
        optional=True,
        help="table position | quaternion (object state)",
        bound="table_pose",
    ),
    Column(
        "agent_roots",
        F64,
        ("T", "E", "n", "R"),
        optional=True,
        help="root position | heading yaw of every agent (object state)",
        bound="agent_roots",
    ),
    Column(
        "hand_vectors",
        F32,
        ("T", "E", "n", "V"),
        optional=True,
        help="nearest perimeter point -> hand, world axes (object state, spec 4.2)",
        bound="hand_vectors",
    ),
    Column(
        "rim_roll",
        np.dtype(np.uint8),
        ("T", "E", "n"),
        optional=True,
        help="perimeter index shown first in the object token (object state)",
    ),
)

BOUND_HELP: dict[str, str] = {
    "obs_proprio": "proprioception: |x| <= what the body reaches per element (teamhoi.task.observation_bounds)",
    "obs_object": "object token: |x| <= twice the task's reach + the largest table + the body's extent",
    "obs_goal": "goal token: |x| <= the task's reach x the stage's goal multiplier",
    "obs_teammates": "teammate cues: angle <= pi, offsets <= twice the reach, 6D <= 1",
    "amp_frame": "AMP frame features per element (spec 6): the body's figures, capped by the agent frame clip",
    "table_pose": "table position <= the reach, quaternion <= 1",
    "agent_roots": "root position <= the reach, heading <= pi",
    "hand_vectors": "hand vectors: <= twice the reach + the largest table + the body's extent",
    "action": "sampled actions before clipping: |a| <= InputLimits.max_abs_action",
    "log_prob": "Gaussian log-density (spec 7): at most the density peak -A (log_std + log(2 pi)/2)",
    "task_reward": "weighted task reward (spec 5): terms in [0, 1], so within [0, sum of the weights]",
    "style_reward": "blended style reward (spec 6): within [0, -log(1e-4) x style_reward_scale]",
    "reward": "combined reward: w_task r_task + w_style r_style + gamma V (truncation) + shaping",
    "value": "de-normalised critic values: |V| <= max |reward| / (1 - gamma)",
    "distance": "table distances d_np: within [0, twice the reach + the largest table + the body's extent]",
}

COLUMN_NAMES: tuple[str, ...] = tuple(c.name for c in COLUMNS)
BY_NAME: dict[str, Column] = {c.name: c for c in COLUMNS}

FIXED_SIZES = {"O": 201, "G": 3, "M": 9, "W": 625, "F": 5, "Q": 7, "R": 4, "V": 6}


def _assert_matches_batch() -> None:
    """The table must name exactly the array fields of RolloutChunk (checked at import)."""

    names = [f.name for f in fields(RolloutChunk) if f.name not in META_FIELDS]
    if tuple(names) != COLUMN_NAMES:
        raise RuntimeError(f"teamhoi.rl.columns is out of date with RolloutChunk: {names} vs {COLUMN_NAMES}")


_assert_matches_batch()


def check_chunk(chunk) -> None:
    """Raise ValueError (naming the column) if a chunk's arrays do not fit the table."""
    sizes: dict[str, int] = dict(FIXED_SIZES)
    sizes["n"] = int(chunk.team_size)
    sizes["m"] = int(chunk.team_size) - 1
    for col in COLUMNS:
        arr = getattr(chunk, col.name)
        if arr is None:
            if col.optional:
                continue
            raise ValueError(f"column {col.name}: missing (None)")
        if not isinstance(arr, np.ndarray):
            raise ValueError(f"column {col.name}: expected numpy array, got {type(arr).__name__}")
        if arr.dtype != col.dtype:
            raise ValueError(f"column {col.name}: dtype {arr.dtype}, expected {col.dtype}")
        if arr.ndim != col.rank:
            raise ValueError(f"column {col.name}: rank {arr.ndim}, expected {col.rank} {col.shape}")
        for sym, size in zip(col.shape, arr.shape):
            if sizes.setdefault(sym, size) != size:
                raise ValueError(
                    f"column {col.name}: dimension {sym} is {size}, expected {sizes[sym]} "
                    f"(shape {arr.shape}, symbols {col.shape})"
                )
