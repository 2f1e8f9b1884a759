"""Runs are never lost (issue 37): `teamhoi train` as a user runs it, one subprocess each.

- an `--output` that holds a run is refused in every mode, before anything is written or
  started (the run folder hashes the same before and after), unless --resume or --force;
- without --output a fresh numbered folder is taken and `runs/latest` follows it;
- `eval --out` refuses a folder with an earlier evaluation's tables;
- Ctrl-C / SIGTERM in --single-process and --pipelined checkpoint the last completed
  iteration, print the command that resumes the run and exit 130 / 143, no traceback;
- `status --run` on a finished run says `finished I/I` and names the final checkpoint.
The service modes' Ctrl-C / SIGTERM: tests/integration/test_service_cli.py.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from teamhoi.train.checkpoint_index import read_index

pytestmark = pytest.mark.integration


def _teamhoi(*args, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "teamhoi.cli", *map(str, args)],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )


def _digest(folder: Path) -> str:
    """Every file's and link's path, mode and content under `folder`."""
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        h.update(f"{p.relative_to(folder)}|{p.lstat().st_mode}|".encode())
        if p.is_symlink():
            h.update(os.readlink(p).encode())
        elif p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def _train(*args, cwd: Path) -> subprocess.CompletedProcess:
    r = _teamhoi("train", "--single-process", "--preset", "smoke", "--iterations", "1", *args, cwd=cwd)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r


def test_a_run_is_never_overwritten_in_any_mode(tmp_path):
    _train(cwd=tmp_path)
    runs = tmp_path / "runs"
    assert os.readlink(runs / "latest") == "smoke"
    before = _digest(runs / "smoke")
    # No --output: the preset's folder holds a run, so a fresh numbered one is taken.
    second = _train(cwd=tmp_path)
    assert "output: runs/smoke holds an earlier run; this run writes to runs/smoke-2" in second.stdout
    assert os.readlink(runs / "latest") == "smoke-2" and (runs / "smoke-2" / "policy" / "ckpt_00000001.pt").is_file()
    assert _digest(runs / "smoke") == before
    held = "config.yaml, checkpoints.json, metrics.jsonl, policy/ckpt_00000001.pt, discriminator/ckpt_00000001.pt"
    for mode in ("--single-process", "--pipelined", "--local", "--cluster"):
        r = _teamhoi(
            "train",
            mode,
            "--preset",
            "smoke",
            "--output",
            "runs/smoke",
            "--set",
            "ppo.learning_rate=1e-5",
            cwd=tmp_path,
        )
        assert r.returncode == 2, (mode, r.stdout[-2000:], r.stderr[-2000:])
        assert r.stderr.strip().splitlines() == [
            f"teamhoi train: error: --output runs/smoke already holds a run ({held}): pass --resume to "
            "continue it, --force to replace it, or choose another --output (--debug for the traceback)"
        ], (mode, r.stderr)
        assert "train:" not in r.stdout and "redis" not in r.stdout, (mode, r.stdout)  # nothing started
        assert _digest(runs / "smoke") == before, mode
    # A curriculum's root holding a stage's run is refused the same way.
    shutil.copytree(runs / "smoke", tmp_path / "cur" / "stage1", symlinks=True)
    cur = _digest(tmp_path / "cur")
    for mode in ("--single-process", "--local"):
        r = _teamhoi("train", mode, "--curriculum", "paper", "--preset-scale", "smoke", "--output", "cur", cwd=tmp_path)
        assert r.returncode == 2 and "--output cur already holds a run (stage1/config.yaml, " in r.stderr, r.stderr
        assert _digest(tmp_path / "cur") == cur
    # --force replaces the run, said in one line; nothing of the old run is left to mix in.
    r = _train("--output", "runs/smoke", "--force", "--set", "ppo.learning_rate=1e-5", cwd=tmp_path)
    assert "--force: removed the earlier run in runs/smoke (config.yaml, checkpoints.json" in r.stdout
    assert "learning_rate: 1.0e-05" in (runs / "smoke" / "config.yaml").read_text()
    assert (runs / "smoke" / "metrics.jsonl").read_text().count("\n") == 1
    assert [(e.kind, e.iteration) for e in read_index(runs / "smoke").entries] == [("policy", 1), ("discriminator", 1)]
    # status of a finished run: its final checkpoint, exit 0
    r = _teamhoi("status", "--run", "runs/smoke", cwd=tmp_path)
    assert r.returncode == 0 and r.stdout.strip() == (
        "run runs/smoke (single-process): finished 1/1, final checkpoint runs/smoke/policy/ckpt_00000001.pt"
    ), r.stdout
    r = _teamhoi("train", "--single-process", "--output", "runs/none", "--resume", cwd=tmp_path)
    assert (
        r.returncode == 2
        and "--resume: the run folder 'runs/none' (--output) does not exist" in r.stderr
        and not (runs / "none").exists()
    )


def test_eval_out_refuses_an_earlier_evaluation(tmp_path):
    out = tmp_path / "tables"
    out.mkdir()
    (out / "tables.md").write_text("my earlier table\n")
    before = _digest(out)
    base = [
        "eval",
        "--random-policy",
        "--tables",
        "square",
        "--team-sizes",
        "2",
        "--episodes",
        "1",
        "--episode-length",
        "5",
        "--num-envs",
        "1",
        "--out",
        out,
        "--no-progress",
    ]
    r = _teamhoi(*base, cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"teamhoi eval: --out {out} already holds tables.md of an earlier evaluation: pass --force to replace "
        "them, --resume to finish that evaluation, or choose another --out"
    ], r.stderr
    assert _digest(out) == before
    r = _teamhoi(*base, "--force", cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (out / "tables.md").read_text() != "my earlier table\n" and (out / "tables.json").is_file()


def _interrupt(cmd: list[str], cwd: Path, after_row: int, sig: int, group: bool = False):
    """Start `cmd`, send `sig` once the console row of iteration `after_row` is printed
    (teamhoi.train.console: the row starts `<it>/<total> `); (exit code, output)."""
    p = subprocess.Popen(
        cmd,
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
        start_new_session=True,
    )
    lines = []
    try:
        for line in p.stdout:
            lines.append(line)
            if re.match(rf"{after_row}/\d+ ", line):
                break
        (os.killpg if group else os.kill)(p.pid, sig)
        rest, _ = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    return p.returncode, "".join(lines) + rest


@pytest.mark.parametrize("mode", ["--single-process", "--pipelined"])
def test_ctrl_c_and_sigterm_checkpoint_the_last_iteration_and_print_the_resume_command(tmp_path, mode):
    cmd = [
        sys.executable,
        "-m",
        "teamhoi.cli",
        "train",
        mode,
        "--preset",
        "smoke",
        "--iterations",
        "1000",
        "--output",
        "run",
        "--set",
        "checkpoint_interval=0",
    ]
    # a terminal's Ctrl-C reaches the whole process group (the pipelined sampler too)
    code, out = _interrupt(cmd, tmp_path, 1, signal.SIGINT, group=True)
    assert code == 130, out[-3000:]
    assert "Traceback" not in out, out[-3000:]
    m = re.search(r"^interrupted \(SIGINT\) after iteration (\d+)/1000: checkpoint (\S+)$", out, re.M)
    assert m, out[-3000:]
    done = int(m.group(1))
    index = read_index(tmp_path / "run")
    assert index.state == "interrupted" and [e.iteration for e in index.entries] == [done, done]
    assert m.group(2) == f"run/policy/ckpt_{done:08d}.pt" and (tmp_path / m.group(2)).is_file()
    assert (tmp_path / "run" / "metrics.jsonl").read_text().count("\n") == done  # nothing logged is lost
    resume = re.search(r"^resume with: (.+)$", out, re.M).group(1)
    assert resume == (
        f"teamhoi train {mode} --preset smoke --iterations 1000 --set checkpoint_interval=0 --output run --resume"
    )
    # The printed command continues the run; SIGTERM (docker stop, a scheduler) ends it as cleanly.
    argv = shlex.split(resume)
    code, out = _interrupt([sys.executable, "-m", "teamhoi.cli", *argv[1:]], tmp_path, done + 1, signal.SIGTERM)
    assert code == 143, out[-3000:]
    assert f"resumed from iteration {done} (run/policy/ckpt_{done:08d}.pt)" in out and "Traceback" not in out
    later = int(re.search(r"^interrupted \(SIGTERM\) after iteration (\d+)/1000", out, re.M).group(1))
    assert later > done and read_index(tmp_path / "run").newest("policy").iteration == later
    assert json.loads((tmp_path / "run" / "checkpoints.json").read_text())["mode"] == mode.lstrip("-")
