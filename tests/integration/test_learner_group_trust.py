"""The learner group trusts no one who lacks the run's secret (issue 32 item 1;
docs/reliability.md "Learner group rendezvous"). Real processes, a real TCPStore and gloo:

- an outsider connected to the rendezvous plants a pickle in `group/config`, bumps
  `group/next_rank` (the old rank counter), fills the first rank slot and its confirmation
  with junk, and declares messages of 10^15 bytes and pickled frames under `msg/1/0`: the
  pickle runs nothing (its marker file stays absent), a follower refuses the config and
  says why, a joiner without a secret and one with a wrong one are refused and named, the
  genuine follower still takes rank 1, refuses the planted frames without allocating, and
  the group updates and stops as usual;
- the listening sockets of a local group (leader and follower processes, read from
  /proc/PID/net/tcp{,6} by the sockets' inodes, services.run.proc_net; not from any
  address in a file) are all on loopback, the rendezvous's among them.
"""

from __future__ import annotations

import datetime
import ipaddress
import logging
import os
import pickle
import secrets
import subprocess
import sys
import threading
import time
from pathlib import Path

import torch.distributed as dist
from chunk_factory import _make_chunks

from services.run.proc_net import listening_sockets
from services.update.learner_group import GroupLeader
from services.update.learners import build_run_learners
from services.weights.redis_server import free_port
from services.wire.group_wire import group_key
from teamhoi.config import load_config

REPO = Path(__file__).resolve().parents[2]
PYTHON = str(REPO / ".venv" / "bin" / "python") if (REPO / ".venv" / "bin" / "python").exists() else sys.executable
OVERRIDES = ["train.torch_threads=1", "amp.enabled=false"]


class _Planted:
    """What an attacker stores: unpickling it would create the marker file."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


def _follower(address: str, log: Path, token: str | None) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("TEAMHOI_AUTH_TOKEN")}
    env.update(
        OMP_NUM_THREADS="1",
        TEAMHOI_LOG_LEVEL="WARNING",
        PYTHONUNBUFFERED="1",
        TEAMHOI_GROUP_JOIN_TIMEOUT_S="120",
        PYTHONPATH=str(REPO),
    )
    if token is not None:
        env["TEAMHOI_AUTH_TOKEN"] = token
    return subprocess.Popen(
        [PYTHON, "-m", "services.learner", "--follow", address],
        cwd=REPO,
        env=env,
        stdout=open(log, "w"),
        stderr=subprocess.STDOUT,
    )


def _ended(p: subprocess.Popen, log: Path, timeout: float = 180) -> int:
    try:
        return p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        raise AssertionError(f"{log.name} did not end within {timeout} s:\n{log.read_text()[-3000:]}") from None


def _outsider(port: int) -> dist.TCPStore:
    """A plain TCPStore client: what anyone who reaches the port can do."""
    deadline = time.monotonic() + 120
    while True:
        try:
            return dist.TCPStore("127.0.0.1", port, None, False, timeout=datetime.timedelta(seconds=30))
        except Exception:  # not listening yet
            assert time.monotonic() < deadline, "the leader's rendezvous never listened"
            time.sleep(0.2)


def _consumed(store: dist.TCPStore, key: str) -> None:
    """Until the follower has read and deleted `key` (a bounded number of checks)."""
    for _ in range(2400):
        if not store.check([key]):
            return
        time.sleep(0.05)
    raise AssertionError(f"the follower never consumed {key}")


def test_outsiders_of_the_rendezvous_run_nothing_fill_no_rank_and_feed_nothing(tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="services.update.learner_group")
    token = secrets.token_urlsafe(32)
    port = free_port()
    address = f"127.0.0.1:{port}"
    cfg = load_config("smoke", None, OVERRIDES + [f"learner.group_address={address}", "learner.replicas=2"])
    built = build_run_learners(cfg)
    chunks = _make_chunks(built.ppo.model, team_sizes=(1, 2, 2, 1), T=8, E=3, seed=5)
    made: dict = {}

    def lead():
        try:
            made["leader"] = GroupLeader(
                built.ppo, "ppo", 2, cfg, timeout_s=60.0, address=address, join_timeout_s=240.0, secret=group_key(token)
            )
        except Exception as exc:  # reported by the assertion below
            made["error"] = exc

    leader_thread = threading.Thread(target=lead, daemon=True)
    leader_thread.start()
    outsider = _outsider(port)
    outsider.wait(["group/config"])
    genuine = outsider.get("group/config")
    marker = tmp_path / "pickle-ran"
    outsider.set("group/config", pickle.dumps(_Planted(str(marker))))
    outsider.add("group/next_rank", 10**6)  # the old rank counter: "group full" for everyone after
    outsider.set("group/claim/1", b'{"rank":1,"nonce":"x","where":"mallory"}')
    outsider.set("group/rank/1", b'{"rank":1,"nonce":"x"}')

    # 1. A genuine follower meets the planted pickle: it refuses the config, runs nothing.
    log1 = tmp_path / "pickled.log"
    assert _ended(_follower(address, log1, token), log1) == 1, log1.read_text()[-3000:]
    text = log1.read_text()
    assert f"refused to join {address}: its group/config is not signed with this follower's group secret" in text, text
    assert not marker.exists()
    outsider.set("group/config", genuine)  # an outsider can replay what it read: genuine, so accepted

    # 2. Joiners without a secret and with a wrong one are refused, each naming itself and why.
    log2, log3 = tmp_path / "no-secret.log", tmp_path / "wrong-secret.log"
    none, wrong = _follower(address, log2, None), _follower(address, log3, secrets.token_urlsafe(32))
    assert _ended(none, log2) == 1 and _ended(wrong, log3) == 1
    assert (
        f"learner replica: learner group follower on {os.uname().nodename} pid {none.pid}: refused to join "
        f"{address}: no group secret" in log2.read_text()
    ), log2.read_text()[-2000:]
    assert (
        f"pid {wrong.pid}: refused to join {address}: its group/config is not signed with this follower's group "
        "secret" in log3.read_text()
    ), log3.read_text()[-2000:]

    # 3. The genuine follower takes rank 1 over the junk claim and the bumped counter.
    log4 = tmp_path / "genuine.log"
    follower = _follower(address, log4, token)
    leader_thread.join(timeout=240)
    assert "leader" in made, (made.get("error"), log4.read_text()[-3000:])
    leader = made["leader"]
    refusals = [r.getMessage() for r in caplog.records if "refused group/claim/1" in r.getMessage()]
    assert refusals and "it says it comes from 'mallory' (unverified)" in refusals[0], refusals

    # 4. Frames planted where the follower waits for message 0: a 10^15-byte declaration
    # (the old protocol's size key: the follower allocated it) and a pickle; neither is
    # parsed, allocated or run.
    outsider.set("msg/1/0", str(10**15))
    _consumed(outsider, "msg/1/0")
    outsider.set("msg/1/0", pickle.dumps(_Planted(str(marker))))
    _consumed(outsider, "msg/1/0")
    stats = leader.update(chunks)
    assert stats.samples == 8 * 3 * 6
    leader.close()
    assert _ended(follower, log4) == 0, log4.read_text()[-3000:]
    text = log4.read_text()
    assert f"follower rank 1 of 2 joined {address}" in text, text[-3000:]
    assert "stopped by the leader after 3 messages" in text, text[-3000:]  # state, update, stop
    assert text.count("refused msg/1/0: msg/1/0:") == 2 and "nothing allocated" in text, text[-3000:]
    assert not marker.exists()


def test_a_local_groups_listening_sockets_are_all_on_loopback():
    cfg = load_config("smoke", None, OVERRIDES + ["learner.replicas=2"])
    built = build_run_learners(cfg)
    before = set(listening_sockets(os.getpid()))
    leader = GroupLeader(built.ppo, "ppo", 2, cfg, timeout_s=60.0, join_timeout_s=240.0)
    try:
        ours = set(listening_sockets(os.getpid())) - before
        theirs = {(p.pid, sock) for p in leader.procs for sock in listening_sockets(p.pid)}
        rendezvous = int(leader.address.rsplit(":", 1)[1])
        assert ("127.0.0.1", rendezvous) in ours, (ours, leader.address)
        # gloo's listeners too: the reduce and control groups of both ranks
        assert len(ours) >= 2 and theirs, (ours, theirs)
        off_loopback = [s for s in ours | {sock for _, sock in theirs} if not ipaddress.ip_address(s[0]).is_loopback]
        assert not off_loopback, f"listening off loopback: {off_loopback} (leader {ours}, follower {theirs})"
        stats = leader.update(_make_chunks(built.ppo.model, team_sizes=(1, 2), T=4, E=3, seed=1))
        assert stats.samples == 4 * 3 * 3
    finally:
        leader.close()
    assert all(p.exitcode == 0 for p in leader.procs), [p.exitcode for p in leader.procs]
    assert not set(listening_sockets(os.getpid())) - before  # the rendezvous stopped listening with the group


def test_a_failing_leader_leaves_its_follower_to_be_restarted(tmp_path):
    """close(stop_followers=False), what a service whose update loop failed does
    (services/run/serve.py): no 'stop' message, so the follower finds its leader gone and
    exits 1; compose's `restart: on-failure` then starts it again to join the restarted
    leader. A follower stopped with exit 0 would never come back (issue 38's chaos run)."""
    token = secrets.token_urlsafe(32)
    address = f"127.0.0.1:{free_port()}"
    cfg = load_config("smoke", None, OVERRIDES + [f"learner.group_address={address}", "learner.replicas=2"])
    built = build_run_learners(cfg)
    log = tmp_path / "follower.log"
    follower = _follower(address, log, token)
    leader = GroupLeader(
        built.ppo, "ppo", 2, cfg, timeout_s=60.0, address=address, join_timeout_s=240.0, secret=group_key(token)
    )
    leader.update(_make_chunks(built.ppo.model, team_sizes=(1, 2), T=4, E=3, seed=1))
    leader.close(stop_followers=False)
    assert _ended(follower, log) == 1, log.read_text()[-3000:]
    text = log.read_text()
    assert "stopped by the leader" not in text and f"leader at {address} gone" in text, text[-3000:]
