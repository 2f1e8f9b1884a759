"""The reference's team-size draw (spec 3) over this project's fixed-shape groups
(`envs.team_size_draw: per_reset`).

The reference gives every environment slot room for the stage's largest team and draws the
team size n uniformly from the stage's range at each reset, parking unused agents. Here an
environment holds exactly its own n agents and the environments of one (team size, table)
are stepped together by one `CarryEnv` with one compiled MuJoCo model, so a changing team
size is a move between groups:

1. at each reset (an environment's episode ended in a step of `Sampler.collect`), the
   environment draws its next team size uniformly from `envs.team_sizes` (one draw per
   reset, from this object's own generator, in group then environment order);
2. a draw of the size it has changes nothing: its next episode starts in place, as in the
   fixed mode; a draw of another size marks it to move. It stays in its group until the
   iteration ends (a chunk is one group's (T, E, n) block), playing the new episode the
   auto-reset started there: the "filler" steps, T - 1 at most, which the chunk ends with
   and bootstraps like any horizon cut (spec 8); a marked environment does not draw again;
3. at the end of the iteration (after the chunks and their bootstrap values are made) the
   marked environments leave their groups (their filler episode is dropped: no episode
   statistics) and the groups of their drawn sizes, same table, append as many freshly reset
   environments (`CarryEnv.regroup`). A table's pool of environments is constant, and so are
   the rows of an iteration; its agent steps vary.

A group never empties: when the moves would leave one without an environment, its first
leaving environment stays (the move is cancelled, its filler becomes a real episode of the
old size). At the paper's 1024 environments every group holds dozens in expectation, so this
rule is there for small test runs.

Long-run share. Under the reference an environment alternates episodes of i.i.d. uniform
sizes, so the share of environment-steps (and of environments at any time) of size n is
L_n / sum_m L_m, L_n the mean episode length of size n (renewal-reward). Here each episode
after which the environment moves (probability (K - 1) / K with K sizes) is followed by
F < T filler steps of the same size, so the share is

    (L_n + F_n) / sum_m (L_m + F_m),    0 <= F_n <= (K - 1) / K * (T - 1),

F_n the mean filler per episode of size n: about (K - 1) / K * (T - 1) / 2 when resets fall
uniformly within iterations. The filler pulls every share towards the fixed mode's equal
shares by at most (K - 1)(T - 1) / K steps per episode: with T = 32 and L ~ 400 a few per
cent, with the early falls of stage 1 (L ~ 40) up to a third.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class TeamSizeRedraw:
    """Draws, marks and realises the moves of the environments of one sampler's groups.

    groups: (team_size, table) of every group, in the sampler's order; every (size, table)
    pair of the sampler's team sizes and tables appears once.
    """

    def __init__(self, groups: list[tuple[int, str]], num_envs: list[int], seed: int):
        self.groups = [(int(n), str(t)) for n, t in groups]
        self.team_sizes = sorted({n for n, _ in self.groups})
        self.rng = np.random.default_rng(seed)
        self.pending = [np.zeros(int(e), dtype=np.int64) for e in num_envs]  # drawn size to move to; 0 = stays
        self.moved = 0  # environments moved at the last boundary

    def observe(self, gi: int, done: np.ndarray) -> None:
        """Draw the next team size of group gi's environments that reset this step (done),
        except those already marked to move; mark those that drew another size."""
        envs = np.flatnonzero(np.asarray(done, bool) & (self.pending[gi] == 0))
        if not len(envs):
            return
        drawn = np.asarray(self.team_sizes, dtype=np.int64)[self.rng.integers(len(self.team_sizes), size=len(envs))]
        n = self.groups[gi][0]
        self.pending[gi][envs] = np.where(drawn != n, drawn, 0)

    def plan(self) -> list[tuple[np.ndarray, int]]:
        """Per group: (environments kept, in order; environments that arrive), with no group
        left empty (module docstring); clears the marks."""
        index = {g: i for i, g in enumerate(self.groups)}
        while True:
            arrive = [0] * len(self.groups)
            for gi, (_, table) in enumerate(self.groups):
                for size in self.pending[gi][self.pending[gi] > 0].tolist():
                    arrive[index[(size, table)]] += 1
            empty = [gi for gi, p in enumerate(self.pending) if int((p == 0).sum()) + arrive[gi] == 0]
            if not empty:
                break
            for gi in empty:  # its first leaving environment stays
                self.pending[gi][0] = 0
        out = [(np.flatnonzero(p == 0), a) for p, a in zip(self.pending, arrive)]
        self.moved = int(sum(a for a in arrive))
        self.pending = [np.zeros(len(keep) + a, dtype=np.int64) for keep, a in out]
        return out

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return {
            "rng": self.rng.bit_generator.state,
            "pending": [p.tolist() for p in self.pending],
            "num_envs": [int(len(p)) for p in self.pending],
            "moved": self.moved,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rng.bit_generator.state = state["rng"]
        self.pending = [np.asarray(p, dtype=np.int64).copy() for p in state["pending"]]
        self.moved = int(state["moved"])
