"""The compose layout on one machine: a redis-server, `python -m services.learner` and
`python -m services.discriminator` as their own processes (addresses from the environment,
as in a container), and `teamhoi train --cluster` with TEAMHOI_EXTERNAL_SERVICES=1 that only
starts actors and watches the services through their Status RPC."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from services.weights.redis_server import RedisServer, free_port

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]


def test_cluster_mode_with_external_services(tmp_path):
    with RedisServer() as redis:
        env = dict(
            os.environ,
            PYTHONUNBUFFERED="1",
            TEAMHOI_REDIS_URL=redis.url,
            TEAMHOI_LEARNER_ADDRESS=f"127.0.0.1:{free_port()}",
            TEAMHOI_DISCRIMINATOR_ADDRESS=f"127.0.0.1:{free_port()}",
            TEAMHOI_LEARNER_METRICS_PORT="0",
            TEAMHOI_DISCRIMINATOR_METRICS_PORT="0",
            TEAMHOI_METRICS_HOST="127.0.0.1",
            TEAMHOI_AUTH_TOKEN="cluster-test-token",
        )
        common = [
            "--preset",
            "smoke",
            "--set",
            "torch_threads=1",
            "--set",
            "iterations=2",
            "--output",
            str(tmp_path / "run"),
        ]
        services = [
            subprocess.Popen(
                [sys.executable, "-m", f"services.{kind}", *common],
                cwd=REPO,
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
            )
            for kind in ("learner", "discriminator")
        ]
        try:
            launcher = subprocess.run(
                [sys.executable, "-m", "teamhoi.cli", "train", "--cluster", *common],
                cwd=REPO,
                env=dict(env, TEAMHOI_EXTERNAL_SERVICES="1", TEAMHOI_RAY_ADDRESS=""),
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                timeout=240,
            )
        finally:
            for p in services:
                p.send_signal(signal.SIGTERM)
            outs = [p.communicate(timeout=60)[0] for p in services]
        assert launcher.returncode == 0, launcher.stdout[-3000:]
        last = launcher.stdout.strip().splitlines()[-1]
        assert re.fullmatch(r"done: iterations=2 samples=\d+ policy_version=2 discriminator_version=2", last), last
        assert "mode=cluster" in launcher.stdout
        for p, out in zip(services, outs):
            assert p.returncode == 0, out[-3000:]
            assert "serving on 127.0.0.1:" in out
        assert (tmp_path / "run" / "policy").is_dir()  # the learner process checkpointed its final update
