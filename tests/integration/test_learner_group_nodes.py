"""A learner group on two nodes (issue 27): the leader (GroupLeader, the learner service's
rank 0) in one Linux network namespace, a follower (`python -m services.learner --follow`)
in another, joined by a veth pair on a private /30 that exists only inside this test. The
K = 2 update over that link equals the one-learner update on the same chunks (the
tolerances of test_learner_group.py), and a follower that dies or never arrives ends the
group with an error naming the group, the rank and the setting, not a hang.

The leader side runs this file as a script (`python test_learner_group_nodes.py leader
MODE ...`) inside its namespace; the test process compares what it saved."""

from __future__ import annotations

import copy
import json
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from services.wire.group_wire import ALIGN

REPO = Path(__file__).resolve().parents[2]
PYTHON = str(REPO / ".venv" / "bin" / "python") if (REPO / ".venv" / "bin" / "python").exists() else sys.executable
LEADER_IP, FOLLOWER_IP = "10.231.0.1", "10.231.0.2"  # a /30 on the veth pair only: nothing routes there
# The run: the smoke preset on one thread, the PPO group of two on the leader's address.
OVERRIDES = ["train.torch_threads=1", "amp.enabled=false"]
TEAM_SIZES = (1, 2, 2, 1)  # two chunks per replica: ranks 0 and 1 hold 9 and 9 agent columns


def _cfg(extra=()):
    from teamhoi.config import load_config

    return load_config("smoke", None, OVERRIDES + list(extra))


# ----------------------------------------------------------------------------- leader side
def _leader(mode: str, out: Path, port: int, second_port: int) -> None:
    """In the leader's namespace. `equal`: two K = 2 updates, saved with the chunks and the
    start state. `failures`: two groups of 2, whose followers the test kills (SIGKILL) and
    stops (SIGSTOP: hung) between two updates, then a group of 3 with one follower (the
    join times out)."""
    sys.path.insert(0, str(REPO / "tests"))
    from chunk_factory import _make_chunks

    from services.update.learner_group import GroupLeader, LearnerGroupError
    from services.update.learners import build_run_learners
    from services.wire.group_wire import group_key, pack

    torch.set_num_threads(1)
    address = f"{LEADER_IP}:{port}"
    secret = group_key(os.environ["TEAMHOI_AUTH_TOKEN"])  # the run's token, the followers' too
    cfg = _cfg([f"learner.group_address={address}", "learner.replicas=2"])
    built = build_run_learners(cfg)
    chunks = _make_chunks(built.ppo.model, team_sizes=TEAM_SIZES, T=8, E=3, seed=5)
    result = {}
    if mode == "equal":
        one = copy.deepcopy(built.ppo)  # the one-learner reference: the same start, no group
        start = {k: v.clone() for k, v in one.model.state_dict().items()}
        leader = GroupLeader(built.ppo, "ppo", 2, cfg, timeout_s=60.0, address=address, secret=secret)
        stats = [leader.update(chunks)]
        after_state = leader.sent_bytes[1]  # the state message and the first update's
        stats.append(leader.update(chunks))
        update_bytes = leader.sent_bytes[1] - after_state
        leader.close()
        # What one update message would weigh with one shard, and with every shard (the old
        # broadcast); the progress figure's digits may move the tensors by one alignment step.
        half = int(pack({"progress": 0.0, "shard": chunks[2:]})[0].numel())
        whole = int(pack({"progress": 0.0, "shard": chunks})[0].numel())
        ref_stats = [one.update(chunks) for _ in range(2)]
        torch.save(
            {
                "start": start,
                "stats": stats,
                "ref_stats": ref_stats,
                "ref": one.model.state_dict(),
                "model": built.ppo.model.state_dict(),
                "lr": cfg.ppo.learning_rate,
                "bytes": (update_bytes, half, whole),
            },
            out / "equal.pt",
        )
        return
    spare = copy.deepcopy(built.ppo)  # the learner of the second group (one reducer per learner)
    killed = GroupLeader(built.ppo, "ppo", 2, cfg, timeout_s=60.0, address=f"{LEADER_IP}:{second_port}", secret=secret)
    hung = GroupLeader(spare, "ppo", 2, cfg, timeout_s=5.0, address=f"{LEADER_IP}:{second_port + 1}", secret=secret)
    killed.update(chunks)
    hung.update(chunks)
    (out / "ready").write_text("one update of each group done\n")
    while not (out / "go").exists():  # the test kills one follower and stops the other meanwhile
        time.sleep(0.05)
    for name, group in (("kill", killed), ("hang", hung)):
        t0 = time.monotonic()
        try:
            group.update(chunks)
            result[name] = "no error"
        except LearnerGroupError as exc:
            result[name], result[f"{name}_s"] = str(exc), time.monotonic() - t0
    try:
        killed.update(chunks)
        result["after"] = "no error"
    except LearnerGroupError as exc:
        result["after"] = str(exc)
    hung.close()
    killed.close()
    t0 = time.monotonic()
    try:
        GroupLeader(built.ppo, "ppo", 3, cfg, address=address, join_timeout_s=5.0, secret=secret)
        result["join"] = "no error"
    except LearnerGroupError as exc:
        result["join"], result["join_s"] = str(exc), time.monotonic() - t0
    (out / "failures.json").write_text(json.dumps(result))


# ----------------------------------------------------------------------------- test side
def _ip(*args: str, ns: str | None = None) -> None:
    cmd = (["ip", "netns", "exec", ns] if ns else []) + ["ip", *args]
    subprocess.run(cmd, check=True, capture_output=True, text=True)


@pytest.fixture(scope="module")
def two_nodes():
    """Namespaces <tag>-a (leader, 10.231.0.1) and <tag>-b (follower, 10.231.0.2) on one veth
    pair; every process in them is ended and both are deleted afterwards."""
    if os.geteuid() != 0:
        pytest.skip("the two-node learner group test needs root (ip netns)")
    if shutil.which("ip") is None:
        pytest.skip("the two-node learner group test needs iproute2's `ip` (network namespaces)")
    tag = f"tlg{os.getpid() % 100000}"
    nodes = (f"{tag}-a", f"{tag}-b")
    try:
        for ns in nodes:
            _ip("netns", "add", ns)
        _ip("link", "add", f"{tag}a", "netns", nodes[0], "type", "veth", "peer", "name", f"{tag}b", "netns", nodes[1])
        for ns, dev, ip in ((nodes[0], f"{tag}a", LEADER_IP), (nodes[1], f"{tag}b", FOLLOWER_IP)):
            _ip("link", "set", "lo", "up", ns=ns)
            _ip("addr", "add", f"{ip}/30", "dev", dev, ns=ns)
            _ip("link", "set", dev, "up", ns=ns)
        yield nodes
    finally:
        for ns in nodes:
            pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except ProcessLookupError:
                    pass
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
        assert tag not in left, f"namespaces left behind: {left}"


RUN_TOKEN = secrets.token_urlsafe(32)  # the run's auth token: the group secret derives from it


def _env() -> dict[str, str]:
    return dict(
        os.environ,
        OMP_NUM_THREADS="1",
        TEAMHOI_LOG_LEVEL="WARNING",
        PYTHONUNBUFFERED="1",
        TEAMHOI_GROUP_JOIN_TIMEOUT_S="60",
        TEAMHOI_AUTH_TOKEN=RUN_TOKEN,
    )


def _start_leader(ns: str, mode: str, out: Path, port: int, second_port: int = 0) -> subprocess.Popen:
    return subprocess.Popen(
        ["ip", "netns", "exec", ns, PYTHON, __file__, "leader", mode, str(out), str(port), str(second_port)],
        cwd=REPO,
        env=_env(),
        stdout=open(out / f"leader-{mode}.log", "w"),
        stderr=subprocess.STDOUT,
    )


def _start_follower(ns: str, port: int, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        ["ip", "netns", "exec", ns, PYTHON, "-m", "services.learner", "--follow", f"{LEADER_IP}:{port}"],
        cwd=REPO,
        env=_env(),
        stdout=open(log, "w"),
        stderr=subprocess.STDOUT,
    )


def _wait(p: subprocess.Popen, log: Path, timeout: float = 90) -> int:
    try:
        return p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        raise AssertionError(f"{log.name} did not end within {timeout} s:\n{log.read_text()[-3000:]}") from None


def test_two_node_group_update_equals_one_learner(two_nodes, tmp_path):
    leader_ns, follower_ns = two_nodes
    follower_log = tmp_path / "follower.log"
    follower = _start_follower(follower_ns, 29511, follower_log)  # first: it waits for the leader to listen
    leader = _start_leader(leader_ns, "equal", tmp_path, 29511)
    assert _wait(leader, tmp_path / "leader-equal.log") == 0, (tmp_path / "leader-equal.log").read_text()[-4000:]
    # The follower ends by the leader's stop message, with exit 0, having joined over the veth.
    assert _wait(follower, follower_log) == 0, follower_log.read_text()[-4000:]
    text = follower_log.read_text()
    assert f"follower rank 1 of 2 joined {LEADER_IP}:29511 from {FOLLOWER_IP}" in text, text[-2000:]
    assert "stopped by the leader after 4 messages" in text  # state, update, update, stop: one shard each

    saved = torch.load(tmp_path / "equal.pt", weights_only=False)
    ref, ref_stats, lr = saved["ref"], saved["ref_stats"], saved["lr"]
    # The follower got its own shard (chunks 2 and 3 of the batch), not every shard.
    update_bytes, half, whole = saved["bytes"]
    # (the progress figure's digits in the header may move the tensors by one alignment step)
    assert abs(update_bytes - half) <= ALIGN and half < 0.6 * whole, saved["bytes"]
    noise = 2 * lr * sum(s.minibatches for s in ref_stats)
    noisy = []
    for k, v in ref.items():
        # As in test_learner_group.py: a parameter whose gradient is zero in exact arithmetic
        # (the attention key biases; here also the last block's queries and keys, which one
        # learner moved by less than one Adam step of lr over all its steps, i.e. steps of
        # alternating sign on rounding noise) is held to lr x steps; every other to 1e-5.
        moved_k = float((v.double() - saved["start"][k].double()).abs().max()) if torch.is_floating_point(v) else 0.0
        rounding_only = k.endswith("attn.k.bias") or 0.0 < moved_k < lr  # 0: a part this batch never uses
        tol = max(1e-5, noise) if rounding_only else 1e-5
        noisy += [k] if rounding_only else []
        got = saved["model"][k]
        assert torch.allclose(got.double(), v.double(), atol=tol, rtol=0), (
            f"{k} differs by {float((got.double() - v.double()).abs().max())} (tolerance {tol:g})"
        )
    assert all(re.search(r"attn\.[qk]\.", k) for k in noisy) and len(noisy) <= len(ref) // 10, noisy
    moved = max(float((ref[k] - saved["start"][k]).abs().max()) for k in ref if torch.is_floating_point(ref[k]))
    assert moved > 1e-4  # the update moved the weights: not the equality of two untouched nets
    for a, b in zip(saved["stats"], ref_stats):
        assert a.samples == b.samples == 8 * 3 * sum(TEAM_SIZES)
        assert a.minibatches == b.minibatches and a.samples_per_team_size == b.samples_per_team_size
        for n in b.advantage_std_before:
            assert a.advantage_mean_before[n] == pytest.approx(b.advantage_mean_before[n], abs=1e-5)
            assert a.advantage_std_before[n] == pytest.approx(b.advantage_std_before[n], rel=1e-5)
        for name in ("policy_loss", "value_loss", "approx_kl", "grad_norm", "explained_variance"):
            assert getattr(a, name) == pytest.approx(getattr(b, name), rel=1e-4, abs=1e-6), name


def test_a_follower_that_never_arrives_dies_or_hangs_ends_the_group_with_its_rank(two_nodes, tmp_path):
    leader_ns, follower_ns = two_nodes
    lone_log, victim_log, sleeper_log = tmp_path / "lone.log", tmp_path / "victim.log", tmp_path / "sleeper.log"
    victim = _start_follower(follower_ns, 29522, victim_log)
    sleeper = _start_follower(follower_ns, 29523, sleeper_log)
    lone = _start_follower(follower_ns, 29521, lone_log)  # the only follower of the later group of 3
    leader = _start_leader(leader_ns, "failures", tmp_path, 29521, 29522)  # and 29523
    deadline = time.monotonic() + 90
    while not (tmp_path / "ready").exists():
        assert leader.poll() is None, (tmp_path / "leader-failures.log").read_text()[-4000:]
        assert time.monotonic() < deadline, "the leader's first update did not finish"
        time.sleep(0.1)
    victim.kill()  # SIGKILL between two updates: no goodbye, its sockets just close
    victim.wait()
    sleeper.send_signal(signal.SIGSTOP)  # hung: its sockets stay open, nothing answers
    (tmp_path / "go").write_text("")
    assert _wait(leader, tmp_path / "leader-failures.log") == 0, (tmp_path / "leader-failures.log").read_text()[-4000:]
    result = json.loads((tmp_path / "failures.json").read_text())

    # Never arrives: the join waits its timeout, then names the rank, the setting and the fix.
    join = result["join"]
    assert "learner group ppo (learner.replicas=3): 1 of 2 followers arrived" in join, join
    assert "missing rank(s) [2]" in join and "within 5 s ($TEAMHOI_GROUP_JOIN_TIMEOUT_S)" in join, join
    assert f"python -m services.learner --follow {LEADER_IP}:29521" in join, join
    assert 5.0 <= result["join_s"] < 15.0, result
    # The lone follower then loses its leader's rendezvous before the group formed: it waits for
    # the leader's next incarnation (compose restarts it) for its join timeout, then exits 1
    # with a message, not a hang.
    assert _wait(lone, lone_log, timeout=120) == 1, lone_log.read_text()[-3000:]
    text = lone_log.read_text()
    assert f"the leader at {LEADER_IP}:29521 went away before the group formed" in text, text[-3000:]
    assert f"no leader answered at {LEADER_IP}:29521 within" in text, text[-3000:]

    # Dies: the next update ends at once (not at the 60 s collective timeout) naming rank 1
    # and where it ran; the group refuses every later update.
    kill = result["kill"]
    assert re.search(
        rf"learner group ppo \(learner\.replicas=2, {LEADER_IP}:29522\) failed in update 2: "
        rf"follower rank 1 on \S+ \({FOLLOWER_IP}\) pid \d+ stopped",
        kill,
    ), kill
    assert result["kill_s"] < 15.0, result
    # Hangs: the update waits the group's collective timeout (5 s here), then names rank 1.
    hang = result["hang"]
    assert re.search(
        rf"learner group ppo \(learner\.replicas=2, {LEADER_IP}:29523\) failed in update 2: "
        rf"follower rank 1 on \S+ \({FOLLOWER_IP}\) pid {sleeper.pid} stopped \(died, or hung past "
        r"learner\.group_timeout_s=5 s\)",
        hang,
    ), hang
    assert "Timed out" in hang and 5.0 <= result["hang_s"] < 15.0, result
    sleeper.kill()
    assert "is broken since an earlier update" in result["after"]


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "leader":
        sys.path.insert(0, str(REPO))
        _leader(sys.argv[2], Path(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]))
    else:
        raise SystemExit(f"usage: {sys.argv[0]} leader equal|failures OUT PORT SECOND_PORT")
