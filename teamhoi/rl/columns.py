"""The columns of a `RolloutChunk` (teamhoi/rl/batch.py): name, dtype and symbolic shape.

Shared by the trainer, the Ray actor and the proto codec (services/common), so a chunk can
be serialised column by column and checked on arrival without either side hard-coding the
list. Symbols: T horizon, E environments, n team size, m = n - 1 teammates, P proprio
width, O = 201 object width, G = 3 goal width, M = 9 teammate-cue width, A action width,
W = 625 AMP window width (5 frames x 125), F = 5 frames.

`check_chunk(chunk)` verifies a chunk against this table (dtypes and mutually consistent
sizes) and raises `ValueError` naming the column.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True)
class Column:
    name: str
    dtype: np.dtype
    shape: tuple[str, ...]  # symbolic dimensions, e.g. ("T", "E", "n")
    optional: bool = False  # None allowed (AMP columns of the mover body)
    help: str = ""

    @property
    def rank(self) -> int:
        return len(self.shape)


F32 = np.dtype(np.float32)

# Scalar metadata of a chunk (not arrays).
META_FIELDS: tuple[str, ...] = ("team_size", "table", "policy_version", "discriminator_version")

COLUMNS: tuple[Column, ...] = (
    Column("obs_proprio", F32, ("T", "E", "n", "P"), help="raw proprioception (spec 4.1)"),
    Column("obs_object", F32, ("T", "E", "n", "O"), help="raw object-token input (spec 4.2)"),
    Column("obs_goal", F32, ("T", "E", "n", "G"), help="goal-token input, goal multiplier applied (spec 4.3)"),
    Column("obs_teammates", F32, ("T", "E", "n", "m", "M"), help="teammate cues, self dropped (spec 4.4)"),
    Column("actions", F32, ("T", "E", "n", "A"), help="sampled actions, before clipping"),
    Column("log_probs", F32, ("T", "E", "n"), help="log pi(a|s) under policy_version"),
    Column("values", F32, ("T", "E", "n"), help="critic values, de-normalised"),
    Column("task_rewards", F32, ("T", "E", "n"), help="raw weighted task reward (spec 5)"),
    Column("style_rewards", F32, ("T", "E", "n"), help="blended style reward (spec 6); 0 for the mover"),
    Column("rewards", F32, ("T", "E", "n"), help="combined reward used by PPO (spec 5)"),
    Column("dones", np.dtype(np.bool_), ("T", "E"), help="episode ended with step t"),
    Column("bootstrap_values", F32, ("E", "n"), help="de-normalised values after the last step"),
    Column("amp_windows", F32, ("T", "E", "n", "W"), optional=True, help="agent AMP windows (spec 6)"),
    Column("np_dist_windows", F32, ("T", "E", "n", "F"), optional=True, help="d_np of the window frames"),
)

COLUMN_NAMES: tuple[str, ...] = tuple(c.name for c in COLUMNS)
BY_NAME: dict[str, Column] = {c.name: c for c in COLUMNS}

FIXED_SIZES = {"O": 201, "G": 3, "M": 9, "W": 625, "F": 5}


def _assert_matches_batch() -> None:
    """The table must name exactly the array fields of RolloutChunk (checked at import)."""
    from teamhoi.rl.batch import RolloutChunk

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
                raise ValueError(f"column {col.name}: dimension {sym} is {size}, expected {sizes[sym]} "
                                 f"(shape {arr.shape}, symbols {col.shape})")
