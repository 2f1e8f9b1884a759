"""The learners of a service run, built by the trainer core, and the episode ends that the
actors send for the trainer callbacks.

With the same seed the service starts from the same weights as every other mode
(`teamhoi.train.core.build_learners`, the one place the run's networks are made; equal PPO
batch statistics in the first iteration, tested). The shape of the run comes from a
one-environment-per-group probe sampler (`RunShape.probe`).

Snapshot selection (`shaping.select_best_window`, a trainer callback) judges the end-of-episode
r_form of the episodes that finished in each batch. An actor sends those of each env group
with that group's chunk (`TrajectoryChunk.episode_end_r_form`, beside its typed `team_size`
and `table`); the learner service gathers them per (team size, table)
(`episode_ends_of_batch`).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from teamhoi.train.callbacks import build_callbacks
from teamhoi.train.core import RunShape, build_learners


@dataclass
class RunLearners:
    ppo: Any  # teamhoi.rl.ppo.PPOLearner
    disc: Any | None  # teamhoi.rl.amp.DiscriminatorLearner (None without AMP)
    proprio_dim: int
    action_dim: int
    device: str
    callbacks: list = field(default_factory=list)  # teamhoi.train.callbacks.TrainerCallback, in order


def build_run_learners(cfg) -> RunLearners:
    device = cfg.resolved_device()
    shape = RunShape.probe(cfg)
    ppo, disc = build_learners(cfg, shape, device)
    return RunLearners(
        ppo, disc, shape.proprio_dim, shape.action_dim, device, build_callbacks(cfg, shape.selection_groups)
    )


def episode_ends_of_batch(chunks: Iterable[tuple[int, str, Sequence[float]]]) -> dict[tuple[int, str], list[float]]:
    """The batch's finished episodes per (team size, table), from (team size, table, episode-end
    r_form values) of each chunk, in batch order (what `SampleResult.final_r_form` is for one
    sampler)."""
    out: dict[tuple[int, str], list[float]] = {}
    for team_size, table, values in chunks:
        if len(values):
            out.setdefault((int(team_size), str(table)), []).extend(float(v) for v in values)
    return out
