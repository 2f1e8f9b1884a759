"""`DIR/tables.json` and `DIR/tables.md`: this run's figures with 95% intervals beside the
paper's reported ones (spec 12), per paper table, condition, team size and table shape.

Every row of a paper table is one condition and team size; its first line pools the three
shapes (the paper reports one figure per team size over its mixed-shape evaluation, so the
paper's figure sits on that line), the next three lines are the shapes alone. Intervals: SR
with the 95% Wilson score interval, d / t_coop / |J| with the 95% percentile-bootstrap
interval of the mean (teamhoi.evaluation.runner): each stays inside its quantity's range
(SR and t_coop in [0, 100] %, d and |J| >= 0). Rates are in % and d in m as in the paper.

tables.md marks (`MARKS`, explained in its legend): `n.r.` the paper reports no figure,
`n/a` not defined for these episodes, `not evaluated` the policy did not run the cell; each
paper figure has a gap column (this run minus the paper, † when the paper's figure is
outside this run's interval).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from teamhoi.evaluation.grid import (
    METRIC_LABELS,
    METRICS,
    PAPER_TABLES,
    Cell,
    Section,
    paper_source,
    reported,
)
from teamhoi.evaluation.runner import BOOTSTRAP_RESAMPLES, json_safe, summarize
from teamhoi.evaluation.shards import CellEpisodes

FORMAT = "teamhoi-eval-tables-v1"
_BOOTSTRAP = "95% percentile-bootstrap interval of the mean"
INTERVALS = {
    "success_rate": "95% Wilson score interval",
    "distance": f"{_BOOTSTRAP} ({BOOTSTRAP_RESAMPLES} resamples)",
    "coop_ratio": f"{_BOOTSTRAP} ({BOOTSTRAP_RESAMPLES} resamples; episodes with a transport window)",
    "mean_abs_jerk": f"{_BOOTSTRAP} ({BOOTSTRAP_RESAMPLES} resamples; episodes with a transport window)",
}
UNITS = {"success_rate": "%", "distance": "m", "coop_ratio": "%", "mean_abs_jerk": "m/s^3"}
# summary key of each metric's value and interval, and its scale to the paper's units
_SUMMARY_KEYS = {
    "success_rate": ("success_rate", "success_ci95", 100.0),
    "distance": ("distance_mean", "distance_ci95", 1.0),
    "coop_ratio": ("coop_ratio_mean", "coop_ratio_ci95", 100.0),
    "mean_abs_jerk": ("mean_abs_jerk", "mean_abs_jerk_ci95", 1.0),
}


@dataclass(frozen=True)
class PolicyColumn:
    """One evaluated policy: its label and the paper method whose figures go beside it."""

    label: str
    paper_method: str | None  # "TeamHOI", "CooHOI*-4", or None (no reported figures)
    description: dict[str, Any]


def _finite(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None


def metric_values(summary: dict[str, Any] | None) -> dict[str, dict[str, Any]]:
    """{metric: {"value", "ci95"}} in the paper's units (None where undefined)."""
    out = {}
    for m in METRICS:
        key, ci_key, scale = _SUMMARY_KEYS[m]
        if summary is None:
            out[m] = {"value": None, "ci95": [None, None]}
            continue
        v, ci = _finite(summary[key]), [_finite(x) for x in summary[ci_key]]
        out[m] = {"value": None if v is None else v * scale, "ci95": [None if x is None else x * scale for x in ci]}
    return out


def _pooled(cells: list[CellEpisodes | None], team_size: int, label: str) -> tuple[dict | None, str | None]:
    missing = [c for c in cells if c is None]
    if missing:
        return None, "not every shape was evaluated"
    errors = [c.error for c in cells if c.error]
    if errors:
        return None, errors[0]
    eps = [r.metrics for c in cells for r in c.episodes]
    return summarize(eps, team_size, label), None


def _row(section: Section, team_size: int, shape: str, table_number: int | None, per_policy: list[dict]) -> dict:
    return {
        "paper_table": table_number,
        "condition": section.condition,
        "team_size": team_size,
        "shape": shape,
        "policies": per_policy,
    }


def build_document(
    merged: dict[tuple[int, Cell], CellEpisodes],
    policies: list[PolicyColumn],
    table_numbers: list[int] | None,
    custom_cells: list[Cell] | None,
    settings: dict[str, Any],
) -> dict[str, Any]:
    """The tables.json document (module docstring). `table_numbers`: paper tables to lay out;
    `custom_cells`: a plain grid instead (one row per cell, no paper columns)."""
    cells_out = _cell_entries(merged)
    tables = [_paper_table(number, merged, policies) for number in table_numbers or []]
    if custom_cells:
        tables.append(_custom_table(custom_cells, merged, len(policies)))
    return {
        "format": FORMAT,
        "paper_source": paper_source(),
        "units": UNITS,
        "intervals": INTERVALS,
        "settings": settings,
        "policies": [
            {"index": i, "label": c.label, "paper_method": c.paper_method, "description": c.description}
            for i, c in enumerate(policies)
        ],
        "cells": cells_out,
        "tables": tables,
    }


def _cell_entries(merged: dict[tuple[int, Cell], CellEpisodes]) -> list[dict[str, Any]]:
    """The document's "cells": every (policy, cell) in policy then cell order, with its summary."""
    cells_out = []
    for (p, cell), ce in sorted(merged.items(), key=lambda kv: (kv[0][0], kv[0][1])):
        s = None if ce.error else summarize([r.metrics for r in ce.episodes], cell.team_size, cell.table)
        cells_out.append(
            {
                "policy": p,
                "table": cell.table,
                "team_size": cell.team_size,
                "error": ce.error,
                "seconds": ce.seconds,
                "summary": s,
            }
        )
    return cells_out


def _policy_entry(p: int, summary: dict | None, error: str | None, paper: dict[str, Any]) -> dict[str, Any]:
    """One policy's figures on one row: this run's (with intervals) and the paper's."""
    return {
        "policy": p,
        "episodes": None if summary is None else summary["episodes"],
        "error": error,
        "ours": metric_values(summary),
        "paper": {m: paper.get(m) for m in METRICS},
    }


def _paper_table(
    number: int, merged: dict[tuple[int, Cell], CellEpisodes], policies: list[PolicyColumn]
) -> dict[str, Any]:
    """One paper table: per condition and team size the pooled line, then one line per shape."""
    pt = PAPER_TABLES[number]
    rows = []
    for section in pt.sections:
        for n in section.team_sizes:
            shape_cells = [Cell(t, n) for t in section.tables()]
            lines = [("all", shape_cells)] + [(c.table, [c]) for c in shape_cells]
            for shape, cs in lines:
                if not all((0, c) in merged for c in cs):
                    continue  # filtered out by --cells (a pooled line needs all three shapes)
                per_policy = [
                    _paper_line_entry(number, section, shape, cs, p, col, merged) for p, col in enumerate(policies)
                ]
                rows.append(_row(section, n, shape, number, per_policy))
    return {"number": number, "title": pt.title, "metrics": list(pt.metrics), "rows": rows}


def _paper_line_entry(
    number: int,
    section: Section,
    shape: str,
    cs: list[Cell],
    p: int,
    col: PolicyColumn,
    merged: dict[tuple[int, Cell], CellEpisodes],
) -> dict[str, Any]:
    """Policy p's entry on a paper table's line: the shapes `cs` pooled ("all", with the
    paper's figure when the policy has a paper method) or one shape."""
    n = cs[0].team_size
    got = [merged.get((p, c)) for c in cs]
    if shape == "all":
        summary, error = _pooled(got, n, f"{section.condition} (3 shapes)")
    else:
        summary = (
            None if got[0] is None or got[0].error else summarize([r.metrics for r in got[0].episodes], n, cs[0].table)
        )
        error = "not evaluated" if got[0] is None else got[0].error
    paper = {}
    if shape == "all" and col.paper_method:
        paper = reported(number, col.paper_method, section.condition, n)
    return _policy_entry(p, summary, error, paper)


def _custom_table(
    custom_cells: list[Cell], merged: dict[tuple[int, Cell], CellEpisodes], num_policies: int
) -> dict[str, Any]:
    """The plain grid: one row per cell, no paper figures."""
    rows = []
    for c in custom_cells:
        per_policy = []
        for p in range(num_policies):
            ce = merged.get((p, c))
            summary = (
                None if ce is None or ce.error else summarize([r.metrics for r in ce.episodes], c.team_size, c.table)
            )
            per_policy.append(_policy_entry(p, summary, None if ce is None else ce.error, {}))
        rows.append(
            {
                "paper_table": None,
                "condition": "custom",
                "team_size": c.team_size,
                "shape": c.table,
                "policies": per_policy,
            }
        )
    return {"number": None, "title": "Evaluated configurations", "metrics": list(METRICS), "rows": rows}


NOT_REPORTED = "n.r."
UNDEFINED = "n/a"
NOT_EVALUATED = "not evaluated"
OUTSIDE = "†"
MARKS = {
    NOT_REPORTED: "not reported: the paper gives no figure for this row",
    UNDEFINED: "not defined for these episodes: t_coop and |J| need at least one episode with a transport "
    "window; an interval needs at least 2 values (`[n/a]`)",
    NOT_EVALUATED: "the policy did not run this cell (the reason is under the table)",
    OUTSIDE: "after a gap: the paper's figure lies outside this run's 95% interval",
}
_DIGITS = {"success_rate": 1, "distance": 2, "coop_ratio": 1, "mean_abs_jerk": 1}
# what each metric is, for the legend (docs/method.md section 10 "Metrics" defines them)
_DEFINITIONS = {
    "success_rate": "success rate: the table centre came within 0.03 m of the goal",
    "distance": "final distance of the table centre to the goal (0.03 m for a success)",
    "coop_ratio": "cooperative time ratio: share of the transport window in which every agent holds the table",
    "mean_abs_jerk": "mean absolute jerk of the table's perimeter points over the transport window",
}
_RANGES = {
    "success_rate": "within [0, 100]",
    "distance": "never below 0",
    "coop_ratio": "within [0, 100]",
    "mean_abs_jerk": "never below 0",
}


def _num(v: float | None, digits: int) -> str:
    return UNDEFINED if v is None else f"{v:.{digits}f}"


def _ours(v: dict[str, Any], digits: int) -> str:
    """`value [lo, hi]`, `value [n/a]` (no interval), or `n/a` (no value)."""
    if v["value"] is None:
        return UNDEFINED
    lo, hi = v["ci95"]
    ci = UNDEFINED if lo is None or hi is None else f"{lo:.{digits}f}, {hi:.{digits}f}"
    return f"{v['value']:.{digits}f} [{ci}]"


def _gap(v: dict[str, Any], paper: float | None, digits: int) -> str:
    """This run minus the paper, signed, with OUTSIDE when the paper's figure is outside this
    run's interval."""
    if paper is None:
        return NOT_REPORTED
    if v["value"] is None:
        return UNDEFINED
    lo, hi = v["ci95"]
    outside = lo is not None and hi is not None and not lo <= paper <= hi
    return f"{v['value'] - paper:+.{digits}f}" + (f" {OUTSIDE}" if outside else "")


def _label(m: str) -> str:
    return METRIC_LABELS[m].replace("|", "\\|")  # a literal | in a cell would split it


def legend(doc: dict[str, Any], metrics: list[str]) -> list[str]:
    """The lines of tables.md's legend: every column, interval and mark."""
    out = ["## Legend", ""]
    for m in metrics:
        unit = "percentage points" if UNITS[m] == "%" else UNITS[m]
        out.append(
            f"- **{_label(m)}**: {_DEFINITIONS[m]}. `value [lo, hi]`: this run's figure and its "
            f"{doc['intervals'][m]}, {_RANGES[m]}; gap in {unit}."
        )
    out += [
        "- **paper (M)**: the figure the paper reports for method M. The paper gives one figure per team size "
        "over its mixed-shape evaluation, so it sits on the `all (3 shapes)` line (this run's episodes of the "
        "three shapes pooled); the single-shape lines leave the paper and gap columns empty.",
        "- **gap**: this run minus the paper's figure (negative SR / t_coop gap: below the paper; positive "
        "d / |J| gap: worse than the paper).",
        "- **transport window**: from the first step at which a hand is within 0.16 m of the table, the table "
        "centre is above 0.86 m and has moved more than 0.2 m, to the start of the putdown; episodes without "
        "one are left out of t_coop and |J|.",
        "- **[k]** after a column name: policy k of the list above.",
        "- The bootstrap interval lies between the smallest and largest episode value; with few episodes "
        "(under about 20) it is too narrow (with 2 it is their range): read it as their spread then.",
    ]
    out += [f"- `{mark}`: {text}" for mark, text in MARKS.items()]
    out += [
        "- Definitions: docs/method.md, section 10 (Metrics); the paper's figures: section 12 (Reported results).",
        "",
    ]
    return out


def render_markdown(doc: dict[str, Any]) -> str:
    """tables.md: one Markdown table per paper table, ours (value [95% CI]) next to the paper's
    figure and the gap, then a legend of every column and mark."""
    pols = doc["policies"]
    out = ["# TeamHOI evaluation", ""]
    for p in pols:
        role = "evaluated" if p["index"] == 0 else f"baseline {p['index']}"
        paper = f"; paper column: {p['paper_method']}" if p["paper_method"] else "; no paper figures"
        out.append(f"- policy {p['index']} ({role}): {p['label']}{paper}")
    s = doc["settings"]
    out += [
        f"- {s.get('episodes')} episodes per cell of {s.get('episode_length')} steps, seed {s.get('seed')}, "
        f"body {s.get('body')}; shards of {s.get('shard_episodes')} episodes, run {s.get('runner')}",
        f"- paper figures: {doc['paper_source']}",
        "- every column and mark: see the legend at the end",
        "",
    ]
    used: list[str] = []
    for t in doc["tables"]:
        out.append(f"## {t['title']}")
        out.append("")
        metrics = t["metrics"]
        used += [m for m in metrics if m not in used]
        head = ["condition", "n", "table", "episodes"]
        for p in pols:
            tag = "" if len(pols) == 1 else f" [{p['index']}]"
            for m in metrics:
                head.append(f"{_label(m)}{tag} (95% CI)")
                if t["number"] is not None and p["paper_method"]:
                    head += [f"{_label(m)} paper ({p['paper_method']})", f"{_label(m)}{tag} gap"]
        out.append("| " + " | ".join(head) + " |")
        out.append("|" + "---|" * len(head))
        for r in t["rows"]:
            pooled = r["shape"] == "all"
            shape = "all (3 shapes)" if pooled else r["shape"]
            eps = r["policies"][0]["episodes"]
            line = [r["condition"], str(r["team_size"]), shape, NOT_EVALUATED if eps is None else str(eps)]
            for p, pp in zip(pols, r["policies"]):
                for m in metrics:
                    d = _DIGITS[m]
                    line.append(NOT_EVALUATED if pp["error"] else _ours(pp["ours"][m], d))
                    if t["number"] is not None and p["paper_method"]:
                        if not pooled:
                            line += ["", ""]
                            continue
                        paper = pp["paper"][m]
                        line.append(NOT_REPORTED if paper is None else f"{paper:.{d}f}")
                        line.append(NOT_EVALUATED if pp["error"] else _gap(pp["ours"][m], paper, d))
            out.append("| " + " | ".join(line) + " |")
        errors = sorted({pp["error"] for r in t["rows"] for pp in r["policies"] if pp["error"]})
        if errors:
            out += ["", "Not evaluated: " + "; ".join(errors)]
        out.append("")
    out += legend(doc, used or list(METRICS))
    return "\n".join(out)


def write_tables(doc: dict[str, Any], out_dir: str | Path) -> tuple[Path, Path]:
    """Write DIR/tables.json and DIR/tables.md (each atomically: a partial file never replaces
    an earlier complete one)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, text in (
        ("tables.json", json.dumps(json_safe(doc), indent=1, allow_nan=False)),
        ("tables.md", render_markdown(doc)),
    ):
        p = out_dir / name
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(text + ("\n" if not text.endswith("\n") else ""))
        tmp.replace(p)
        paths.append(p)
    return paths[0], paths[1]
