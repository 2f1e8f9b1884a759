"""The curriculum on movers (issue 35): `teamhoi train --curriculum mover` chains its three
stages, and `teamhoi bench mover-carry` trains it within an agent-step budget and evaluates the
final policy through `teamhoi eval --tables paper`, at a tiny size (one table, a few agents per
group, short horizons). The learning figure itself is the benchmark's, not a test's. The
presets' and the budget's arithmetic are checked without training (fast); the two runs train
three stages each (about a minute on the 2-core box): `slow`."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from tiny_settings import set_args

REPO = Path(__file__).resolve().parents[2]
LAST = re.compile(r"^mover carry: SR n=2 (\S+), n=4 (\S+), n=8 (\S+); zero-shot 12 (\S+), 16 (\S+); minutes (\S+)$")
# Every stage at a tiny size: one table, 2 agents per group (one environment), horizon 4.
TINY = ["envs.tables=[square]", "envs.agents_per_group=2", "ppo.horizon=4", "ppo.minibatch_size=16", "ppo.epochs=1"]


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")


def test_mover_stages_follow_spec_9_on_movers():
    from teamhoi.config import load_config
    from teamhoi.task.rewards import RewardWeights
    from teamhoi.train.curriculum import CURRICULA, plan

    assert CURRICULA["mover"] == ("mover_stage1", "mover_stage2", "mover_finetune")
    for name, sizes, length in (
        ("stage1", [1, 2, 3, 4], 400),
        ("stage2", [2, 3, 4], 600),
        ("finetune", [2, 3, 4, 5, 6, 7, 8], 600),
    ):
        cfg, human = load_config(f"mover_{name}"), load_config(name)
        # the humanoid stage's task: team sizes, episode length, stage, spec 5's weights, tables, termination
        assert cfg.envs.body == "mover" and cfg.envs.stage == name == human.envs.stage
        assert cfg.envs.team_sizes == sizes == human.envs.team_sizes and cfg.envs.episode_length == length
        assert cfg.envs.reward_weights == {} and RewardWeights.for_stage(name) == RewardWeights.for_stage(
            human.envs.stage
        )
        assert cfg.envs.tables == human.envs.tables
        assert (cfg.envs.fall_grace_steps, cfg.shaping.grace_table_height) == (
            human.envs.fall_grace_steps,
            human.shaping.grace_table_height,
        )
        assert not cfg.amp.enabled and cfg.ppo.style_reward_weight == 0.0 and cfg.shaping.select_best_window == 0
        assert cfg.network.max_team_size == 16 and cfg.network.teammate_padding == "mask"
    stages = plan("mover", "runs/x", [], iterations=[3, 2, 1])
    assert [s.cfg.init_from for s in stages] == [None, "runs/x/mover_stage1", "runs/x/mover_stage2"]
    assert [s.cfg.iterations for s in stages] == [3, 2, 1]


def test_budget_in_agent_steps_sets_each_stages_iterations():
    from teamhoi.bench.mover_carry import agent_steps_per_iteration, eval_cells, stage_iterations
    from teamhoi.config import load_config

    cfgs = [load_config(f"mover_{s}") for s in ("stage1", "stage2", "finetune")]
    per = [agent_steps_per_iteration(c) for c in cfgs]
    its = stage_iterations(cfgs, 10_000_000, [0.4, 0.3, 0.3])
    for p, k, share in zip(per, its, (0.4, 0.3, 0.3)):
        assert abs(p * k - share * 10_000_000) <= p / 2
    assert stage_iterations(cfgs, 1, [0.4, 0.3, 0.3]) == [1, 1, 1]
    table1, others = eval_cells(None)
    assert len(table1) == 9 and "large_*:16" in others and "heavy_*:2" in others and "square:2" not in others


@pytest.mark.slow
def test_train_curriculum_mover_chains_three_stages(tmp_path):
    out = tmp_path / "cur"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "teamhoi.cli",
            "train",
            "--single-process",
            "--curriculum",
            "mover",
            "--iterations-per-stage",
            "1,1,1",
            "--output",
            str(out),
            *set_args(TINY),
        ],
        cwd=tmp_path,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for stage in ("mover_stage1", "mover_stage2", "mover_finetune"):
        assert list((out / stage / "policy").glob("ckpt_*.pt")), stage
    assert "stage mover_finetune (1 iterations" in proc.stdout and f"from {out / 'mover_stage2'}" in proc.stdout
    assert (out / "mover_finetune" / "policy.safetensors").is_file()


@pytest.mark.slow
def test_bench_mover_carry_tiny(tmp_path):
    out = tmp_path / "bench"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "teamhoi.cli",
            "bench",
            "mover-carry",
            "--seed",
            "1",
            "--budget-agent-steps",
            "200",
            "--output",
            str(out),
            "--table1-episodes",
            "1",
            "--episodes",
            "1",
            "--episode-length",
            "10",
            "--eval-envs",
            "1",
            "--eval-sizes",
            "2,12",
            "--threads",
            "1",
            *set_args(TINY),
        ],
        cwd=tmp_path,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    lines = [line for line in proc.stdout.splitlines() if line.strip()]
    m = LAST.match(lines[-1])
    assert m, lines[-1]
    data = json.loads((out / "carry.json").read_text())
    # 200 agent-steps, shares 0.2 / 0.4 / 0.4 (DEFAULT_SHARES); one iteration at this size (2
    # agents per group, horizon 4) is 4 x (1 x 2 + 2 + 3 + 4) = 44 agent-steps in stage 1 (sizes
    # 1..4), 4 x 9 = 36 in stage 2 (2..4) and 4 x 35 = 140 in fine-tune (2..8): round(40 / 44),
    # round(80 / 36), round(80 / 140) -> at least 1
    assert data["iterations"] == {"mover_stage1": 1, "mover_stage2": 2, "mover_finetune": 1}
    cells = {(r["table"], r["team_size"]) for r in data["rows"]}
    assert {("square", 2), ("rectangle", 2), ("round", 2), ("heavy_round", 2), ("large_square", 12)} <= cells
    assert all(r["episodes"] == 1 for r in data["rows"])
    assert abs(float(m.group(1)) - data["sr_table1"]["2"]) <= 6e-4 and m.group(2) == "nan"
    assert (out / "eval_table1" / "tables.md").is_file() and (out / "eval_grid" / "tables.md").is_file()
    for part in ("eval_table1", "eval_grid"):  # mean actions, as the reference's player evaluates
        assert json.loads((out / part / "results.json").read_text())["settings"]["deterministic"] is True


def _bench(out: Path, cwd: Path, *extra: str) -> subprocess.CompletedProcess:
    argv = [sys.executable, "-m", "teamhoi.cli", "bench", "mover-carry", "--seed", "1"]
    argv += ["--budget-agent-steps", "100", "--output", str(out), "--table1-episodes", "1", "--episodes", "1"]
    argv += ["--episode-length", "10", "--eval-envs", "1", "--eval-sizes", "2,12", "--threads", "1"]
    return subprocess.run(
        [*argv, *extra, *set_args(TINY)], cwd=cwd, env=_env(), capture_output=True, text=True, timeout=1800
    )


@pytest.mark.manual
def test_bench_mover_carry_baseline_resume_and_report(tmp_path):
    """Manual, not slow: five models' trainings and evaluations take ~30 min on the 2-core CI
    machine even at this size (mostly start-up and evaluation), a third of CI's budget; the
    argument handling and table assembly have fast tests in test_mover_carry_baseline.py.

    Issue 35 items 3 and 4 end to end at a tiny size: TeamHOI, CooHOI*-2/-4/-8 and the
    no-formation ablation each trained on the same 100 agent-steps and evaluated on the same
    cells and seeds; `--resume` trains nothing again and reads the evaluations back; the
    report writes the table, the curves and the frame strip."""
    out = tmp_path / "bench"
    proc = _bench(out, tmp_path, "--baseline", "coohoi", "--no-formation")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert LAST.match(proc.stdout.strip().splitlines()[-1])
    data = json.loads((out / "carry.json").read_text())
    labels = ["CooHOI*-2", "CooHOI*-4", "CooHOI*-8", "TeamHOI w/o r_form"]
    assert data["label"] == "TeamHOI" and [o["label"] for o in data["others"]] == labels
    # the same budget per model (the default shares 0.2 / 0.4 / 0.4 of 100 agent-steps):
    # CooHOI*-n's stage 1 is one agent (2 envs x 4 steps = 8 agent-steps an iteration:
    # round(20 / 8) = 2), its later stages n agents
    assert data["others"][0]["iterations"] == {
        "mover_coohoi_star_2_stage1": 2,
        "mover_coohoi_star_2_stage2": 5,
        "mover_coohoi_star_2_finetune": 5,
    }
    assert data["others"][3]["iterations"] == data["iterations"]
    for o in data["others"]:
        assert Path(o["final"]).parent == Path(o["folder"])
        assert {(r["table"], r["team_size"]) for r in o["rows"]} == {(r["table"], r["team_size"]) for r in data["rows"]}
    settings = [
        json.loads((Path(e["folder"]) / "eval_table1" / "tables.json").read_text())["settings"]
        for e in [data, *data["others"]]
    ]
    assert len({(s["seed"], s["episodes"], s["episode_length"], tuple(s["cells"])) for s in settings}) == 1
    assert [s["task_variant"] for s in settings] == ["teamhoi", *["coohoi_star"] * 3, "teamhoi"]
    table = (out / "comparison.md").read_text().splitlines()
    assert [line.split(" | ")[0] for line in table[2:7]] == [f"| {m} (mover, this run)" for m in ["TeamHOI", *labels]]
    assert "| CooHOI*-8 (humanoid, paper) | 29.4 | 52.4 | 42.2 | n.r. | n.r. |" in table

    again = _bench(out, tmp_path, "--baseline", "coohoi", "--no-formation", "--resume")
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert again.stdout.count("(finished)") == 15 and "checkpoint written" not in again.stdout + again.stderr
    assert json.loads((out / "carry.json").read_text())["others"][1]["rows"] == data["others"][1]["rows"]
    held = _bench(out, tmp_path)
    assert held.returncode != 0 and "already holds a run" in held.stderr and "--resume" in held.stderr

    results = tmp_path / "results"
    env = dict(_env(), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    rep = subprocess.run(
        [sys.executable, "-m", "teamhoi.cli", "bench", "mover-carry-report", str(out), "--out", str(results)]
        + ["--episode-length", "10", "--tile", "128x72"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    if rep.returncode != 0 and "offscreen rendering failed" in rep.stderr:
        pytest.skip(f"no offscreen GL backend ({env['MUJOCO_GL']}): {rep.stderr.strip().splitlines()[-1]}")
    assert rep.returncode == 0, rep.stdout[-3000:] + rep.stderr[-3000:]
    md = (results / "mover_carry.md").read_text()
    assert "| CooHOI*-4 (mover, this run) |" in md and "| TeamHOI (humanoid, paper) | 99.1 |" in md
    assert (results / "mover_carry_curves.png").stat().st_size > 10_000
    assert (results / "mover_carry_curves_coohoi_2.png").is_file()
    strip = results / "mover_carry_frames.png"
    assert 0 < strip.stat().st_size <= 1_000_000
    from PIL import Image

    assert Image.open(strip).size == (5 * 128, 3 * 72)  # 5 frames of 2, 4 and 8 movers
