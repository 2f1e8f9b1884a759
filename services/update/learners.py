"""The learners of a service run, built by the trainer core, and the episode ends that the
actors send for the trainer callbacks.

With the same seed the service starts from the same weights as every other mode
(`teamhoi.train.core.build_learners`, the one place the run's networks are made; equal PPO
batch statistics in the first iteration, tested). The shape of the run comes from a
one-environment-per-group probe sampler (`RunShape.probe`).

Snapshot selection (`select_best_window`, a trainer callback) judges the end-of-episode
r_form of the episodes that finished in each batch. An actor sends those of each env group
with that group's chunk, in its `rollout_metrics` under `episode_end/r_form/<j>`
(`episode_end_metrics`); the learner service gathers them per (team size, table)
(`episode_ends_of_batch`) and strips them before merging the rollout metrics.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Sequence

log = logging.getLogger(__name__)

EPISODE_END_PREFIX = "episode_end/r_form/"
# Finished episodes one chunk carries at most (rollout_metrics holds 256 entries by default,
# services.wire.limits); more in one collect of one env group are left out with a warning.
MAX_EPISODE_ENDS_PER_CHUNK = 128


@dataclass
class RunLearners:
    ppo: Any  # teamhoi.rl.ppo.PPOLearner
    disc: Any | None  # teamhoi.rl.amp.DiscriminatorLearner (None without AMP)
    proprio_dim: int
    action_dim: int
    device: str
    callbacks: list = field(default_factory=list)  # teamhoi.train.callbacks.TrainerCallback, in order


def build_run_learners(cfg) -> RunLearners:
    from teamhoi.train.callbacks import build_callbacks
    from teamhoi.train.core import RunShape, build_learners

    device = cfg.resolved_device()
    shape = RunShape.probe(cfg)
    ppo, disc = build_learners(cfg, shape, device)
    return RunLearners(ppo, disc, shape.proprio_dim, shape.action_dim, device,
                       build_callbacks(cfg, shape.selection_groups))


def episode_end_metrics(values: Sequence[float]) -> dict[str, float]:
    """rollout_metrics entries carrying one env group's finished episodes' r_form."""
    if len(values) > MAX_EPISODE_ENDS_PER_CHUNK:
        log.warning("%d episodes ended in one env group's collect; the chunk carries the first %d for snapshot "
                    "selection", len(values), MAX_EPISODE_ENDS_PER_CHUNK)
        values = values[:MAX_EPISODE_ENDS_PER_CHUNK]
    return {f"{EPISODE_END_PREFIX}{j}": float(v) for j, v in enumerate(values)}


def split_episode_ends(metrics: dict[str, float]) -> tuple[list[float], dict[str, float]]:
    """(the chunk's episode-end r_form values in order, the other rollout metrics)."""
    ends = sorted((int(k[len(EPISODE_END_PREFIX):]), v) for k, v in metrics.items() if k.startswith(EPISODE_END_PREFIX))
    rest = {k: v for k, v in metrics.items() if not k.startswith(EPISODE_END_PREFIX)}
    return [float(v) for _, v in ends], rest


def parse_group_name(name: str) -> tuple[int, str]:
    """`n<team size>/<table>` (services.actor.worker.group_name) -> (team size, table)."""
    size, sep, table = name.partition("/")
    if not sep or not size.startswith("n") or not size[1:].isdigit() or not table:
        raise ValueError(f"env group name {name!r} is not 'n<team size>/<table>'")
    return int(size[1:]), table


def episode_ends_of_batch(groups_and_metrics: Sequence[tuple[str, dict[str, float]]]) -> dict[tuple[int, str], list[float]]:
    """The batch's finished episodes per (team size, table), from (env group, rollout
    metrics) of each chunk, in batch order (what `SampleResult.final_r_form` is for one
    sampler)."""
    out: dict[tuple[int, str], list[float]] = {}
    for name, metrics in groups_and_metrics:
        values, _ = split_episode_ends(metrics)
        if values:
            out.setdefault(parse_group_name(name), []).extend(values)
    return out
