"""The evaluation grid: which (table asset, team size) cells to evaluate, and how they are laid
out as the paper's tables (spec 12) with the paper's reported figures beside them.

A `Cell` is one table asset (assets/tables, e.g. "heavy_round") and one team size. The paper's
Tables 1, 3 and 4 (`PAPER_TABLES`) are sections of cells over the three shapes square /
rectangle / round: Table 1 (2 / 4 / 8 agents, normal and 5x heavy tables; SR, d, t_coop, |J|),
Table 3 (every size 2..8, normal and heavy; SR, d), Table 4 (zero-shot small tables at 2, 3, 4,
8 agents and large tables at 2, 3, 4, 8, 12, 16; SR, t_coop). A cell shared by two tables
(Table 1's normal cells are Table 3's) is evaluated once and shown in both.

The reported figures are data (`paper_results.yaml`, with the table they come from): one value
per (method, condition, team size), which `teamhoi eval --tables paper` puts next to the row
pooled over the three shapes.
"""

from __future__ import annotations

import fnmatch
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import yaml

PAPER_RESULTS_YAML = Path(__file__).with_name("paper_results.yaml")
SHAPES = ("square", "rectangle", "round")
# condition -> prefix of the table asset names (spec 2: heavy = 5x top mass; small / large:
# zero-shot sizes of the same density)
CONDITION_PREFIX = {"normal": "", "heavy": "heavy_", "small": "small_", "large": "large_"}
METRICS = ("success_rate", "distance", "coop_ratio", "mean_abs_jerk")
METRIC_LABELS = {"success_rate": "SR %", "distance": "d m", "coop_ratio": "t_coop %", "mean_abs_jerk": "|J| m/s^3"}


@dataclass(frozen=True, order=True)
class Cell:
    """One evaluation configuration: a table asset and a team size."""

    table: str
    team_size: int

    @property
    def key(self) -> str:
        """`table:n`, e.g. `large_round:16` (what `--cells` patterns match)."""
        return f"{self.table}:{self.team_size}"


@dataclass(frozen=True)
class Section:
    """Rows of one condition of a paper table: every team size over the shapes."""

    condition: str
    team_sizes: tuple[int, ...]

    def tables(self) -> tuple[str, ...]:
        return tuple(CONDITION_PREFIX[self.condition] + s for s in SHAPES)

    def cells(self) -> list[Cell]:
        return [Cell(t, n) for n in self.team_sizes for t in self.tables()]


@dataclass(frozen=True)
class PaperTable:
    number: int
    title: str
    sections: tuple[Section, ...]
    metrics: tuple[str, ...]  # the metrics this table of the paper reports (the md shows these)

    def cells(self) -> list[Cell]:
        return [c for s in self.sections for c in s.cells()]


PAPER_TABLES: dict[int, PaperTable] = {
    1: PaperTable(
        1,
        "Table 1: 2 / 4 / 8 agents, normal and 5x heavy tables",
        (Section("normal", (2, 4, 8)), Section("heavy", (2, 4, 8))),
        METRICS,
    ),
    3: PaperTable(
        3,
        "Table 3: every team size 2..8, normal and 5x heavy tables",
        (Section("normal", (2, 3, 4, 5, 6, 7, 8)), Section("heavy", (2, 3, 4, 5, 6, 7, 8))),
        ("success_rate", "distance"),
    ),
    4: PaperTable(
        4,
        "Table 4: zero-shot table sizes (small, large), up to 12 and 16 agents",
        (Section("small", (2, 3, 4, 8)), Section("large", (2, 3, 4, 8, 12, 16))),
        ("success_rate", "coop_ratio"),
    ),
}


@dataclass(frozen=True)
class ReportedFigure:
    paper_table: int
    method: str
    condition: str
    team_size: int
    values: dict[str, float]  # metric -> figure in the paper's units (%, m, m/s^3)


@lru_cache(maxsize=1)
def reported_figures(path: str | Path = PAPER_RESULTS_YAML) -> tuple[ReportedFigure, ...]:
    """The paper's figures from `paper_results.yaml`, validated (unknown keys are errors)."""
    doc = yaml.safe_load(Path(path).read_text())
    out = []
    keys = {"paper_table", "method", "condition", "team_size"}
    for i, row in enumerate(doc["figures"]):
        unknown = set(row) - keys - set(METRICS)
        if unknown or not keys <= set(row):
            raise ValueError(
                f"{path}: figure {i}: needs {sorted(keys)} and metrics from {list(METRICS)}; "
                f"unknown {sorted(unknown)}, missing {sorted(keys - set(row))}"
            )
        if row["condition"] not in CONDITION_PREFIX or row["paper_table"] not in PAPER_TABLES:
            raise ValueError(
                f"{path}: figure {i}: condition must be one of {list(CONDITION_PREFIX)} and "
                f"paper_table one of {list(PAPER_TABLES)}, got {row}"
            )
        out.append(
            ReportedFigure(
                int(row["paper_table"]),
                str(row["method"]),
                str(row["condition"]),
                int(row["team_size"]),
                {m: float(row[m]) for m in METRICS if m in row},
            )
        )
    return tuple(out)


def paper_source(path: str | Path = PAPER_RESULTS_YAML) -> str:
    return str(yaml.safe_load(Path(path).read_text())["source"])


def reported(paper_table: int, method: str, condition: str, team_size: int) -> dict[str, float]:
    """The paper's figures of one row ({} when the paper reports none)."""
    for f in reported_figures():
        if (f.paper_table, f.method, f.condition, f.team_size) == (paper_table, method, condition, team_size):
            return dict(f.values)
    return {}


def parse_paper_tables(text: str) -> list[int]:
    """`1,3,4` -> [1, 3, 4], with a clear error naming the allowed numbers."""
    try:
        nums = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        nums = []
    if not nums or any(n not in PAPER_TABLES for n in nums):
        raise ValueError(f"--paper-tables must be a comma list of {sorted(PAPER_TABLES)}, got {text!r}")
    return sorted(set(nums))


def select_cells(cells: list[Cell], patterns: list[str] | None) -> list[Cell]:
    """Unique cells in first-seen order, kept when `patterns` is None or some fnmatch pattern
    matches `table:n` (e.g. `large_*:16`, `square:*`)."""
    seen: dict[Cell, None] = {}
    for c in cells:
        if patterns is None or any(fnmatch.fnmatchcase(c.key, p) for p in patterns):
            seen.setdefault(c)
    return list(seen)


def paper_cells(numbers: list[int]) -> list[Cell]:
    return select_cells([c for k in numbers for c in PAPER_TABLES[k].cells()], None)
