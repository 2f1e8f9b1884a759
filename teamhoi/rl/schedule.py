"""One schedule type for every value that anneals over a run (the `*_final` config fields).

A run's progress p in [0, 1] is iteration / iterations (or the wall-clock budget's fraction in
`teamhoi bench mover-formation`); the host computes it and hands it to the component that owns
the value (`PPOLearner.set_progress` for the learning rate). Spec 8's values are constant;
`linear` is the annealing of PPO's original Atari / MuJoCo setups.
"""

from __future__ import annotations

from dataclasses import dataclass

SCHEDULE_KINDS = ("constant", "linear")


@dataclass(frozen=True)
class Schedule:
    """`start` at progress 0; with kind 'linear', `start * final_fraction` at progress 1 and
    linear in between (progress clamped to [0, 1]); with 'constant', `start` throughout.

    The end is a fraction of the start (as `ppo.learning_rate_final` is given), so a schedule
    keeps its shape when the start value is overridden."""

    start: float
    kind: str = "constant"
    final_fraction: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in SCHEDULE_KINDS:
            raise ValueError(f"Schedule.kind must be one of {list(SCHEDULE_KINDS)}, got {self.kind!r}")
        if not 0.0 <= float(self.final_fraction) <= 1.0:
            raise ValueError(f"Schedule.final_fraction must lie in [0, 1], got {self.final_fraction}")

    def at(self, progress: float) -> float:
        if self.kind == "constant":
            return float(self.start)
        p = min(max(float(progress), 0.0), 1.0)
        return float(self.start) * (1.0 - p * (1.0 - float(self.final_fraction)))
