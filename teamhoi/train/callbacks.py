"""Trainer callbacks: what every host runs after each policy update, the same way.

Two mechanisms sit around the PPO update rather than inside it: the Polyak average of the
iterates that evaluation uses (`shaping.policy_average_decay`) and the best-snapshot keeper
judged on the training episodes (`shaping.select_best_window`, `teamhoi.train.selection`).
Neither is in the method (spec 8); the mover presets switch them on (teamhoi.config
ShapingConfig). Each is a `TrainerCallback`; the hosts
(the single-process and pipelined trainers through `teamhoi.train.core.TrainerCore`, the
learner service through `services.update.learners`) build them with `build_callbacks(cfg,
groups)` and call `after_update` once per update, in list order (averaging before
selection: the snapshot selection keeps is the averaged one).

A callback's state is checkpointed under its `state_key` (`selection` for the selector;
None for the averaging, whose average is the learner's own `average` entry, checkpoint key
`learner.average`, so old checkpoints load unchanged).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import torch

from teamhoi.train.selection import BestPolicySelector, GroupKey, formation_best_of

log = logging.getLogger(__name__)

# End-of-episode formation reward r_form (spec 5) of the episodes that ended in one batch,
# per (team size, table): what `Sampler.collect()` returns as `SampleResult.final_r_form`.
EpisodeEnds = dict[GroupKey, list[float]]


@dataclass
class UpdateEvent:
    """One finished policy update as the callbacks see it."""

    iteration: int  # updates done by the run, this one included
    learner: Any  # teamhoi.rl.ppo.PPOLearner (its weights are the new ones)
    episode_ends: EpisodeEnds | None  # None: the host does not know the batch's episodes


class TrainerCallback(Protocol):
    state_key: str | None  # checkpoint entry of `state_dict()`; None: nothing of its own to save

    def after_update(self, event: UpdateEvent) -> dict[str, float]:
        """Act on the update; returns metrics to log (may be empty)."""

    def state_dict(self) -> Any: ...

    def load_state_dict(self, state: Any) -> None: ...


class PolicyAveraging:
    """avg <- d avg + (1 - d) theta after each update (`shaping.policy_average_decay` d > 0).

    Weights AND normaliser statistics are averaged, so the averaged network sees inputs
    scaled as its weights expect; the first update starts the average at the current
    weights (no zero-start bias). Integer tensors (sample counts) are copied, not averaged.
    The average lives in `learner.average`, so that the learner's checkpoint, the service's
    rollback snapshot and `learner.evaluation_state_dict()` carry it."""

    state_key = None

    def __init__(self, decay: float):
        if not 0.0 < float(decay) < 1.0:
            raise ValueError(f"shaping.policy_average_decay must lie in (0, 1) to average, got {decay}")
        self.decay = float(decay)

    def after_update(self, event: UpdateEvent) -> dict[str, float]:
        learner = event.learner
        d = self.decay
        with torch.no_grad():
            current = learner.model.state_dict()
            if learner.average is None:
                learner.average = {k: v.detach().clone() for k, v in current.items()}
                return {}
            for k, v in current.items():
                a = learner.average[k]
                if torch.is_floating_point(v):
                    a.mul_(d).add_(v.detach(), alpha=1.0 - d)
                else:
                    a.copy_(v)
        return {}

    def state_dict(self) -> None:
        return None

    def load_state_dict(self, state: Any) -> None:
        return None


class SnapshotSelection:
    """`select_best_window`: keep the evaluation weights of the best training window
    (`teamhoi.train.selection.BestPolicySelector`); `selection/*` metrics."""

    state_key = "selection"

    def __init__(self, window: int, groups: Sequence[GroupKey]):
        self.selector = BestPolicySelector(window, list(groups), formation_best_of)

    @property
    def best_state(self) -> dict[str, torch.Tensor] | None:
        return self.selector.best_state

    def after_update(self, event: UpdateEvent) -> dict[str, float]:
        if event.episode_ends is None:
            raise ValueError(
                "select_best_window needs the end-of-episode r_form of every batch; this host "
                "passed none (UpdateEvent.episode_ends)"
            )
        judged = self.selector.observe(event.iteration, event.episode_ends, event.learner.evaluation_state_dict)
        return self.selector.metrics(judged)

    def state_dict(self) -> dict[str, Any]:
        return self.selector.state_dict()

    def load_state_dict(self, state: Any) -> None:
        if state is None:
            log.warning("checkpoint has no selection state (select_best_window was off): selection starts afresh")
            return
        self.selector.load_state_dict(state)


def build_callbacks(cfg, groups: Sequence[GroupKey]) -> list[TrainerCallback]:
    """The run's callbacks, in the order they run: averaging, then selection."""
    out: list[TrainerCallback] = []
    if cfg.shaping.policy_average_decay > 0:
        out.append(PolicyAveraging(cfg.shaping.policy_average_decay))
    if cfg.shaping.select_best_window:
        out.append(SnapshotSelection(cfg.shaping.select_best_window, groups))
    return out


def run_callbacks(callbacks: Sequence[TrainerCallback], event: UpdateEvent) -> dict[str, float]:
    """Every callback on one update, in order; their metrics merged."""
    metrics: dict[str, float] = {}
    for cb in callbacks:
        metrics.update(cb.after_update(event))
    return metrics


def callback_states(callbacks: Sequence[TrainerCallback]) -> dict[str, Any]:
    """Checkpoint entries of the callbacks that have a state_key."""
    return {cb.state_key: cb.state_dict() for cb in callbacks if cb.state_key is not None}


def load_callback_states(callbacks: Sequence[TrainerCallback], state: dict[str, Any]) -> None:
    for cb in callbacks:
        if cb.state_key is not None:
            cb.load_state_dict(state.get(cb.state_key))


def selected_snapshot(callbacks: Sequence[TrainerCallback]) -> dict[str, torch.Tensor] | None:
    """The snapshot selection kept, None when the run does not select or kept none yet."""
    for cb in callbacks:
        if isinstance(cb, SnapshotSelection) and cb.best_state is not None:
            return cb.best_state
    return None
