"""`teamhoi train --single-process --preset smoke` end to end (issue #4 part 6).

A real subprocess of the command line with the real humanoid environment (MuJoCo), PPO and
both discriminators trained on the built-in motion sets: it must exit 0 within its budget,
every logged loss must be finite, the discriminators must tell agent from demo windows
(accuracy > 0.5), and the last line must be the `done:` summary.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DONE = re.compile(r"^done: iterations=(\d+) samples=(\d+) policy_version=(\d+) discriminator_version=(\d+)$")


def _run(args, tmp_path, timeout=120, mode="--single-process"):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, "-m", "teamhoi.cli", "train", mode, *args],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_smoke_preset_three_iterations(tmp_path):
    if not (REPO / "assets" / "motions" / "far_table_stage1.yaml").exists():
        pytest.skip("built-in motion sets (assets/motions/*.yaml) not present")
    out = tmp_path / "run"
    proc = _run(["--preset", "smoke", "--iterations", "3", "--output", str(out)], tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    lines = [l for l in proc.stdout.splitlines() if l.strip()]
    m = DONE.match(lines[-1])
    assert m, f"last line is not the done summary: {lines[-1]!r}"
    iterations, samples, pv, dv = map(int, m.groups())
    assert iterations == 3 and pv == 3 and dv == 3 and samples > 0

    records = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines() if l.strip()]
    assert [r["iteration"] for r in records] == [1, 2, 3]
    for r in records:
        losses = {k: v for k, v in r.items() if k.startswith("loss/")}
        assert any(k.startswith("loss/ppo_") for k in losses) and any(k.startswith("loss/disc_") for k in losses)
        assert all(math.isfinite(v) for v in losses.values()), losses
        assert "reward/style" in r and "reward/task" in r and r["samples_per_second"] > 0
    last = records[-1]
    acc = {k: v for k, v in last.items() if k.startswith("disc/") and "accuracy" in k and math.isfinite(v)}
    assert acc, "no discriminator accuracy logged"
    # Mean of agent and demo accuracy per discriminator: better than chance.
    for which in ("full", "masked"):
        a, d = last.get(f"disc/agent_accuracy_{which}"), last.get(f"disc/demo_accuracy_{which}")
        if a is not None and d is not None and math.isfinite(a) and math.isfinite(d):
            assert 0.5 * (a + d) > 0.5, (which, a, d)
    assert (out / "policy" / "ckpt_00000003.pt").exists() and (out / "learning_curves.png").exists()
    assert (out / "discriminator" / "ckpt_00000003.pt").exists()  # the run's layout (checkpoint_index)
    assert (out / "metrics.csv").exists() and (out / "config.yaml").exists()


def test_bad_override_fails_with_clear_message(tmp_path):
    proc = _run(
        ["--preset", "mover_formation", "--set", "ppo.clip=7", "--iterations", "1", "--output", str(tmp_path / "x")],
        tmp_path,
        timeout=60,
    )
    assert proc.returncode != 0
    assert "ppo.clip: 7.0 is out of range; allowed range [1e-06, 1.0]" in proc.stderr


def test_pipelined_smoke_three_iterations(tmp_path):
    """`teamhoi train --pipelined`: the sampler in a second process, one batch ahead."""
    if not (REPO / "assets" / "motions" / "far_table_stage1.yaml").exists():
        pytest.skip("built-in motion sets (assets/motions/*.yaml) not present")
    out = tmp_path / "run"
    proc = _run(["--preset", "smoke", "--iterations", "3", "--output", str(out)], tmp_path, mode="--pipelined")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    lines = [l for l in proc.stdout.splitlines() if l.strip()]
    m = DONE.match(lines[-1])
    assert m and tuple(map(int, m.groups()))[::2] == (3, 3), lines[-1]
    assert "trainer=PipelinedTrainer max_policy_lag=1" in proc.stdout
    records = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines() if l.strip()]
    assert [r["policy_lag"] for r in records] == [0.0, 1.0, 1.0]
    for r in records:
        assert all(math.isfinite(v) for k, v in r.items() if k.startswith("loss/"))
    assert (out / "policy" / "ckpt_00000003.pt").exists()
