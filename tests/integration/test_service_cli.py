"""`teamhoi train --local` as a user runs it: a subprocess that starts its own Ray,
redis-server and services, exits 0 with the trainer's `done:` line, and on Ctrl-C (SIGINT to
its whole process group, as a terminal sends it) stops everything and exits 130."""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]


def _start(tmp_path, iterations, *extra):
    cmd = [
        sys.executable,
        "-m",
        "teamhoi.cli",
        "train",
        "--local",
        "--preset",
        "smoke",
        "--iterations",
        str(iterations),
        "--output",
        str(tmp_path / "run"),
        "--set",
        "torch_threads=1",
        *extra,
    ]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True
    )


def _teamhoi(*args) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("TEAMHOI_AUTH_TOKEN")}
    return subprocess.run(
        [sys.executable, "-m", "teamhoi.cli", *map(str, args)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def _digest(folder: Path) -> str:
    """Every file's path, mode and content under `folder`."""
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        h.update(f"{p.relative_to(folder)}|{p.lstat().st_mode}|".encode())
        if p.is_file() and not p.is_symlink():
            h.update(p.read_bytes())
    return h.hexdigest()


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def test_train_local_smoke_exits_zero_and_resumes(tmp_path):
    p = _start(tmp_path, iterations=2)
    out, _ = p.communicate(timeout=240)
    assert p.returncode == 0, out[-3000:]
    last = out.strip().splitlines()[-1]
    assert re.fullmatch(r"done: iterations=2 samples=\d+ policy_version=2 discriminator_version=2", last), last
    assert (tmp_path / "run" / "metrics.jsonl").read_text().count("\n") == 2
    targets = json.loads((tmp_path / "run" / "prometheus_targets.json").read_text())
    jobs = {g["labels"]["job"]: g["targets"] for g in targets}
    # the two actors share this machine: one endpoint serves both (services/wire/node_metrics.py)
    assert (
        set(jobs) == {"teamhoi-learner", "teamhoi-discriminator", "teamhoi-actor"} and len(jobs["teamhoi-actor"]) == 1
    )
    # services.json (docs/reliability.md): where each part lives; secrets never written or printed.
    where = json.loads((tmp_path / "run" / "services.json").read_text())
    # the services are their own processes (the supervisor's children), incarnation 0: none died
    assert where["learner"]["address"].startswith("127.0.0.1:") and where["learner"]["pid"] not in (None, p.pid)
    assert where["learner"]["incarnation"] == 0 and where["discriminator"]["incarnation"] == 0
    assert where["discriminator"]["pid"] not in (None, p.pid, where["learner"]["pid"])
    assert oct((tmp_path / "run" / ".auth_token").stat().st_mode & 0o777) == "0o600"
    assert where["discriminator"]["metrics_port"] > 0 and where["redis"]["password_required"] is True
    assert where["redis"]["url"].startswith("redis://:***@127.0.0.1:") and "redis=redis://:***@127.0.0.1:" in out
    # A finished run: `status --run` reports it from the checkpoint index, no service to ask.
    status = _teamhoi("status", "--run", tmp_path / "run")
    assert status.returncode == 0 and status.stdout.strip() == (
        f"run {tmp_path / 'run'} (local): finished 2/2, final checkpoint {tmp_path / 'run/policy/ckpt_00000002.pt'}"
    ), status.stdout + status.stderr
    # `eval --checkpoint RUN` finds the learner service's checkpoint of a local run (the one layout).
    ev = _teamhoi(
        "eval",
        "--checkpoint",
        tmp_path / "run",
        "--tables",
        "square",
        "--team-sizes",
        "1",
        "--episodes",
        "1",
        "--episode-length",
        "5",
        "--num-envs",
        "1",
        "--no-progress",
    )
    assert ev.returncode == 0 and "run/policy/ckpt_00000002.pt" in ev.stdout, ev.stdout[-2000:] + ev.stderr[-2000:]
    # The same command again is refused before Ray or Redis start, and nothing is rewritten.
    before = _digest(tmp_path / "run")
    p = _start(tmp_path, 2, "--set", "ppo.learning_rate=1e-5")
    out, _ = p.communicate(timeout=240)
    assert p.returncode == 2 and f"--output {tmp_path / 'run'} already holds a run (config.yaml, " in out, out[-2000:]
    assert "policy/ckpt_00000002.pt, discriminator/ckpt_00000002.pt): pass --resume" in out and "redis" not in out
    assert _digest(tmp_path / "run") == before
    # --resume continues from the final checkpoints of both services.
    p = _start(tmp_path, 3, "--resume")
    out, _ = p.communicate(timeout=240)
    assert p.returncode == 0, out[-3000:]
    assert "resumed from iteration 2" in out
    last = out.strip().splitlines()[-1]
    assert re.fullmatch(r"done: iterations=3 samples=\d+ policy_version=3 discriminator_version=3", last), last
    assert (tmp_path / "run" / "metrics.jsonl").read_text().count("\n") == 3


def _wait_for_iteration(p, lines: list[str]) -> int | None:
    """Read the launcher's output up to its first iteration line; the private Redis's port."""
    redis_port = None
    for line in p.stdout:
        lines.append(line)
        m = re.search(r"redis=redis://:\*\*\*@127\.0\.0\.1:(\d+)/", line)  # password masked
        if m:
            redis_port = int(m.group(1))
        if re.match(r"1/\d+ ", line):  # the first console row (teamhoi.train.console)
            return redis_port
    raise AssertionError("the launcher ended before its first iteration:\n" + "".join(lines)[-3000:])


def _assert_stopped(tree, out: str, code: int, signal_name: str, run_dir: Path) -> None:
    """Bounds on state, not on time: every process the run had started is gone, the newest
    learner checkpoint is listed and on disk, the command that resumes the run is printed."""
    from teamhoi.train.checkpoint_index import read_index

    left = [(p.name, p.pid) for p in tree if p.alive()]
    assert not left, f"left running: {left}\n{out[-3000:]}"
    assert {"redis-server", "raylet", "gcs_server"} <= {p.name for p in tree}  # the tree was seen whole
    assert f"interrupted ({signal_name})" in out and "Traceback" not in out, out[-3000:]
    index = read_index(run_dir)
    newest = index.newest("policy")
    assert index.state == "interrupted" and newest is not None and newest.path.is_file()
    assert re.search(
        rf"^resume with: teamhoi train --local .*--output {re.escape(str(run_dir))} --resume$", out, re.M
    ), out[-3000:]


def test_ctrl_c_stops_everything(tmp_path):
    """SIGINT to the launcher's process group (a terminal's Ctrl-C): exit 130, and every process
    the run started (Ray with its agents, the redis-server, the services) is gone."""
    from services.run.shutdown import descendants

    p = _start(tmp_path, iterations=1000)
    lines: list[str] = []
    try:
        redis_port = _wait_for_iteration(p, lines)
        assert redis_port is not None and _port_open(redis_port)
        # `teamhoi status --run DIR`: addresses from services.json, the local run's token file
        env = {k: v for k, v in os.environ.items() if not k.startswith("TEAMHOI_AUTH_TOKEN")}
        status = subprocess.run(
            [sys.executable, "-m", "teamhoi.cli", "status", "--run", str(tmp_path / "run"), "--interval", "0.5"],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert status.returncode == 0, status.stdout + status.stderr
        assert re.search(r"^run .* \(local\): running, newest checkpoint", status.stdout, re.M), status.stdout
        assert re.search(r"^learner: pid \d+, incarnation 0, 127\.0\.0\.1:\d+$", status.stdout, re.M), status.stdout
        assert re.search(r"^learner 127\.0\.0\.1:\d+: healthy", status.stdout, re.M), status.stdout
        assert re.search(r"^discriminator 127\.0\.0\.1:\d+: healthy", status.stdout, re.M), status.stdout
        tree = descendants(p.pid)
        os.killpg(p.pid, signal.SIGINT)
        # generous: the launcher's own bound (services.run.shutdown.HARD_STOP_S) is what holds
        rest, _ = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    out = "".join(lines) + rest
    assert p.returncode == 130, out[-3000:]
    assert "interrupted (SIGINT): stopping" in out and re.search(r"^done: iterations=\d+", out, re.M)
    assert not _port_open(redis_port)  # the private redis-server is gone
    _assert_stopped(tree, out, p.returncode, "SIGINT", tmp_path / "run")


def test_sigterm_to_the_launcher_stops_everything_even_with_redis_hung(tmp_path):
    """SIGTERM to the launcher's pid only (docker stop, a scheduler, `timeout`) while its
    redis-server does not answer (SIGSTOP): exit 143, nothing left running."""
    from services.run.shutdown import descendants

    p = _start(tmp_path, 1000, "--set", "checkpoint_interval=1")  # a checkpoint by the first iteration line
    lines: list[str] = []
    try:
        _wait_for_iteration(p, lines)
        tree = descendants(p.pid)
        redis = next(x for x in tree if x.name == "redis-server")
        os.kill(redis.pid, signal.SIGSTOP)
        os.kill(p.pid, signal.SIGTERM)
        rest, _ = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    out = "".join(lines) + rest
    assert p.returncode == 143, out[-3000:]
    _assert_stopped(tree, out, p.returncode, "SIGTERM", tmp_path / "run")
