"""The training console: one fixed-width row per iteration, the same in every mode.

Issue 37: a run is read from its console at a glance, so the console shows a few headline
figures in fixed columns, and every statistic goes to the run's files only (metrics.jsonl,
metrics.csv, TensorBoard; `teamhoi.train.logging.TrainLogger`, which prints these rows in
the single-process, pipelined, local and cluster modes alike):

    iter       agent-steps  elapsed      ETA  steps/s     SR  return  ep-len  fall n1  fall n2
    3/3                144  0:00:04  0:00:00      143   0.0%   8.447    21.2     100%     100%

- iter: iterations done / the run's total; agent-steps: agent samples collected (one per
  agent per control step, the `samples` metric);
- elapsed: wall time of this process's run; ETA: the remaining iterations at the mean time
  per iteration so far (this process's; a resumed run starts its clock again);
- steps/s: agent-steps per second of the iteration (`samples_per_second`);
- SR: success rate of the episodes that ended in the iteration (spec 10's success);
  return and ep-len: their mean return (per agent, spec 5's combined reward summed over the
  episode) and length in control steps, averaged over team sizes weighted by episodes; fall n<k>: the fraction of team size k's ended episodes in which an
  agent fell (`fall_rate/n<k>`), one column per trained team size.

A figure the iteration does not have (no episode ended yet, before the first update) is
shown as '-', never NaN. The header is repeated every `HEADER_EVERY` rows so a long log
stays readable.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any

HEADER_EVERY = 25
MISSING = "-"
_TEAM_KEY = re.compile(r"/n(\d+)$")


def _number(metrics: dict[str, Any], key: str) -> float | None:
    v = metrics.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        return None
    return float(v)


def si(v: float | None) -> str:
    """1234567 -> '1.23M' (k, M, G); small numbers as integers."""
    if v is None:
        return MISSING
    for scale, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(v) >= scale:
            return f"{v / scale:.3g}{suffix}"
    return f"{v:.0f}"


def clock(seconds: float | None) -> str:
    """Seconds as H:MM:SS (days as 'Nd HH:MM:SS')."""
    if seconds is None or not math.isfinite(seconds) or seconds < 0:
        return MISSING
    s = int(round(seconds))
    d, s = divmod(s, 86400)
    h, s = divmod(s, 3600)
    m, s = divmod(s, 60)
    return f"{d}d {h:02d}:{m:02d}:{s:02d}" if d else f"{h}:{m:02d}:{s:02d}"


def percent(v: float | None) -> str:
    return MISSING if v is None else f"{100 * v:.1f}%"


def fixed(v: float | None, digits: int = 4) -> str:
    return MISSING if v is None else f"{v:.{digits}g}"


@dataclass
class Column:
    title: str
    width: int
    align: str = ">"  # '<' for the first column


def team_sizes_of(metrics: dict[str, Any]) -> list[int]:
    """The team sizes a record has statistics of (keys ending in /n<k>)."""
    return sorted({int(m.group(1)) for k in metrics if (m := _TEAM_KEY.search(k))})


def episode_mean(metrics: dict[str, Any], prefix: str, team_sizes: list[int]) -> float | None:
    """Mean of `prefix/n<k>` over team sizes weighted by their ended episodes (`episodes/n<k>`)."""
    total = weight = 0.0
    for n in team_sizes:
        v, w = _number(metrics, f"{prefix}/n{n}"), _number(metrics, f"episodes/n{n}")
        if v is not None and w:
            total += v * w
            weight += w
    return total / weight if weight else None


@dataclass
class ConsoleTable:
    """Rows of the training console (module docstring). `team_sizes`: the run's trained team
    sizes (one fall-rate column each); None: those of the first record."""

    total_iterations: int
    start_iteration: int = 0
    team_sizes: list[int] | None = None
    rows_printed: int = field(default=0, init=False)

    def columns(self) -> list[Column]:
        width = max(len(f"{self.total_iterations}/{self.total_iterations}"), 4)
        cols = [
            Column("iter", width, "<"),
            Column("agent-steps", 11),
            Column("elapsed", 8),
            Column("ETA", 8),
            Column("steps/s", 7),
            Column("SR", 6),
            Column("return", 7),
            Column("ep-len", 6),
        ]
        return cols + [Column(f"fall n{n}", max(7, len(f"fall n{n}"))) for n in self.team_sizes or []]

    def _line(self, cells: list[str]) -> str:
        return "  ".join(f"{c:{col.align}{col.width}}" for c, col in zip(cells, self.columns())).rstrip()

    def header(self) -> str:
        return self._line([c.title for c in self.columns()])

    def lines(self, metrics: dict[str, Any], elapsed_s: float) -> list[str]:
        """The row of one iteration's metrics, preceded by the header where it is due."""
        if self.team_sizes is None:
            self.team_sizes = team_sizes_of(metrics)
        out = [self.header()] if self.rows_printed % HEADER_EVERY == 0 else []
        self.rows_printed += 1
        return out + [self.row(metrics, elapsed_s)]

    def row(self, metrics: dict[str, Any], elapsed_s: float) -> str:
        it = int(metrics.get("iteration", 0))
        done = it - self.start_iteration
        eta = elapsed_s / done * (self.total_iterations - it) if done > 0 else None
        sizes = self.team_sizes or []
        cells = [
            f"{it}/{self.total_iterations}",
            si(_number(metrics, "samples")),
            clock(elapsed_s),
            clock(eta),
            si(_number(metrics, "samples_per_second")),
            percent(_number(metrics, "success_rate")),
            fixed(episode_mean(metrics, "return", sizes)),
            fixed(episode_mean(metrics, "episode_length", sizes)),
        ]
        cells += [percent(_number(metrics, f"fall_rate/n{n}")) for n in sizes]
        return self._line(cells)
