"""`teamhoi eval --tables paper` end to end (issue 26): the paper's grids with a random policy
and a tiny trained mover checkpoint; the Ray-distributed evaluation against one worker and
against one process on the same seeds (real local Ray, two CPUs)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from teamhoi.evaluation import grid as G

REPO = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")


def exact(x) -> str:
    """x as text with every float's full repr (nan included): equal text = equal figures."""
    return json.dumps(x, sort_keys=True)


def teamhoi(*args, timeout=600):
    r = subprocess.run(
        [sys.executable, "-m", "teamhoi.cli", *map(str, args)],
        cwd=REPO,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    return r


@pytest.fixture(scope="module")
def mover_checkpoint(tmp_path_factory):
    """A mover policy trained for 2 iterations by `teamhoi train --single-process` (seconds):
    a real checkpoint of the trainer, max_team_size 8, stage 1."""
    out = tmp_path_factory.mktemp("mover_run")
    r = teamhoi(
        "train",
        "--single-process",
        "--preset",
        "mover_formation",
        "--iterations",
        "2",
        "--output",
        out,
        "--set",
        "envs.team_sizes=[2,3]",
        "--set",
        "envs.tables=[square]",
        "--set",
        "envs.agents_per_group=null",
        "--set",
        "envs.team_size_share=null",
        "--set",
        "envs.envs_per_group=2",
        "--set",
        "envs.eval_team_sizes=[]",
        "--set",
        "ppo.horizon=8",
        "--set",
        "ppo.minibatch_size=32",
        "--set",
        "checkpoint_interval=1",
        timeout=300,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert (out / "policy" / "ckpt_00000002.pt").is_file()
    return out


def test_paper_tables_random_policy_full_grid(tmp_path):
    """The acceptance command: every cell of Tables 1, 3, 4 (16 humanoids included), both files
    written, the paper's columns filled, this run's computed."""
    out = tmp_path / "paper"
    r = teamhoi("eval", "--tables", "paper", "--random-policy", "--episodes", "4", "--out", out, "--no-progress")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "RANDOM POLICY" in r.stdout
    doc = json.loads((out / "tables.json").read_text())
    assert doc["format"] == "teamhoi-eval-tables-v1" and doc["settings"]["episodes"] == 4
    assert doc["intervals"]["success_rate"] == "95% Wilson score interval"
    assert len(doc["cells"]) == 72 and all(c["summary"]["episodes"] == 4 and not c["error"] for c in doc["cells"])
    assert [t["number"] for t in doc["tables"]] == [1, 3, 4]
    by = {
        (t["number"], row["condition"], row["team_size"], row["shape"]): row["policies"][0]
        for t in doc["tables"]
        for row in t["rows"]
    }
    assert len([k for k in by if k[0] == 1]) == 2 * 3 * 4  # 2 conditions x 3 sizes x (all + 3 shapes)
    assert len([k for k in by if k[0] == 4]) == (4 + 6) * 4
    # the paper's figures sit on the pooled line, next to this run's figure with its interval
    for key, paper in {
        (1, "normal", 2, "all"): {"success_rate": 99.1, "distance": 0.06, "coop_ratio": 95.2, "mean_abs_jerk": 51.0},
        (1, "heavy", 8, "all"): {"success_rate": 81.1, "distance": 0.49},
        (3, "normal", 5, "all"): {"success_rate": 99.5},
        (4, "large", 16, "all"): {"success_rate": 74.5, "coop_ratio": 15.1},
    }.items():
        row = by[key]
        assert {m: v for m, v in row["paper"].items() if v is not None} == paper
        assert row["episodes"] == 12  # 3 shapes x 4 episodes, pooled
        sr = row["ours"]["success_rate"]
        lo, hi = sr["ci95"]
        assert 0.0 <= lo <= sr["value"] <= hi <= 100.0 and hi > lo
        d = row["ours"]["distance"]
        assert d["value"] > 0.03 and d["ci95"][0] < d["value"] < d["ci95"][1]
    assert all(v is None for v in by[(1, "normal", 2, "square")]["paper"].values())
    # pooled = the episodes of the three shapes together
    cells = {(c["table"], c["team_size"]): c["summary"] for c in doc["cells"]}
    pooled_d = np.mean([cells[(t, 4)]["distance_mean"] for t in ("square", "rectangle", "round")])
    assert by[(1, "normal", 4, "all")]["ours"]["distance"]["value"] == pytest.approx(pooled_d)

    md = (out / "tables.md").read_text()
    assert md.count("\n## Table ") == 3 and "95% Wilson score interval" in md
    rows = [l for l in md.splitlines() if l.startswith("| normal | 2 | all (3 shapes) |")]
    assert len(rows) == 2  # Table 1 and Table 3
    cols = [c.strip() for c in rows[0].strip("|").split(" | ")]
    assert len(cols) == 4 + 3 * 4  # keys + (ours, paper, gap) for SR, d, t_coop, |J|
    assert re.fullmatch(r"\d+\.\d \[\d+\.\d, \d+\.\d\]", cols[4]) and cols[5] == "99.1"
    assert re.fullmatch(r"[-+]\d+\.\d( †)?", cols[6])
    assert cols[8] == "0.06" and cols[11] == "95.2" and cols[14] == "51.0"
    head = [l for l in md.splitlines() if l.startswith("| condition |")][0]
    assert head.count("|") - head.count("\\|") == 17  # |J| is escaped: the table keeps its columns
    assert "SR % paper (TeamHOI)" in head and "## Legend" in md


def test_mover_checkpoint_on_ray_matches_one_worker_and_one_process(mover_checkpoint):
    """Shards of every cell split over 2 Ray workers give exactly the figures (and the recorded
    motion) of 1 worker and of the in-process run; a baseline runs on the same episodes; a cell
    the checkpoint cannot run (16 agents > max_team_size 8) is reported, not fatal."""
    ray = pytest.importorskip("ray")
    from services.evaluation.ray_pool import run_on_ray
    from teamhoi.evaluation.policy import PolicySpec
    from teamhoi.evaluation.runner import summarize
    from teamhoi.evaluation.shards import EnvChoice, merge, plan_shards, run_local

    cells = [G.Cell("square", 2), G.Cell("round", 3), G.Cell("large_square", 16)]
    specs = [PolicySpec("checkpoint", path=str(mover_checkpoint), seed=3), PolicySpec("random", action_dim=4, seed=3)]
    envs = [EnvChoice("stage1", "mover", "teamhoi", episode_length=30, num_envs=2)] * 2
    plan = plan_shards(2, cells, episodes=4, shard_episodes=2, seed=11, record={cells[1]: 3})
    assert len(plan) == 2 * 3 * 2

    os.environ["PYTHONPATH"] = ENV["PYTHONPATH"]
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    try:
        two = run_on_ray(plan, specs, envs, workers=2)
        one = run_on_ray(plan, specs, envs, workers=1)
    finally:
        ray.shutdown()
    import torch

    torch.set_num_threads(1)  # as the workers (EvalWorker torch_threads=1): the same float reductions
    local = run_local(plan, [s.build() for s in specs], envs)
    assert len({r.worker for r in two}) == 2 and len({r.worker for r in one}) == 1

    merged = [merge(plan, res) for res in (two, one, local)]
    for key in merged[2]:
        policy, cell = key
        if cell.team_size == 16 and policy == 0:
            assert all("max_team_size 8" in m[key].error for m in merged)
            continue
        ref = merged[2][key]
        assert ref.error is None and len(ref.episodes) == 4
        figures = exact(summarize([r.metrics for r in ref.episodes], cell.team_size, cell.table))
        for m in merged[:2]:
            assert exact([asdict(r.metrics) for r in m[key].episodes]) == exact(
                [asdict(r.metrics) for r in ref.episodes]
            )
            assert exact(summarize([r.metrics for r in m[key].episodes], cell.team_size, cell.table)) == figures
    # the recorded motion came back from the workers, identical
    recs = [[r.recording for r in m[(0, cells[1])].episodes] for m in merged]
    assert [r is not None for r in recs[2]] == [True, True, True, False]
    for rr in recs[:2]:
        for a, b in zip(rr[:3], recs[2][:3]):
            np.testing.assert_array_equal(a.qpos, b.qpos)
            assert a.num_frames == a.metrics["length"] + 1


def test_paper_tables_with_a_checkpoint_and_baseline_on_ray(mover_checkpoint, tmp_path):
    """The command line: --ray with a progress of shards, a --baseline column group, a cell
    filter, and a checkpoint that cannot run 16 agents: those cells are marked, the rest filled."""
    out = tmp_path / "t"
    r = teamhoi(
        "eval",
        "--tables",
        "paper",
        "--paper-tables",
        "1,4",
        "--checkpoint",
        mover_checkpoint,
        "--baseline",
        mover_checkpoint,
        "--cells",
        "square:2,rectangle:2,round:2,large_*:16",
        "--episodes",
        "2",
        "--episode-length",
        "30",
        "--num-envs",
        "2",
        "--ray",
        "--workers",
        "2",
        "--out",
        out,
        "--no-progress",
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    doc = json.loads((out / "tables.json").read_text())
    assert doc["settings"]["runner"] == "ray (2 workers)" and len(doc["policies"]) == 2
    rows = {
        (t["number"], row["condition"], row["team_size"], row["shape"]): row for t in doc["tables"] for row in t["rows"]
    }
    assert set(rows) == {(1, "normal", 2, s) for s in ("all", "square", "rectangle", "round")} | {
        (4, "large", 16, s) for s in ("all", "large_square", "large_rectangle", "large_round")
    }
    two = rows[(1, "normal", 2, "all")]["policies"]
    assert two[0]["episodes"] == 6 and two[0]["paper"]["success_rate"] == 99.1
    assert two[1]["ours"] == two[0]["ours"]  # the same checkpoint on the same episodes
    assert all(v is None for v in two[1]["paper"].values())  # no CooHOI* preset: no paper column
    big = rows[(4, "large", 16, "all")]["policies"][0]
    assert "max_team_size 8" in big["error"]
    md = (out / "tables.md").read_text()
    assert "not evaluated" in md and "SR % [1] (95% CI)" in md
