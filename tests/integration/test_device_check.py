"""scripts/device-check.sh on the CPU path (DEVICE=cpu) with tiny sizes: every step runs and
the closing table reports it.

The bench steps run in CI (the learner bench in fp32 and with bf16 autocast, peak and
fraction included); all four steps (plus a 1-iteration local service run and the
equivalence test, which start Ray) are marked slow."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BENCH_ARGS = "--team-sizes 1,3 --envs-per-group 1 --horizon 2 --minibatch 16 --epochs 1 --demo-buffer 64 --threads 1"


def run_check(tmp_path, steps: str, timeout: int = 300, **env) -> subprocess.CompletedProcess:
    """scripts/device-check.sh on the CPU with `STEPS=steps` and the bench's tiny sizes; `env`:
    more of its variables (ITERATIONS, TRAIN_ARGS, or BENCH_ARGS instead of the tiny ones)."""
    bin_dir = Path(sys.executable).parent
    base = dict(
        os.environ,
        DEVICE="cpu",
        STEPS=steps,
        BENCH_ARGS=BENCH_ARGS,
        OUT_DIR=str(tmp_path),
        PY=sys.executable,
        TEAMHOI=str(bin_dir / "teamhoi"),
    )
    return subprocess.run(
        ["bash", str(REPO / "scripts" / "device-check.sh")],
        cwd=REPO,
        env=base | env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def table_rows(out: str) -> dict[str, str]:
    lines = out.splitlines()
    start = next(i for i, l in enumerate(lines) if l.startswith("step ")) + 1
    return {l[:28].strip(): l[28:] for l in lines[start:] if l.strip()}


def test_device_check_bench_steps_on_cpu(tmp_path):
    proc = run_check(tmp_path, "bench")
    out = proc.stdout
    assert proc.returncode == 0, out
    assert "DEVICE=cpu" in out
    rows = table_rows(out)
    assert set(rows) == {"bench learner fp32", "bench learner bf16 autocast"}, rows
    for name, rest in rows.items():
        m = re.search(r"^\s*ok\s+\d+s\s+(\d+) samples/s, fraction of peak (\d\.\d+)", rest)
        assert m, (name, rest)
        assert int(m.group(1)) > 0 and 0.0 < float(m.group(2)) < 1.5
    assert "autocast bf16" in (tmp_path / "bench-bf16.log").read_text()


def test_device_check_reports_a_failed_step(tmp_path):
    """A failing step shows FAIL in the table and makes the exit status non-zero."""
    proc = run_check(tmp_path, "bench", timeout=120, BENCH_ARGS="--team-sizes 9")  # outside 1..max-team-size
    assert proc.returncode == 1, proc.stdout
    assert all(" FAIL " in rest for rest in table_rows(proc.stdout).values()), proc.stdout


@pytest.mark.slow
@pytest.mark.integration
def test_device_check_all_steps_on_cpu(tiny_overrides, tmp_path):
    train = tiny_overrides + ["checkpoint_interval=0", "envs.team_sizes=[1,2]"]
    train_args = " ".join(["--num-actors 1"] + [f"--set {s}" for s in train])
    proc = run_check(tmp_path, "bench,train,equivalence", timeout=900, ITERATIONS="1", TRAIN_ARGS=train_args)
    out = proc.stdout
    assert proc.returncode == 0, out
    rows = table_rows(out)
    assert set(rows) == {"bench learner fp32", "bench learner bf16 autocast", "train --local", "equivalence test"}
    assert "1 of 1 iterations logged" in rows["train --local"]
    assert "1 passed" in rows["equivalence test"]
