"""A local run's Ray has a token of its own (issue 32 item 5): `start_ray` of local mode turns
Ray's token authentication on with a per-run token in the environment, so the user's shared
~/.ray/auth_token (which Ray 2.60 otherwise reads, or creates, for every local cluster) is
neither used nor written. A real local Ray: a driver with the shared token or a wrong one is
refused, one with the run's token joins; the supervised services' environment carries no
Ray token."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]

SCRIPT = r"""
import json, os, subprocess, sys
from services.run.launcher import start_ray
from services.wire.settings import ServiceSettings
from services.run.supervisor import service_environment
import ray

start_ray(ServiceSettings(), 1)
token = os.environ["RAY_AUTH_TOKEN"]

@ray.remote
def worker_has_the_token():
    return os.environ.get("RAY_AUTH_TOKEN") == token

out = {"task": ray.get(worker_has_the_token.remote()), "token": token, "joins": {},
       "service_env": sorted(k for k in service_environment(ServiceSettings(), "learner", 1) if k.startswith("RAY_AUTH"))}
gcs = ray.get_runtime_context().gcs_address
join = "import ray, sys; ray.init(address=sys.argv[1]); print('JOINED')"
for name, extra in (("shared", {}), ("wrong", {"RAY_AUTH_TOKEN": "not-the-token"}), ("run", {"RAY_AUTH_TOKEN": token})):
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH_TOKEN")}
    env.update(extra)
    p = subprocess.run([sys.executable, "-c", join, gcs], env=env, capture_output=True, text=True, timeout=300)
    out["joins"][name] = p.returncode == 0 and "JOINED" in p.stdout
ray.shutdown()
print("RESULT " + json.dumps(out))
"""


def test_local_ray_uses_a_token_of_its_own_run(tmp_path):
    home = tmp_path / "home"
    (home / ".ray").mkdir(parents=True)
    shared = home / ".ray" / "auth_token"
    shared.write_text("the-users-shared-ray-token")
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")}
    env.update(HOME=str(home), PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    runs = []
    for _ in range(2):
        p = subprocess.run(
            [sys.executable, "-c", SCRIPT], cwd=REPO, env=env, capture_output=True, text=True, timeout=600
        )
        lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
        assert p.returncode == 0 and lines, p.stdout[-2000:] + p.stderr[-3000:]
        runs.append(json.loads(lines[0][7:]))
    for out in runs:
        assert out["task"] is True  # the workers run with the run's token
        assert out["joins"] == {"shared": False, "wrong": False, "run": True}, out["joins"]
        assert out["service_env"] == [], out["service_env"]
    assert runs[0]["token"] != runs[1]["token"]  # per run
    assert shared.read_text() == "the-users-shared-ray-token"  # neither used nor rewritten
    assert sorted(p.name for p in (home / ".ray").iterdir()) == ["auth_token"]
