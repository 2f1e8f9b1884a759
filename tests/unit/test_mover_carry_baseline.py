"""Issue 35 items 3 and 4 without training: the CooHOI* baseline on movers (spec 11) as the
bench builds it (models, presets, the same budget per model), the bench's argument handling,
and the Table-1-shaped comparison and results tables assembled from evaluation rows."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from teamhoi.bench import carry_report as R
from teamhoi.bench import mover_carry as B


def _row(table: str, n: int, successes: int, episodes: int, windows: int = 0) -> dict:
    return {
        "table": table,
        "team_size": n,
        "episodes": episodes,
        "success_rate": successes / episodes,
        "distance_mean": 0.5,
        "episodes_with_window": windows,
        "length_mean": 600.0,
    }


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="teamhoi bench mover-carry")
    B.add_arguments(p)
    return p.parse_args(argv)


def test_models_of_the_comparison():
    out = Path("runs/b")
    assert [m.label for m in B.models(out, None, False)] == ["TeamHOI"]
    ms = B.models(out, "coohoi", True)
    assert [(m.label, m.curriculum, m.folder) for m in ms] == [
        ("TeamHOI", "mover", out),
        ("CooHOI*-2", "mover_coohoi_star_2", out / "coohoi_star_2"),
        ("CooHOI*-4", "mover_coohoi_star_4", out / "coohoi_star_4"),
        ("CooHOI*-8", "mover_coohoi_star_8", out / "coohoi_star_8"),
        ("TeamHOI w/o r_form", "mover", out / "no_formation"),
    ]
    assert ms[-1].overrides == ("envs.reward_weights.form=0",)


def test_coohoi_stages_follow_spec_11_with_teamhois_learner():
    from teamhoi.train.curriculum import CURRICULA, plan

    assert CURRICULA["mover_coohoi_star_4"] == (
        "mover_coohoi_star_4_stage1",
        "mover_coohoi_star_4_stage2",
        "mover_coohoi_star_4_finetune",
    )
    for n in (2, 4, 8):
        coohoi = plan(f"mover_coohoi_star_{n}", "runs/c", [])
        teamhoi = plan("mover", "runs/t", [])
        for c, t in zip(coohoi, teamhoi):
            cfg, ref = c.cfg, t.cfg
            assert cfg.network.architecture == cfg.envs.task_variant == "coohoi_star"
            assert (cfg.envs.body, cfg.envs.stage, cfg.envs.episode_length) == (
                ref.envs.body,
                ref.envs.stage,
                ref.envs.episode_length,
            )
            assert cfg.ppo == ref.ppo and cfg.envs.tables == ref.envs.tables
            assert (cfg.network.token_dim, cfg.network.num_layers) == (ref.network.token_dim, ref.network.num_layers)
        s1, s2, ft = (st.cfg for st in coohoi)
        # spec 11: stage 1 is a single agent, frictionless legs, half the table mass; then n only
        assert (s1.envs.team_sizes, s1.envs.table_leg_friction, s1.envs.table_mass_scale) == ([1], 0.0, 0.5)
        for cfg in (s2, ft):
            assert (cfg.envs.team_sizes, cfg.envs.table_leg_friction, cfg.envs.table_mass_scale) == ([n], None, 1.0)
        first, second = (f"runs/c/mover_coohoi_star_{n}_{s}" for s in ("stage1", "stage2"))
        assert [st.cfg.init_from for st in coohoi] == [None, first, second]


def test_every_model_gets_the_same_agent_step_budget():
    from teamhoi.train.curriculum import plan

    budget, shares = 8_000_000, [0.4, 0.3, 0.3]
    for curriculum in ("mover", "mover_coohoi_star_2", "mover_coohoi_star_4", "mover_coohoi_star_8"):
        cfgs = [st.cfg for st in plan(curriculum, "runs/x", [])]
        its = B.stage_iterations(cfgs, budget, shares)
        per = [B.agent_steps_per_iteration(c) for c in cfgs]
        for p, k, share in zip(per, its, shares):
            assert abs(p * k - share * budget) <= p / 2, curriculum
        assert abs(sum(p * k for p, k in zip(per, its)) - budget) <= sum(per) / 2, curriculum


def test_bench_arguments():
    args = _parse(["--baseline", "coohoi", "--no-formation", "--resume"])
    assert (args.baseline, args.no_formation, args.resume) == ("coohoi", True, True)
    assert _parse([]).baseline is None
    with pytest.raises(SystemExit):
        _parse(["--baseline", "coohoi_star"])  # argparse: invalid choice
    with pytest.raises(SystemExit, match=r"--stage-shares must be three positive numbers.*got '1,2'"):
        B._shares("1,2")


def test_a_held_output_is_refused_without_resume(tmp_path):
    ms = B.models(tmp_path, "coohoi", False)
    B.refuse_held_output(ms)  # nothing there yet
    stage = tmp_path / "coohoi_star_4" / "mover_coohoi_star_4_stage2"
    stage.mkdir(parents=True)
    (stage / "metrics.jsonl").write_text("{}\n")
    with pytest.raises(SystemExit, match=r"mover_coohoi_star_4_stage2 already holds a run .*pass --resume"):
        B.refuse_held_output(ms)


def _rows(sr: dict[int, tuple[int, int]], zero_shot: tuple[int, int] | None = None) -> list[dict]:
    rows = [_row(t, n, s, e) for n, (s, e) in sr.items() for t in B.SHAPES]
    if zero_shot:
        rows += [_row(t, n, *zero_shot) for n in (12, 16) for t in B.LARGE]
    return rows


def test_comparison_has_table_1s_shape():
    entries = [
        {"label": "TeamHOI", "rows": _rows({2: (10, 10), 4: (9, 10), 8: (5, 10)}, (2, 4))},
        {"label": "CooHOI*-4", "rows": _rows({2: (1, 10), 4: (10, 10), 8: (0, 10)})},
        {"label": "TeamHOI w/o r_form", "rows": _rows({2: (0, 10)})},
    ]
    md = B.comparison_markdown(entries).splitlines()
    assert md[0] == "| model | n=2 | n=4 | n=8 | zero-shot 12 | zero-shot 16 |"
    # pooled over the three shapes: 30 episodes a cell; the 95% Wilson interval of 27 / 30 is [74, 97]
    assert md[2] == (
        "| TeamHOI (mover, this run) | 100.0 [89, 100] (30) | 90.0 [74, 97] (30) | 50.0 [33, 67] (30) | "
        "50.0 [25, 75] (12) | 50.0 [25, 75] (12) |"
    )
    assert md[3].startswith("| CooHOI*-4 (mover, this run) | 10.0 [") and md[3].endswith("| - | - |")
    assert md[4] == "| TeamHOI w/o r_form (mover, this run) | 0.0 [0, 11] (30) | - | - | - | - |"
    # the paper's humanoid rows (spec 12): Table 1 at 2 / 4 / 8, Table 4's large tables at 12 / 16
    assert md[5] == "| TeamHOI (humanoid, paper) | 99.1 | 99.2 | 97.5 | 80.6 | 74.5 |"
    assert md[6] == "| CooHOI*-4 (humanoid, paper) | 95.5 | 94.5 | 61.5 | n.r. | n.r. |"
    assert len([line for line in md if line.startswith("|")]) == 7  # the ablation has no paper row


def test_old_summaries_read_as_teamhoi():
    doc = {"rows": [], "iterations": {"mover_stage1": 3}}
    (entry,) = B.model_entries(doc)
    assert entry["label"] == "TeamHOI" and entry["iterations"] == {"mover_stage1": 3}
    doc = {"label": "TeamHOI", "rows": [], "others": [{"label": "CooHOI*-2", "rows": []}]}
    assert [e["label"] for e in B.model_entries(doc)] == ["TeamHOI", "CooHOI*-2"]


def test_results_markdown_labels_movers_and_humanoids(tmp_path):
    rows = _rows({n: (8, 10) for n in range(2, 9)}, (5, 10))
    rows += [_row(f"heavy_{s}", n, 1, 10, windows=4) for n in range(2, 9) for s in B.SHAPES]
    doc = {
        "seed": 0,
        "budget_agent_steps": 8_000_000,
        "minutes": 80.0,
        "iterations": {"mover_stage1": 2},
        "phases": {"mover_stage1": {"reward/r_hand": 0.25, "success/n2": 0.5}},
        "rows": rows,
    }
    md = R.results_markdown(tmp_path, doc, {"curves": "mover_carry_curves.png"})
    assert "point-mass **movers**" in md and "(humanoid, paper)" in md
    assert "| normal | 4 | 80.0 [63, 90] (30) | 0.50 | 0.00 | 99.2 (Table 3) |" in md
    assert "| heavy | 4 | 10.0 [3, 26] (30) | 0.50 | 0.40 | 3.5 (Table 3) |" in md
    assert "| heavy | 2 | 10.0 [3, 26] (30) | 0.50 | 0.40 | n.r. (Table 3) |" in md
    assert "| large (zero-shot) | 16 | 50.0 [33, 67] (30) | 0.50 | 0.00 | 74.5 (Table 4) |" in md
    assert "| mover_stage1 | - | - | - | 0.250 |" in md and "n2 0.50" in md
    assert "- curves: `mover_carry_curves.png`" in md


def test_report_refuses_a_folder_without_carry_json(tmp_path):
    with pytest.raises(SystemExit, match=r"carry.json not found: RUN_DIR must be a finished"):
        R.load_bench(tmp_path)


def test_curves_plot_every_stage(tmp_path):
    stages = []
    for name in ("mover_stage1", "mover_stage2"):
        d = tmp_path / name
        d.mkdir()
        recs = [{"samples": 100 * i, "success/n2": 0.1 * i, "reward/r_lift": 0.05 * i} for i in range(1, 4)]
        (d / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in recs) + "\n")
        stages.append((name, d))
    png = R.plot_curves("TeamHOI", stages, tmp_path)
    assert png.name == "mover_carry_curves.png" and png.stat().st_size > 10_000
    assert R.curves_name("CooHOI*-4") == "mover_carry_curves_coohoi_4.png"


def test_eval_puts_the_coohoi_figures_beside_a_coohoi_checkpoint():
    from teamhoi.commands.eval import paper_method

    # the bench evaluates each CooHOI* model as the main policy of its own `teamhoi eval`
    assert paper_method("mover_coohoi_star_4_finetune", main=True) == "CooHOI*-4"
    assert paper_method("coohoi_star_8", main=False) == "CooHOI*-8"
    assert paper_method("mover_finetune", main=True) == "TeamHOI"
    assert paper_method("mover_finetune", main=False) is None
