"""tables.md (teamhoi.evaluation.tables, issue 37): intervals inside each quantity's range,
distinct marks for "not reported" / "not defined" / "not evaluated", columns headed by what
they hold, a gap column beside every paper figure, and a legend of every column and mark."""

from __future__ import annotations

import re

import numpy as np

from teamhoi.evaluation import tables as T
from teamhoi.evaluation.grid import Cell
from teamhoi.evaluation.runner import EpisodeResult
from teamhoi.evaluation.shards import CellEpisodes
from teamhoi.task.metrics import EpisodeMetrics


def _episodes(table: str, n: int, rng: np.random.Generator, count: int, windows: bool) -> list[EpisodeResult]:
    out = []
    for i in range(count):
        success = bool(rng.random() < 0.3)
        # skewed: mostly near the goal, a few far away (the Student-t interval went below 0 here)
        distance = 0.03 if success else float(rng.choice([0.05, 0.1, 9.0], p=[0.5, 0.3, 0.2]))
        coop = float(rng.choice([0.0, 1.0, 0.02])) if windows and i % 2 == 0 else float("nan")
        jerk = float(rng.exponential(5.0)) if not np.isnan(coop) else float("nan")
        m = EpisodeMetrics(
            env_index=i,
            team_size=n,
            table=table,
            length=30,
            success=success,
            distance=distance,
            coop_ratio=coop,
            mean_abs_jerk=jerk,
            return_mean=1.0,
        )
        out.append(EpisodeResult(m, 0))
    return out


def _document(error_cell: Cell | None = None) -> dict:
    """Table 1's normal 2- and 4-agent rows; the 4-agent cells without a transport window."""
    rng = np.random.default_rng(7)
    merged = {}
    for n in (2, 4):
        for shape in ("square", "rectangle", "round"):
            c = Cell(shape, n)
            ce = CellEpisodes(0, c, _episodes(shape, n, rng, 5, windows=n == 2))
            if c == error_cell:
                ce = CellEpisodes(0, c, [], error="team of 4 > max_team_size 2")
            merged[(0, c)] = ce
    pol = [T.PolicyColumn("checkpoint x", "TeamHOI", {"kind": "checkpoint"})]
    settings = {
        "episodes": 5,
        "episode_length": 30,
        "seed": 0,
        "body": "humanoid",
        "shard_episodes": 64,
        "runner": "local",
    }
    return T.build_document(merged, pol, [1], None, settings)


def _md_rows(md: str) -> tuple[list[str], list[list[str]]]:
    lines = [l for l in md.splitlines() if l.startswith("| ")]
    split = [[c.strip() for c in re.split(r"(?<!\\)\|", l)[1:-1]] for l in lines]
    return split[0], split[1:]


def test_intervals_stay_inside_each_quantitys_range():
    doc = _document()
    lo_bounds = {
        "success_rate": (0.0, 100.0),
        "distance": (0.0, None),
        "coop_ratio": (0.0, 100.0),
        "mean_abs_jerk": (0.0, None),
    }
    checked = 0
    for t in doc["tables"]:
        for row in t["rows"]:
            for m, v in row["policies"][0]["ours"].items():
                lo, hi = v["ci95"]
                if v["value"] is None or lo is None:
                    continue
                floor, ceil = lo_bounds[m]
                assert floor <= lo <= v["value"] <= hi, (m, row["shape"], v)
                assert ceil is None or hi <= ceil, (m, v)
                checked += 1
    assert checked >= 20
    # the skewed distances of this sample: a Student-t interval would reach below zero
    row = next(r for r in doc["tables"][0]["rows"] if r["team_size"] == 2 and r["shape"] == "square")
    assert row["policies"][0]["ours"]["distance"]["ci95"][0] >= 0.03


def test_columns_are_headed_by_what_they_hold_and_the_gap_is_ours_minus_the_paper():
    doc = _document()
    md = T.render_markdown(doc)
    head, rows = _md_rows(md)
    assert head[:4] == ["condition", "n", "table", "episodes"]
    labels = ["SR %", "d m", "t_coop %", "\\|J\\| m/s^3"]
    assert head[4:] == [h for lab in labels for h in (f"{lab} (95% CI)", f"{lab} paper (TeamHOI)", f"{lab} gap")]
    assert len(set(head)) == len(head)  # no two columns share a heading
    pooled = next(r for r in rows if r[:3] == ["normal", "2", "all (3 shapes)"])
    ours = doc["tables"][0]["rows"][0]["policies"][0]["ours"]
    sr = ours["success_rate"]
    assert pooled[5] == "99.1" and pooled[6].split()[0] == f"{sr['value'] - 99.1:+.1f}"
    assert pooled[6].endswith(T.OUTSIDE) == (not sr["ci95"][0] <= 99.1 <= sr["ci95"][1])
    assert pooled[8] == "0.06" and pooled[9].startswith("+")
    shape_row = next(r for r in rows if r[:3] == ["normal", "2", "square"])
    assert shape_row[5] == shape_row[6] == ""  # the paper reports pooled shapes only


def test_not_reported_undefined_and_not_evaluated_have_their_own_marks_and_a_legend():
    doc = _document(error_cell=Cell("round", 4))
    md = T.render_markdown(doc)
    head, rows = _md_rows(md)
    assert "–" not in md and " - " not in " ".join(c for r in rows for c in r)
    four = next(r for r in rows if r[:3] == ["normal", "4", "square"])
    col = {h: i for i, h in enumerate(head)}
    assert four[col["t_coop % (95% CI)"]] == T.UNDEFINED  # no transport window in these episodes
    assert re.fullmatch(r"\d+\.\d \[\d+\.\d, \d+\.\d\]", four[col["SR % (95% CI)"]])
    pooled4 = next(r for r in rows if r[:3] == ["normal", "4", "all (3 shapes)"])
    assert pooled4[col["SR % (95% CI)"]] == T.NOT_EVALUATED  # one shape missing
    assert next(r for r in rows if r[:3] == ["normal", "4", "round"])[3] == T.NOT_EVALUATED
    assert "Not evaluated: team of 4 > max_team_size 2" in md
    legend = md[md.index("## Legend") :]
    for mark in T.MARKS:
        assert f"`{mark}`" in legend, mark
    for word in (
        "SR %",
        "d m",
        "t_coop %",
        "paper (M)",
        "gap",
        "transport window",
        "Wilson",
        "percentile-bootstrap",
        "never below 0",
        "within [0, 100]",
    ):
        assert word in legend, word
    assert not re.search(r"\bspec \d", md)  # section references name their document
    assert "docs/method.md, section 10" in legend


def test_a_paper_figure_that_is_not_reported_reads_nr_not_na():
    doc = _document()
    head, rows = _md_rows(T.render_markdown(doc))
    col = {h: i for i, h in enumerate(head)}
    assert rows[0][col["\\|J\\| m/s^3 paper (TeamHOI)"]] == "51.0"  # Table 1 reports |J| at n = 2
    doc["tables"][0]["rows"][0]["policies"][0]["paper"]["mean_abs_jerk"] = None  # as if it did not
    _, rows = _md_rows(T.render_markdown(doc))
    assert rows[0][col["\\|J\\| m/s^3 paper (TeamHOI)"]] == T.NOT_REPORTED
    assert rows[0][col["\\|J\\| m/s^3 gap"]] == T.NOT_REPORTED
