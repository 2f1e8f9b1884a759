"""A learner-group follower killed in any phase of its group rejoins (issue 38's chaos run:
a follower SIGKILLed while its learner's group re-formed was refused as "group full" at
every restart, 33 times, and the run stalled). Real processes over loopback: a Redis, the
learner service (`python -m services.learner`, learner.replicas=2 on a group address) and
its follower (`python -m services.learner --follow`) restarted on failure by a thread of
this test as compose's `restart: on-failure` does:

1. the group formed, the follower is SIGKILLed: the leader (the same process, serving on)
   drops it once its beat stood still for CLAIM_STALE_S and re-forms the group with its
   restart (epoch 1; before, the restart waited for rank 1 for ever);
2. the leader is SIGKILLed (what its next update's failure does): the follower finds it
   gone and exits 1, its restart waits for the leader's next incarnation;
3. that follower is SIGKILLed once it holds its rank in the re-forming group, before it is
   ready (it is building its learner): the leader frees the slot after CLAIM_STALE_S, the
   follower's restart takes it, the group forms and the learner serves;
4. SIGTERM ends the learner; its follower is stopped with exit 0 and not restarted.
"""

from __future__ import annotations

import copy
import datetime
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
from chunk_factory import _make_chunks

from services.update.learner_group import CLAIM_STALE_S, GroupLeader, LearnerGroupError
from services.update.learners import build_run_learners
from services.weights.redis_server import RedisServer, free_port
from services.wire.group_wire import MAC_HEX, group_key
from services.wire.grpc_util import LEARNER_SERVICE, check_health
from teamhoi.config import load_config
from teamhoi.train.core import PolicyLearning

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
PYTHON = str(REPO / ".venv" / "bin" / "python") if (REPO / ".venv" / "bin" / "python").exists() else sys.executable
TINY = [
    "envs.tables=[square]",
    "envs.envs_per_group=1",
    "envs.team_sizes=[1,2]",
    "ppo.horizon=4",
    "network.tokenizer_hidden=[16]",
    "network.ffn_dim=16",
    "network.num_layers=2",
    "network.head_hidden=[16]",
    "network.token_dim=16",
    "network.max_team_size=4",
    "torch_threads=1",
    "amp.enabled=false",
]
TOKEN = "rejoin-test-token"  # the run's one token: the group secret derives from it


class Restarted:
    """The follower under `restart: on-failure`: started again 1 s after a non-zero exit,
    each incarnation with its own log; stops restarting after an exit 0 or `stop()`."""

    def __init__(self, address: str, logs: Path):
        self.address, self.logs = address, logs
        self.procs: list[subprocess.Popen] = []
        self._halt = threading.Event()
        self._lock = threading.Lock()
        self._start()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def _start(self) -> None:
        env = dict(
            os.environ,
            OMP_NUM_THREADS="1",
            PYTHONUNBUFFERED="1",
            PYTHONPATH=str(REPO),
            TEAMHOI_LOG_LEVEL="WARNING",
            TEAMHOI_AUTH_TOKEN=TOKEN,
            TEAMHOI_GROUP_JOIN_TIMEOUT_S="600",
        )
        log = self.logs / f"follower-{len(self.procs)}.log"
        p = subprocess.Popen(
            [PYTHON, "-m", "services.learner", "--follow", self.address],
            cwd=REPO,
            env=env,
            stdout=open(log, "w"),
            stderr=subprocess.STDOUT,
        )
        with self._lock:
            self.procs.append(p)

    def _watch(self) -> None:
        while not self._halt.is_set():
            code = self.current.poll()
            if code == 0:
                return
            if code is not None:
                time.sleep(1.0)
                if not self._halt.is_set():
                    self._start()
            time.sleep(0.05)

    @property
    def current(self) -> subprocess.Popen:
        with self._lock:
            return self.procs[-1]

    def log(self, i: int = -1) -> str:
        return (self.logs / f"follower-{len(self.procs) - 1 if i == -1 else i}.log").read_text()

    def all_logs(self) -> str:
        return "".join(self.log(i) for i in range(len(self.procs)))

    def wait_for(self, text: str, timeout: float, refuse: str = "is full") -> subprocess.Popen:
        """Until the current incarnation's log says `text`; any incarnation saying `refuse` fails."""
        deadline = time.monotonic() + timeout
        while True:
            p = self.current
            logs = self.all_logs()
            assert refuse not in logs, f"a follower was refused ({refuse!r}):\n{logs[-4000:]}"
            if text in self.log():
                return p
            assert time.monotonic() < deadline, f"no follower said {text!r} within {timeout} s:\n{logs[-4000:]}"
            time.sleep(0.1)

    def stop(self) -> None:
        self._halt.set()
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait()


def _serving(address: str, leader: subprocess.Popen, log: Path, timeout: float) -> float:
    """Seconds until the learner answers SERVING (its group formed: it serves only then)."""
    t0 = time.monotonic()
    while True:
        assert leader.poll() is None, log.read_text()[-4000:]
        try:
            if check_health(address, LEARNER_SERVICE, timeout_s=2.0) == "SERVING":
                return time.monotonic() - t0
        except Exception:  # not listening yet
            pass
        assert time.monotonic() - t0 < timeout, (
            f"the learner did not serve within {timeout} s:\n" + (log.read_text()[-4000:])
        )
        time.sleep(0.5)


def _body(raw: bytes) -> dict:
    """A signed rendezvous value's JSON (read, not verified: the test is no group member)."""
    return json.loads(bytes(raw)[MAC_HEX + 1 :])


def _kill_once_it_holds_rank_1(group_port: int, follower: subprocess.Popen, timeout: float) -> bool:
    """SIGKILL `follower` as soon as the leader confirmed it rank 1; returns whether it was
    not ready yet (still building its learner) at that moment."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            store = dist.TCPStore("127.0.0.1", group_port, None, False, timeout=datetime.timedelta(seconds=30))
            break
        except Exception:  # the restarted leader does not listen yet
            assert time.monotonic() < deadline, "the restarted leader's rendezvous never listened"
            time.sleep(0.1)
    while True:
        if store.check(["group/claim/1", "group/rank/1"]):
            claim = _body(store.get("group/claim/1"))
            if (
                claim["where"].endswith(f"pid {follower.pid}")
                and claim["nonce"] == _body(store.get("group/rank/1"))["nonce"]
            ):
                not_ready = not store.check(["group/ready/1"])
                follower.kill()
                follower.wait()
                return not_ready
        assert follower.poll() is None, "the follower ended before it held rank 1"
        assert time.monotonic() < deadline, "the follower never held rank 1 in the restarted leader's group"
        time.sleep(0.005)


def test_a_follower_killed_in_any_phase_rejoins(tmp_path):
    port, metrics_port, group_port = free_port(), free_port(), free_port()
    address, group = f"127.0.0.1:{port}", f"127.0.0.1:{group_port}"
    with RedisServer() as redis:
        env = dict(
            os.environ,
            OMP_NUM_THREADS="1",
            PYTHONUNBUFFERED="1",
            PYTHONPATH=str(REPO),
            TEAMHOI_LOG_LEVEL="WARNING",
            TEAMHOI_REDIS_URL=redis.url,
            TEAMHOI_KEY_PREFIX="rejoin",
            TEAMHOI_LEARNER_ADDRESS=address,
            TEAMHOI_LEARNER_METRICS_PORT=str(metrics_port),
            TEAMHOI_METRICS_HOST="127.0.0.1",
            TEAMHOI_AUTH_TOKEN=TOKEN,
            TEAMHOI_NUM_ACTORS="1",
            # longer than this test waits: before issue 38's fix the leader waited it out
            TEAMHOI_GROUP_JOIN_TIMEOUT_S="600",
        )
        over = ["--set", "learner.replicas=2", "--set", f"learner.group_address={group}"]
        run_dir = tmp_path / "run"
        logs = tmp_path
        leaders: list[tuple[subprocess.Popen, Path]] = []

        def start_leader() -> subprocess.Popen:
            log = logs / f"learner-{len(leaders)}.log"
            p = subprocess.Popen(
                [PYTHON, "-m", "services.learner", "--preset", "smoke", "--output", str(run_dir)]
                + [a for o in TINY for a in ("--set", o)]
                + over,
                cwd=REPO,
                env=env,
                stdout=open(log, "w"),
                stderr=subprocess.STDOUT,
            )
            leaders.append((p, log))
            return p

        followers = Restarted(group, logs)
        try:
            first = start_leader()
            _serving(address, first, leaders[0][1], timeout=300)
            followers.wait_for("follower rank 1 of 2 joined", timeout=60)

            # 1. The group formed; the follower dies; the leader re-forms with its restart.
            followers.current.kill()
            followers.wait_for("from 127.0.0.1 (epoch 1)", timeout=240)
            assert first.poll() is None and _serving(address, first, leaders[0][1], timeout=10) < 10
            text = leaders[0][1].read_text()
            assert f"for {CLAIM_STALE_S:.0f} s after the group formed" in text, text[-3000:]

            # 2. The leader dies: the follower exits 1 and its restart waits for the next leader.
            first.kill()
            first.wait()
            deadline = time.monotonic() + 60
            while len(followers.procs) < 3:
                assert time.monotonic() < deadline, followers.all_logs()[-3000:]
                time.sleep(0.1)
            waiting = followers.current
            second = start_leader()

            # 3. Killed while the restarted leader's group forms (rank 1 confirmed, learner not
            # built yet): the leader frees the slot, the follower's restart joins.
            assert _kill_once_it_holds_rank_1(group_port, waiting, timeout=180)
            took = _serving(address, second, leaders[1][1], timeout=240)
            assert took < 200, took
            joined = followers.wait_for("follower rank 1 of 2 joined", timeout=60)
            assert joined is not waiting
            text = leaders[1][1].read_text()
            assert (
                f"rank 1's follower on {os.uname().nodename} (127.0.0.1) pid {waiting.pid} stopped beating" in text
            ), text[-3000:]
            assert f"for {CLAIM_STALE_S:.0f} s before the group formed" in text, text[-3000:]

            # 4. An operator's stop: the follower is stopped (exit 0), not restarted.
            second.send_signal(signal.SIGTERM)
            assert second.wait(timeout=120) == 0, leaders[1][1].read_text()[-3000:]
            assert joined.wait(timeout=60) == 0, followers.log()[-3000:]
            assert "stopped by the leader" in followers.log()
        finally:
            followers.stop()
            for p, _ in leaders:
                if p.poll() is None:
                    p.kill()
                    p.wait()
    assert "is full" not in followers.all_logs()
    assert len(followers.procs) == 4, [p.returncode for p in followers.procs]  # killed twice, lost its leader once


def test_a_formed_group_reforms_with_the_restart_of_a_killed_follower(tmp_path):
    """Issue 38's stall: a follower killed after its group formed left rank 1 to its dead
    incarnation, and its restart waited for the slot for ever. The leader (GroupLeader in
    this process, the smoke preset's PPO learner, learner.replicas=2 on loopback) now drops
    the follower whose beat stood still and re-forms the group with its restart:

    1. killed between two updates (the service waits for a round): the leader re-forms by
       itself (epoch 1); the next update runs on the new follower, which got the full state;
    2. killed just before an update: the update fails naming the rank, `recover` re-forms
       (epoch 2), and the update made again from the state before it succeeds.
    Every update's statistics equal one learner's on the same chunks (the group's update is
    the single learner's, test_learner_group_nodes.py)."""
    torch.set_num_threads(1)
    group = f"127.0.0.1:{free_port()}"
    cfg = load_config(
        "smoke",
        None,
        ["train.torch_threads=1", "amp.enabled=false", f"learner.group_address={group}", "learner.replicas=2"],
    )
    built = build_run_learners(cfg)
    chunks = _make_chunks(built.ppo.model, team_sizes=(1, 2, 2, 1), T=8, E=3, seed=5)
    one = copy.deepcopy(built.ppo)  # the one-learner reference: the same start, no group
    followers = Restarted(group, tmp_path)
    leader = None
    try:
        leader = GroupLeader(built.ppo, "ppo", 2, cfg, timeout_s=60.0, address=group, secret=group_key(TOKEN))
        learning = PolicyLearning(leader)
        stats = [leader.update(chunks)]
        first = followers.current

        # 1. Killed while no update runs: re-formed by the leader alone, with the restart.
        first.kill()
        first.wait()
        second = followers.wait_for("from 127.0.0.1 (epoch 1)", timeout=240)
        assert second is not first and leader.epoch == 1
        stats.append(leader.update(chunks))

        # 2. Killed just before an update: that update fails; recover re-forms; made again.
        snap = learning.snapshot()
        second.kill()
        second.wait()
        with pytest.raises(LearnerGroupError, match="follower rank 1 .* stopped"):
            leader.update(chunks)
        assert leader.recover()
        assert leader.epoch == 2
        learning.restore(snap)
        stats.append(leader.update(chunks))
        third = followers.current
        assert third is not second and "(epoch 2)" in followers.log()

        ref = [one.update(chunks) for _ in stats]
        for a, b in zip(stats, ref):
            assert a.samples == b.samples and a.minibatches == b.minibatches
            for name in ("policy_loss", "value_loss", "approx_kl", "grad_norm"):
                assert getattr(a, name) == pytest.approx(getattr(b, name), rel=1e-3, abs=1e-6), name
        leader.close()
        assert third.wait(timeout=60) == 0, followers.log()[-3000:]
        assert "stopped by the leader" in followers.log()
    finally:
        followers.stop()
        if leader is not None and leader._broken is None and not leader._closing.is_set():
            leader.close(stop_followers=False)
    assert "is full" not in followers.all_logs()
    assert len(followers.procs) == 3, [p.returncode for p in followers.procs]
