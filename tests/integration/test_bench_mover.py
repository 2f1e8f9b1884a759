"""`teamhoi bench mover-formation` end to end, shortened (issue #4): one training iteration of
the preset (agents spawn on spec 3's 8 m circle in training and evaluation alike), then the
evaluation of every (team size, table), its table, eval.json and the last line. The 20-minute
learning figure itself is a benchmark, not a test. Both tests train the mover preset and evaluate 15 (team size, table)
cells several times over (selected, averaged, last and sampled weights): `slow`, run by CI."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
LAST = re.compile(r"^mover formation: min trained (\d\.\d{3}), zero-shot 8 (\d\.\d{3})$")


def test_bench_mover_formation_one_iteration(tmp_path):
    out = tmp_path / "bench"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "teamhoi.cli",
            "bench",
            "mover-formation",
            "--max-iterations",
            "1",
            "--eval-envs",
            "1",
            "--output",
            str(out),
            "--set",
            "envs.agents_per_group=8",
            "--threads",
            "2",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,  # two torch threads on a loaded 2-core box: one iteration took 81 s beside a benchmark
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    lines = [l for l in proc.stdout.splitlines() if l.strip()]
    m = LAST.match(lines[-1])
    assert m, lines[-1]
    # --threads reaches the trainer (the preset's torch_threads=1 used to override it)
    assert any("threads 2 per process" in l for l in lines), [l for l in lines if "threads" in l]
    data = json.loads((out / "eval.json").read_text())
    rows = data["rows"]
    assert sorted({r["team_size"] for r in rows}) == [2, 3, 4, 5, 6, 8]
    assert {r["table"] for r in rows} == {"square", "rectangle", "round"}
    for r in rows:
        assert r["num_episodes"] == 1 and 3 <= r["length"] <= 240
        assert 0.0 <= r["final/r_form"] <= 1.0 and np.isclose(r["ratio"], r["final/r_form"] / r["best_r_form"])
    by_n = {int(k): v for k, v in data["mean_ratio_by_team_size"].items()}
    assert abs(float(m.group(1)) - min(by_n[n] for n in (2, 3, 4, 5, 6))) <= 6e-4
    assert abs(float(m.group(2)) - by_n[8]) <= 6e-4
    # The preset averages the weights over iterations: the figure is the average's, and the
    # last iterate's is reported beside it (after one update the two are the same weights).
    assert data["policy_average_decay"] > 0
    last = {int(k): v for k, v in data["last_iterate_mean_ratio_by_team_size"].items()}
    assert last.keys() == by_n.keys() and all(np.isclose(last[n], by_n[n]) for n in by_n)
    # Sampled actions on the same spawns: every size scored, a ratio in [0, 1.05].
    sampled = {int(k): v for k, v in data["sampled_mean_ratio_by_team_size"].items()}
    assert sampled.keys() == by_n.keys() and all(0.0 <= v <= 1.05 for v in sampled.values())
    assert any(l.startswith("sampled actions instead") for l in lines)
    assert (out / "formation_ratio.png").exists() and (out / "learning_curves.png").exists()


def test_bench_mover_formation_evaluates_the_selected_snapshot(tmp_path):
    """With `select_best_window` the figure is the selected snapshot's, and the final averaged
    weights are evaluated beside it on the same episodes."""
    out = tmp_path / "bench"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "teamhoi.cli",
            "bench",
            "mover-formation",
            "--max-iterations",
            "2",
            "--eval-envs",
            "1",
            "--output",
            str(out),
            "--set",
            "envs.agents_per_group=8",
            "--set",
            "envs.episode_length=12",
            "--set",
            "shaping.select_best_window=1",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,  # two torch threads on a loaded 2-core box: one iteration took 81 s beside a benchmark
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    data = json.loads((out / "eval.json").read_text())
    assert data["weights"] == "selected" and data["select_best_window"] == 1
    assert data["selected_iteration"] in (1, 2) and 0.0 <= data["selected_score"] <= 1.05
    final = {int(k): v for k, v in data["final_average_mean_ratio_by_team_size"].items()}
    assert sorted(final) == [2, 3, 4, 5, 6, 8]
    assert "selected snapshot of iteration" in proc.stdout and "final averaged weights instead" in proc.stdout
    # The checkpoint carries the snapshot, and `teamhoi eval` would load it.
    from teamhoi.train.checkpoint import evaluation_weights, load_newest

    weights, kind = evaluation_weights(load_newest(out)[1])
    assert kind == "selected" and weights
