"""deploy/cluster-in-a-box.sh for real: the compose topology as eight network-namespace
hosts (Redis, Ray head, two Ray workers, learner, discriminator, launcher, Prometheus), a
short smoke training to its end, every dashboard query against the real Prometheus."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
LAST = re.compile(r"cluster: nodes=(\d+) actors=(\d+) iterations=(\d+) panels with data=(\d+)/(\d+)")


def _run(*args: str, timeout: float = 900, **env: str) -> subprocess.CompletedProcess:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("cluster-in-a-box needs root and iproute2 (network namespaces)")
    return subprocess.run(["bash", "deploy/cluster-in-a-box.sh", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env=dict(os.environ, TEAMHOI_BOX_DISCARD="1", **env))


def _no_leftovers(out: str) -> None:
    prefix = re.search(r"bridge (thb\d+)br", out).group(1)
    assert prefix not in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert prefix not in subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout
    assert not list(Path("/etc/netns").glob(f"{prefix}-*"))


def test_cluster_in_a_box_trains_to_the_end_and_every_panel_has_data():
    r = _run()
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-6000:]
    last = r.stdout.strip().splitlines()[-1]
    m = LAST.fullmatch(last)
    assert m, last
    nodes, actors, iterations, with_data, panels = map(int, m.groups())
    assert nodes == 2 and actors == 2 and iterations == 60  # 2 workers x TEAMHOI_WORKER_CPUS=1, the script's figures
    assert with_data == panels > 30
    assert "learner exited 0; final checkpoint ckpt_00000060.pt" in out
    assert "discriminator exited 0; final checkpoint ckpt_00000060.pt" in out
    assert re.search(r"box: status\| learner learner:50051: healthy, version \d+", out), out[-4000:]
    assert re.search(r"box: status\|   groups: actor-\d: n1/square, n2/square", out)
    # Redis on TLS only with the ACL file; the box drew the secrets with deploy/make-certs.sh and
    # found none of them in any host's log nor in the console (docs/reliability.md)
    assert re.search(r"box: redis .*--port 0 --tls-port 6379 .*--aclfile /run/secrets/redis_users_acl", out)
    assert "box: secrets found in the hosts' logs and the console: 0 []" in out
    _no_leftovers(out)


@pytest.mark.manual  # kept out of CI: a 120-iteration soak of the eight-namespace cluster on top of the run above
def test_cluster_in_a_box_survives_a_killed_worker():
    r = _run("--kill-worker")
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-6000:]
    m = LAST.fullmatch(r.stdout.strip().splitlines()[-1])
    assert m and int(m.group(1)) == 2 and int(m.group(3)) == 120 and m.group(4) == m.group(5), out[-3000:]
    assert re.search(r"restarted on the other worker: \['actor-\d'\]", out)
    assert re.search(r"actor-\d ran on ray-worker-1 -> ray-worker-2", out)
    _no_leftovers(out)


@pytest.mark.manual  # kept out of CI: a third full box run (about 2.5 min here) on top of the one above
def test_cluster_in_a_box_with_learner_groups_on_follower_hosts():
    """TEAMHOI_*_FOLLOWERS=1: the compose learner-replica and discriminator-replica, each on a
    host of its own, join their leaders' groups by compose name (K = 2 each); the run trains
    to its end and every follower is stopped by its leader (exit 0)."""
    r = _run(TEAMHOI_LEARNER_FOLLOWERS="1", TEAMHOI_DISCRIMINATOR_FOLLOWERS="1", TEAMHOI_ITERATIONS="20")
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-6000:]
    assert "box: 10 hosts" in out
    for replica, leader in (("learner-replica-1", "learner:29500"), ("discriminator-replica-1", "discriminator:29501")):
        assert re.search(rf"box: {replica} exited 0; joined as \('1', '2', '{leader}', '10\.213\.0\.\d+'\)", out), \
            out[-4000:]
    assert "learner exited 0; final checkpoint ckpt_00000020.pt" in out
    _no_leftovers(out)
