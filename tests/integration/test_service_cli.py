"""`teamhoi train --local` as a user runs it: a subprocess that starts its own Ray,
redis-server and services, exits 0 with the trainer's `done:` line, and on Ctrl-C (SIGINT to
its whole process group, as a terminal sends it) stops everything and exits 130."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]


def _start(tmp_path, iterations, *extra):
    cmd = [sys.executable, "-m", "teamhoi.cli", "train", "--local", "--preset", "smoke",
           "--iterations", str(iterations), "--output", str(tmp_path / "run"), "--set", "torch_threads=1", *extra]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                            start_new_session=True)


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
    assert set(jobs) == {"teamhoi-learner", "teamhoi-discriminator", "teamhoi-actor"} and len(jobs["teamhoi-actor"]) == 2
    # services.json (docs/reliability.md): where each part lives; secrets never written or printed.
    where = json.loads((tmp_path / "run" / "services.json").read_text())
    # the services are their own processes (the supervisor's children), incarnation 0: none died
    assert where["learner"]["address"].startswith("127.0.0.1:") and where["learner"]["pid"] not in (None, p.pid)
    assert where["learner"]["incarnation"] == 0 and where["discriminator"]["incarnation"] == 0
    assert where["discriminator"]["pid"] not in (None, p.pid, where["learner"]["pid"])
    assert oct((tmp_path / "run" / ".auth_token").stat().st_mode & 0o777) == "0o600"
    assert where["discriminator"]["metrics_port"] > 0 and where["redis"]["password_required"] is True
    assert where["redis"]["url"].startswith("redis://:***@127.0.0.1:") and "redis=redis://:***@127.0.0.1:" in out
    # --resume continues from the final checkpoints of both services.
    p = _start(tmp_path, 3, "--resume")
    out, _ = p.communicate(timeout=240)
    assert p.returncode == 0, out[-3000:]
    assert "resumed from iteration 2" in out
    last = out.strip().splitlines()[-1]
    assert re.fullmatch(r"done: iterations=3 samples=\d+ policy_version=3 discriminator_version=3", last), last
    assert (tmp_path / "run" / "metrics.jsonl").read_text().count("\n") == 3


def test_ctrl_c_stops_everything(tmp_path):
    p = _start(tmp_path, iterations=1000)
    lines, redis_port = [], None
    deadline = time.monotonic() + 180
    try:
        for line in p.stdout:
            lines.append(line)
            m = re.search(r"redis=redis://:\*\*\*@127\.0\.0\.1:(\d+)/", line)  # password masked
            if m:
                redis_port = int(m.group(1))
            if re.match(r"1/\d+ ", line):  # the first console row (teamhoi.train.console)
                break
            assert time.monotonic() < deadline, "no iteration within 180 s"
        assert redis_port is not None and _port_open(redis_port)
        # `teamhoi status --run DIR`: addresses from services.json, the local run's token file
        env = {k: v for k, v in os.environ.items() if not k.startswith("TEAMHOI_AUTH_TOKEN")}
        status = subprocess.run([sys.executable, "-m", "teamhoi.cli", "status", "--run", str(tmp_path / "run"),
                                 "--interval", "0.5"], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
        assert status.returncode == 0, status.stdout + status.stderr
        assert re.search(r"^learner: pid \d+, incarnation 0, 127\.0\.0\.1:\d+$", status.stdout, re.M), status.stdout
        assert re.search(r"^learner 127\.0\.0\.1:\d+: healthy", status.stdout, re.M), status.stdout
        assert re.search(r"^discriminator 127\.0\.0\.1:\d+: healthy", status.stdout, re.M), status.stdout
        os.killpg(p.pid, signal.SIGINT)
        rest, _ = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    out = "".join(lines) + rest
    assert p.returncode == 130, out[-3000:]
    assert "interrupted: stopping" in out and re.search(r"^done: iterations=\d+", out, re.M)
    assert not _port_open(redis_port)  # the private redis-server is gone
