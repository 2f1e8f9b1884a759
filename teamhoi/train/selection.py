"""Keep the best policy of a run, judged on its own training episodes (`shaping.select_best_window`).

PPO's last iterate is not always its best: on the mover benchmark three to five agents can
reach their formation by the middle of a 20-minute run and slide away from it afterwards
(docs/results/README.md, "the late slide"), and averaging the iterates or
annealing the learning rate did not stop that on every seed. Keeping the best snapshot seen
during training (as rl_games, the reference's trainer, keeps a "best" checkpoint by mean
reward) makes the product of a run the policy that did best, not whichever came last.

The judge is the training data itself, never evaluation episodes: after every iteration the
end-of-episode formation reward r_form (spec 5) of the episodes that ended in the last
`window` iterations is divided by the best achievable r_form of their (team size, table)
(`teamhoi.task.formation_best`); the score is the minimum over team sizes of the mean over
tables, the benchmark's own criterion. Every (team size, table) must have at least one
finished episode in the window, else there is no score that iteration. When the score beats
the best so far, the weights that evaluation uses (`PPOLearner.evaluation_state_dict()`: the
Polyak average when on) are copied and kept with the iteration and score.

Pure bookkeeping: no sockets, no RNG, so resume stays bit-exact (its state is part of the
checkpoint).
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from teamhoi.sim.tables import load_table
from teamhoi.task.formation_best import best_formation

GroupKey = tuple[int, str]  # (team_size, table)


@dataclass
class SelectionScore:
    """One iteration's judgement."""

    score: float | None  # None: some (team size, table) had no finished episode in the window
    best_score: float | None
    best_iteration: int | None
    improved: bool


class BestPolicySelector:
    """Sliding-window formation score of the training episodes and the best snapshot so far.

    best_of(team_size, table) -> best achievable r_form (> 0), used to turn r_form into a
    fraction of the best, so that team sizes and tables are comparable.
    """

    def __init__(self, window: int, groups: list[GroupKey], best_of: Callable[[int, str], float]):
        if window < 1:
            raise ValueError(f"select_best_window must be >= 1 to select, got {window}")
        if not groups:
            raise ValueError("BestPolicySelector needs at least one (team_size, table) group")
        self.window = int(window)
        self.groups = sorted(set((int(n), str(t)) for n, t in groups))
        self.best_value = {g: float(best_of(*g)) for g in self.groups}
        bad = {g: v for g, v in self.best_value.items() if not v > 0}
        if bad:
            raise ValueError(f"best achievable r_form must be > 0 for every group, got {bad}")
        self._history: collections.deque[dict[GroupKey, list[float]]] = collections.deque(maxlen=self.window)
        self.best_score: float | None = None
        self.best_iteration: int | None = None
        self.best_state: dict[str, torch.Tensor] | None = None

    def score(self) -> float | None:
        """min over team sizes of mean over tables of mean(r_form in window) / best."""
        pooled: dict[GroupKey, list[float]] = collections.defaultdict(list)
        for record in self._history:
            for g, vals in record.items():
                pooled[g].extend(vals)
        if any(not pooled.get(g) for g in self.groups):
            return None
        by_size: dict[int, list[float]] = collections.defaultdict(list)
        for g in self.groups:
            vals = pooled[g]
            by_size[g[0]].append(sum(vals) / len(vals) / self.best_value[g])
        return min(sum(v) / len(v) for v in by_size.values())

    def observe(
        self, iteration: int, final_r_form: dict[GroupKey, list[float]], snapshot: Callable[[], dict[str, torch.Tensor]]
    ) -> SelectionScore:
        """Fold one iteration's finished episodes in; when the window's score is the best so
        far, keep `snapshot()` (called only then) as the selected weights."""
        self._history.append(
            {
                (int(n), str(t)): [float(x) for x in v]
                for (n, t), v in final_r_form.items()
                if (int(n), str(t)) in self.best_value
            }
        )
        s = self.score()
        improved = s is not None and (self.best_score is None or s > self.best_score)
        if improved:
            self.best_score, self.best_iteration = float(s), int(iteration)
            self.best_state = {k: v.detach().cpu().clone() for k, v in snapshot().items()}
        return SelectionScore(
            score=s, best_score=self.best_score, best_iteration=self.best_iteration, improved=improved
        )

    def metrics(self, result: SelectionScore) -> dict[str, float]:
        out: dict[str, float] = {}
        if result.score is not None:
            out["selection/score"] = result.score
        if result.best_score is not None:
            out["selection/best_score"] = result.best_score
            out["selection/best_iteration"] = float(result.best_iteration)
        return out

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return {
            "window": self.window,
            "history": [dict(h) for h in self._history],
            "best_score": self.best_score,
            "best_iteration": self.best_iteration,
            "best_state": self.best_state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if int(state["window"]) != self.window:
            raise ValueError(f"checkpoint's select_best_window is {state['window']}, this config's {self.window}")
        self._history = collections.deque((dict(h) for h in state["history"]), maxlen=self.window)
        self.best_score = state["best_score"]
        self.best_iteration = state["best_iteration"]
        self.best_state = state["best_state"]


def formation_best_of(team_size: int, table: str) -> float:
    """Best achievable r_form of a default table name and team size (the benchmark's)."""

    spec = load_table(table)
    return float(best_formation(spec.kind, tuple(spec.size), team_size).value)
