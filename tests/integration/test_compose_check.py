"""docker-compose.yml for real (issue 38): deploy/compose-check.sh builds the images where no
registry is reachable, runs the compose file on a Docker engine (installed and started when
absent), trains a short smoke run (a learner group of 2 across containers, the follower taking its
chunks from the actors itself) to the launcher's exit 0, asks the compose Prometheus for
every Grafana panel query, and removes everything: containers, networks, volumes, the dockerd
it started and its data root. Skipped only where no engine can be had (not root, no apt-get),
with the script's reason."""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
LAST = re.compile(
    r"compose: containers=(\d+) iterations=(\d+) panels with data=(\d+)/(\d+) image MB=(\d+)"
    r"(?: kills=(\d+) redone updates=(\d+))?"
)


def _check(tmp_path: Path, *args: str, timeout: float, **env: str) -> tuple[re.Match, str]:
    scratch = tmp_path / "scratch"  # the engine's data root and the run's files, all removed at the end
    r = subprocess.run(
        ["bash", "deploy/compose-check.sh", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=dict(os.environ, TEAMHOI_DOCKER_SCRATCH=str(scratch), **env),
    )
    out = r.stdout + r.stderr
    if r.returncode == 3:
        pytest.skip(r.stderr.strip().splitlines()[-1])
    # stdout has the check's own lines (the FAILED ones); stderr the builds' pip and apt chatter
    assert r.returncode == 0, r.stdout[-6000:] + "\n--- stderr (tail) ---\n" + r.stderr[-2000:]
    m = LAST.fullmatch(r.stdout.strip().splitlines()[-1])
    assert m, out[-3000:]
    # The figures for the record (pytest -rP shows them): build times, image size, the last line.
    print(
        "\n".join(
            line
            for line in out.splitlines()
            if line.startswith(("images: ", "compose: chaos: kills", "compose-check: "))
        )
    )
    print(r.stdout.strip().splitlines()[-1])
    # Nothing left behind: no data root, no run folder, no secrets, no container of the project.
    assert not scratch.exists() or not any(scratch.iterdir()), list(scratch.iterdir())
    project = re.search(r"project (teamhoi-check-\d+)", out).group(1)
    if "the dockerd it started" not in out:  # a daemon that was here: it must hold nothing of the run
        ps = subprocess.run(
            ["docker", "ps", "-aq", "--filter", f"label=com.docker.compose.project={project}"],
            capture_output=True,
            text=True,
        )
        assert ps.stdout.strip() == ""
    return m, out


@pytest.mark.slow
def test_compose_check_trains_to_the_end_and_every_panel_has_data(tmp_path):
    m, out = _check(tmp_path, timeout=3600)
    containers, iterations, with_data, panels, mb = map(int, m.groups()[:5])
    # redis, prometheus, ray-head, 2 ray-workers, learner, its learner-replica, discriminator, launcher
    assert containers == 9 and iterations == 60, out[-3000:]
    # the replica's own chunk ingress took chunks from the actors, over TLS (compose_check.py)
    assert re.search(
        r"learner-replica[-_]1: chunk ingress on \S+ \(TLS, the learner's certificate; \d+ incarnations\), "
        r"took [1-9]\d* chunks",
        out,
    ), out[-3000:]
    assert with_data == panels > 30
    assert 0 < mb < 5000  # the CPU image; the CUDA build of torch makes it ~7 GB
    assert re.search(r"learner[-_]1 exited 0, restarts 0; final checkpoint ckpt_00000060\.pt", out)
    assert "secrets found in the containers' logs: 0 []" in out


@pytest.mark.manual  # kept out of CI: a >= 10-minute run with a SIGKILL every 90 s (figures in docs/reliability.md)
def test_compose_check_chaos_every_service_comes_back(tmp_path):
    m, out = _check(tmp_path, "--chaos", timeout=7200)
    containers, iterations, with_data, panels, mb, kills, redone = map(int, m.groups())
    assert kills >= 5 and with_data == panels, out[-3000:]
    hits = int(re.search(r"learner/discriminator hits (\d+)", out).group(1))
    # goal (issue 38): at most one checkpoint interval of updates redone per learner/discriminator kill
    interval = 2  # the smoke preset's checkpoint_interval (teamhoi/config.py), the check's preset
    assert redone <= hits * interval, out[-3000:]
