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
TINY_TRAIN = [
    "envs.tables=[square]",
    "envs.envs_per_group=1",
    "envs.episode_length=12",
    "ppo.horizon=4",
    "ppo.minibatch_size=8",
    "ppo.epochs=1",
    "network.tokenizer_hidden=[16]",
    "network.ffn_dim=16",
    "network.num_layers=2",
    "network.head_hidden=[16]",
    "network.token_dim=16",
    "network.max_team_size=4",
    "checkpoint_interval=0",
    "torch_threads=1",
    "amp.hidden_sizes=[32,16]",
    "amp.minibatch_size=16",
    "amp.epochs=1",
    "amp.replay_size=256",
    "amp.demo_buffer_size=256",
    "amp.demo_refresh=16",
    "envs.team_sizes=[1,2]",
]


def run_check(tmp_path, steps: str, iterations: int = 1, timeout: int = 300) -> tuple[int, str]:
    bin_dir = Path(sys.executable).parent
    env = dict(
        os.environ,
        DEVICE="cpu",
        STEPS=steps,
        ITERATIONS=str(iterations),
        BENCH_ARGS=BENCH_ARGS,
        TRAIN_ARGS=" ".join(["--num-actors 1"] + [f"--set {s}" for s in TINY_TRAIN]),
        OUT_DIR=str(tmp_path),
        PY=sys.executable,
        TEAMHOI=str(bin_dir / "teamhoi"),
    )
    proc = subprocess.run(
        ["bash", str(REPO / "scripts" / "device-check.sh")],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    return proc.returncode, proc.stdout


def table_rows(out: str) -> dict[str, str]:
    lines = out.splitlines()
    start = next(i for i, l in enumerate(lines) if l.startswith("step ")) + 1
    return {l[:28].strip(): l[28:] for l in lines[start:] if l.strip()}


def test_device_check_bench_steps_on_cpu(tmp_path):
    rc, out = run_check(tmp_path, "bench")
    assert rc == 0, out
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
    env_bad = dict(os.environ)
    env_bad["BENCH_ARGS"] = "--team-sizes 9"  # outside 1..max-team-size: the bench refuses
    bin_dir = Path(sys.executable).parent
    env_bad.update(
        DEVICE="cpu", STEPS="bench", OUT_DIR=str(tmp_path), PY=sys.executable, TEAMHOI=str(bin_dir / "teamhoi")
    )
    proc = subprocess.run(
        ["bash", str(REPO / "scripts" / "device-check.sh")],
        cwd=REPO,
        env=env_bad,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1, proc.stdout
    assert all(" FAIL " in rest for rest in table_rows(proc.stdout).values()), proc.stdout


@pytest.mark.slow
@pytest.mark.integration
def test_device_check_all_steps_on_cpu(tmp_path):
    rc, out = run_check(tmp_path, "bench,train,equivalence", iterations=1, timeout=900)
    assert rc == 0, out
    rows = table_rows(out)
    assert set(rows) == {"bench learner fp32", "bench learner bf16 autocast", "train --local", "equivalence test"}
    assert "1 of 1 iterations logged" in rows["train --local"]
    assert "1 passed" in rows["equivalence test"]
