"""Supervised services (docs/reliability.md): the learner and the discriminator as their own
processes (`python -m services.learner|discriminator`) under the local launcher's
supervisor, SIGKILLed for real mid-run; `python -m services.learner` restarted on its
folder resumes at its checkpoint; a crash loop ends with a clear error.

The run test shares nothing with test_service_train.py (own Ray session, own redis-server);
it uses the same shrunk smoke preset (tests/integration/conftest.py `tiny_cfg`) and a handful
of iterations.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.weights.redis_server import RedisServer, free_port
from services.wire.settings import ServiceSettings

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]


def test_learner_then_discriminator_sigkilled_mid_run(scrape, metric, ray_session, tiny_cfg, tmp_path):
    """SIGKILL of the learner process after update 3, then of the discriminator's once the
    restarted learner is at update 4 (checkpoints every 2 updates): each is restarted from its newest checkpoint, the run
    reaches its last iteration, at most one checkpoint interval is redone, and the sample
    counts of Status, Prometheus and the update history agree."""
    from services.run.launcher import ServiceRun

    iterations, interval = 8, 2
    cfg = tiny_cfg(tmp_path / "run", iterations=iterations, checkpoint_interval=interval)
    with RedisServer() as redis:
        settings = ServiceSettings(redis_url=redis.url, key_prefix="supervised")
        run = ServiceRun(cfg, settings, [[1, 2]], run_dir=tmp_path / "run", manage_ray=False, supervised=True)
        killed: dict[str, tuple[int, int]] = {}  # service -> (pid, learner updates when killed)

        def kill(r):
            updates = r.learner.counters.updates
            for kind, at in (("learner", 3), ("discriminator", 4)):
                if kind not in killed and updates >= at and (kind == "learner" or "learner" in killed):
                    if kind == "discriminator" and r.supervisor.services["learner"].incarnation < 1:
                        return
                    pid = r.supervisor.services[kind].pid
                    os.kill(pid, signal.SIGKILL)
                    killed[kind] = (pid, updates)
                    return

        try:
            run.start()
            first = json.loads((tmp_path / "run" / "services.json").read_text())
            run.run_until(iterations, on_tick=kill, timeout_s=400)
            learner_text = scrape(run.supervisor.services["learner"].metrics_port)
            disc_text = scrape(run.supervisor.services["discriminator"].metrics_port)
            where = json.loads((tmp_path / "run" / "services.json").read_text())
            pids = {k: s.pid for k, s in run.supervisor.services.items()}
            from services.run.proc_net import listening_sockets

            held = {k: listening_sockets(pid) for k, pid in pids.items()}
        finally:
            run.stop()

    assert set(killed) == {"learner", "discriminator"}, killed
    # services.json: incarnation 0 at start, 1 after the restart, the live pids (not the killed ones)
    assert first["learner"]["incarnation"] == 0 and first["discriminator"]["incarnation"] == 0
    for kind in ("learner", "discriminator"):
        assert where[kind]["incarnation"] == 1, where
        assert where[kind]["pid"] == pids[kind] != killed[kind][0]
        assert where[kind]["address"] == first[kind]["address"]  # same port: actors keep dialling it
        # the ports the child bound itself (the supervisor chose none), held by the live child on loopback
        host, _, port = where[kind]["address"].rpartition(":")
        assert {(host, int(port)), (host, where[kind]["metrics_port"])} <= held[kind], (where[kind], held[kind])
    assert where["redis"]["url"].startswith("redis://:***@127.0.0.1:")
    # The run reached its last iteration; at most one checkpoint interval was redone.
    c = run.learner.counters
    assert c.updates == iterations and run.learner.version == iterations
    assert run.learner.redone_updates <= interval, run.learner.redone_updates
    assert [r.metrics["iteration"] for r in run.records] == list(range(1, iterations + 1))
    # Samples: one round is T x E x (1 + 2) agent steps; the learner's count is that per update
    # (the redone updates replaced the lost ones), the discriminator's per update it made; the
    # Prometheus counters (restored from the checkpoint at the restart) say the same.
    per_round = cfg.ppo.horizon * cfg.envs.envs_per_group * (1 + 2)
    assert c.samples == iterations * per_round
    assert sum(int(r.metrics["samples"] > 0) for r in run.records) == iterations
    assert run.records[-1].metrics["samples"] == c.samples
    assert metric(learner_text, "teamhoi_learner_samples_total") == c.samples
    d = run.disc.counters
    assert d.samples == d.updates * per_round and d.updates >= iterations - 2 * interval
    assert metric(disc_text, "teamhoi_discriminator_samples_total") == d.samples
    assert run.disc.stats_history[-1]["service/round"] == iterations - 1  # it trained on the last round
    assert c.invalid == 0 and d.invalid == 0


def _learner_checkpoint(cfg, run_dir: Path, version: int, samples: int):
    """A learner checkpoint of `cfg` at `version`, as the service writes it."""
    from services.update.learners import build_run_learners
    from teamhoi.train.checkpoint import save_checkpoint

    built = build_run_learners(cfg)
    built.ppo.policy_version = version
    save_checkpoint(
        run_dir,
        version,
        {
            "config": cfg.to_dict(),
            "learner": built.ppo.state_dict(),
            "counters": {
                "accepted": 2 * version,
                "duplicate": 0,
                "stale": 0,
                "invalid": 0,
                "samples": samples,
                "updates": version,
            },
        },
        keep=3,
    )
    return cfg


def test_learner_process_restarted_on_its_folder_resumes_at_the_checkpoint(
    scrape, metric, tiny_cfg, tiny_overrides, tmp_path
):
    """`python -m services.learner` on a folder with a checkpoint at v3, against a Redis that an
    earlier incarnation left at v5: it serves v3 (not v0), publishes v3 with v4, v5 deleted,
    its counters and Prometheus counters continue from the checkpoint; SIGKILLed and started
    again, the same."""
    import redis as redis_lib

    from services.run.remote import RemoteService
    from services.weights.weight_store import WeightStore

    run_dir = tmp_path / "run"
    _learner_checkpoint(tiny_cfg(run_dir, iterations=10), run_dir, version=3, samples=123)
    with RedisServer() as redis:
        store = WeightStore(redis.url, "policy", prefix="restart", keep=3)
        for v in (3, 4, 5):  # what the dead incarnation had published
            store.publish_bytes(v, b"old", fmt="safetensors")
        port, metrics_port = free_port(), free_port()
        env = dict(
            os.environ,
            PYTHONUNBUFFERED="1",
            TEAMHOI_REDIS_URL=redis.url,
            TEAMHOI_KEY_PREFIX="restart",
            TEAMHOI_LEARNER_ADDRESS=f"127.0.0.1:{port}",
            TEAMHOI_LEARNER_METRICS_PORT=str(metrics_port),
            TEAMHOI_METRICS_HOST="127.0.0.1",
            TEAMHOI_AUTH_TOKEN="restart-token",
            TEAMHOI_NUM_ACTORS="1",
        )
        cmd = [
            sys.executable,
            "-m",
            "services.learner",
            "--preset",
            "smoke",
            "--output",
            str(run_dir),
            *[a for o in tiny_overrides + ["envs.team_sizes=[1,2]", "iterations=10"] for a in ("--set", o)],
        ]
        for attempt in range(2):
            p = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            try:
                remote = RemoteService("learner", f"127.0.0.1:{port}", 1 << 24, 5.0, "restart-token").wait_ready(120)
                assert remote.version == 3 and remote.counters.updates == 3 and remote.counters.samples == 123
                assert store.latest_version() == 3 and store.versions() == [3]  # rewound, nothing pruned served
                text = scrape(metrics_port)
                assert metric(text, "teamhoi_learner_samples_total") == 123
                assert metric(text, 'teamhoi_learner_chunks_total{outcome="accepted"}') == 6
                remote.stop()
            finally:
                p.send_signal(signal.SIGKILL)
                out = p.communicate(timeout=60)[0]
            assert "resuming from" in out and "ckpt_00000003.pt" in out, out[-2000:]
            assert "version 3 (resumed at update 3)" in out, out[-2000:]
            if attempt == 0:  # the dead process's versions are back in Redis for the second start
                store.publish_bytes(4, b"old", fmt="safetensors")
        store.close()
        redis_lib.Redis.from_url(redis.url).close()


def test_crash_loop_ends_with_a_clear_error(tmp_path):
    """A service process that keeps dying is restarted service_max_restarts times, then
    ServiceCrashLoop names it, its exit code and its log."""
    from services.run.supervisor import ServiceCrashLoop, SupervisedService

    svc = SupervisedService(
        "learner",
        f"127.0.0.1:{free_port()}",
        free_port(),
        [sys.executable, "-c", "import sys; print('boom'); sys.exit(3)"],
        dict(os.environ),
        tmp_path / "logs" / "learner.log",
        max_restarts=2,
        start_timeout_s=30,
    )
    svc.start()
    restarts = 0
    with pytest.raises(ServiceCrashLoop, match=r"learner died 3 times .*service_max_restarts 2.*exit code 3"):
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            restarts += svc.poll()
            time.sleep(0.05)
    assert restarts == 2 and svc.incarnation == 2
    assert svc.log_path.read_text().count("boom") == 3


_MINI_SERVICE = r"""
import os, socket, time
from services.wire.grpc_util import LEARNER_SERVICE, add_health, bind, make_server
from services.run.supervisor import report_ports

server = make_server(1 << 20, 2)
add_health(server, LEARNER_SERVICE)
_, port = bind(server, os.environ["TEAMHOI_LEARNER_ADDRESS"])
metrics = socket.create_server(("127.0.0.1", int(os.environ["TEAMHOI_LEARNER_METRICS_PORT"])))
server.start()
report_ports(port, metrics.getsockname()[1])
time.sleep(3600)
"""


def test_ports_are_bound_by_the_child_and_a_squatter_is_never_taken_for_it(tmp_path):
    """The supervisor chooses no port: the child binds port 0 and reports what it bound
    (issue 32 item 5: a port chosen ~20 s before the child binds it can be taken by another
    local user, who then answers SERVING and receives the token). A process that takes the
    port while the service is down and answers SERVING is not taken for the service (the
    port must be the child's own, /proc); the restart cannot bind and the run ends."""
    import grpc

    from services.run.proc_net import listening_sockets
    from services.run.supervisor import ServiceCrashLoop, SupervisedService
    from services.wire.grpc_util import LEARNER_SERVICE, add_health, check_health

    env = dict(
        os.environ,
        TEAMHOI_LEARNER_ADDRESS="127.0.0.1:0",
        TEAMHOI_LEARNER_METRICS_PORT="0",
        PYTHONPATH=str(REPO),
        PYTHONUNBUFFERED="1",
        TEAMHOI_AUTH_TOKEN="supervised-token-in-env",
    )
    svc = SupervisedService(
        "learner",
        "127.0.0.1:0",
        0,
        [sys.executable, "-c", _MINI_SERVICE],
        env,
        tmp_path / "logs" / "learner.log",
        max_restarts=1,
        start_timeout_s=60,
    )
    assert "supervised-token-in-env" not in repr(svc)  # its environment holds the secrets: not in its repr
    svc.start()
    svc.wait_healthy()
    port = int(svc.address.rpartition(":")[2])
    assert port != 0 and svc.metrics_port != 0
    assert {("127.0.0.1", port), ("127.0.0.1", svc.metrics_port)} <= listening_sockets(svc.pid)
    assert svc.env["TEAMHOI_LEARNER_ADDRESS"] == svc.address  # restarts bind the same ports
    first = svc.pid
    svc.proc.kill()
    svc.proc.wait(timeout=30)
    from concurrent import futures

    squatter = grpc.server(futures.ThreadPoolExecutor(max_workers=2), options=[("grpc.so_reuseport", 0)])
    add_health(squatter, LEARNER_SERVICE)
    assert squatter.add_insecure_port(svc.address) == port
    squatter.start()
    try:
        assert check_health(svc.address, LEARNER_SERVICE) == "SERVING"  # it answers like the service
        with pytest.raises(ServiceCrashLoop, match=r"learner died 2 times"):
            for _ in range(1200):  # restarts fail to bind; the squatter is never healthy
                svc.poll()
                assert not svc.healthy and svc.pid != first
                time.sleep(0.05)
        assert "could not bind" in svc.log_tail(40) or "Address already in use" in svc.log_tail(40), svc.log_tail(40)
    finally:
        squatter.stop(0)
        svc.stop()


class ServiceProcesses:
    """The learner and the discriminator as `python -m services.<kind>` on one run folder,
    started again after a SIGKILL as their supervisor or compose would; each start with its
    own log (`<kind>-<i>.log`)."""

    def __init__(self, tmp_path: Path, run_dir: Path, over: list[str], redis_url: str, prefix: str, token: str):
        self.tmp_path, self.run_dir, self.over = tmp_path, run_dir, over
        ports = {k: free_port() for k in ("learner", "discriminator", "learner_m", "discriminator_m")}
        self.addr = {k: f"127.0.0.1:{ports[k]}" for k in ("learner", "discriminator")}
        self.env = dict(
            os.environ,
            PYTHONUNBUFFERED="1",
            PYTHONPATH=str(REPO),
            OMP_NUM_THREADS="1",
            TEAMHOI_REDIS_URL=redis_url,
            TEAMHOI_KEY_PREFIX=prefix,
            TEAMHOI_LEARNER_ADDRESS=self.addr["learner"],
            TEAMHOI_DISCRIMINATOR_ADDRESS=self.addr["discriminator"],
            TEAMHOI_LEARNER_METRICS_PORT=str(ports["learner_m"]),
            TEAMHOI_DISCRIMINATOR_METRICS_PORT=str(ports["discriminator_m"]),
            TEAMHOI_METRICS_HOST="127.0.0.1",
            TEAMHOI_AUTH_TOKEN=token,
            TEAMHOI_NUM_ACTORS="1",
            TEAMHOI_LOG_LEVEL="WARNING",
        )
        self.procs: dict[str, list[subprocess.Popen]] = {"learner": [], "discriminator": []}

    def start(self, kind: str) -> None:
        log = open(self.tmp_path / f"{kind}-{len(self.procs[kind])}.log", "w")
        cmd = [sys.executable, "-m", f"services.{kind}", "--preset", "smoke", "--output", str(self.run_dir)]
        self.procs[kind].append(
            subprocess.Popen(
                cmd + [a for o in self.over for a in ("--set", o)], cwd=REPO, env=self.env, stdout=log, stderr=log
            )
        )

    def restart(self, kind: str) -> None:
        """SIGKILL the newest process of `kind` and start it again."""
        self.procs[kind][-1].kill()
        self.procs[kind][-1].wait()
        self.start(kind)

    def logs(self, kind: str) -> str:
        return "".join((self.tmp_path / f"{kind}-{i}.log").read_text() for i in range(len(self.procs[kind])))

    def stop(self) -> None:
        for ps in self.procs.values():
            for p in ps:
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
                    try:
                        p.wait(timeout=60)
                    except subprocess.TimeoutExpired:
                        p.kill()


def _run_in_thread(worker, iterations: int):
    """`worker.run(iterations)` in a daemon thread; returns it and a dict that gets the
    status it returned ("status") or what it raised ("error")."""
    import threading

    ended: dict = {}

    def act():
        try:
            ended["status"] = worker.run(iterations)
        except BaseException as exc:  # reported by the caller
            ended["error"] = exc

    actor = threading.Thread(target=act, daemon=True)
    actor.start()
    return actor, ended


def test_learner_restarted_at_the_version_it_had_published_gets_the_round_again(
    tiny_cfg, tiny_overrides, tmp_path, caplog
):
    """issue 38's chaos stall, the actor side: the learner SIGKILLed during update 2, after the
    actor sent round 1 and while it waits for v2; restarted on its folder it resumes at its
    checkpoint of update 1, the version it had published, and waits for round 1, which died
    with the killed process. The actor sees the restart's start-up publication (a new
    incarnation) while it waits, and sends it round 1 again: the run goes on to its end.
    Before, each waited for the other (the actor for v2 up to weight_wait_timeout_s, 30 min)."""
    import logging

    from services.actor.worker import RolloutWorker
    from services.run.remote import RemoteService
    from services.wire.grpc_util import LEARNER_SERVICE, wait_healthy

    caplog.set_level(logging.WARNING, logger="services.actor.worker")
    iterations, per_round = 4, 2  # one actor, env groups n1 and n2
    run_dir = tmp_path / "run"
    extra = {"checkpoint_interval": 1, "ppo.epochs": 60, "amp.enabled": "false"}  # slow updates: time to kill
    over = (
        tiny_overrides + ["envs.team_sizes=[1,2]", f"iterations={iterations}"] + [f"{k}={v}" for k, v in extra.items()]
    )
    cfg = tiny_cfg(run_dir, iterations=iterations, **extra)
    token = "mid-run-token"
    with RedisServer() as redis:
        services = ServiceProcesses(tmp_path, run_dir, over, redis.url, "midrun", token)
        view = RemoteService("learner", services.addr["learner"], 1 << 24, 5.0, token, down_timeout_s=600)
        worker = None
        killed_at = None
        try:
            services.start("learner")
            wait_healthy(services.addr["learner"], LEARNER_SERVICE, 900)  # a loaded machine: minutes
            settings = ServiceSettings(
                redis_url=redis.url, key_prefix="midrun", auth_token=token, node_weight_cache=False
            )
            worker = RolloutWorker(cfg.to_dict(), 0, "actor-0", [1, 2], settings, services.addr["learner"], None)
            actor, ended = _run_in_thread(worker, iterations)
            deadline = time.monotonic() + 1200
            while view.counters.updates < iterations:
                view.refresh()
                if killed_at is None and view.counters.updates == 1 and view.counters.accepted >= 2 * per_round:
                    killed_at = view.counters.updates  # round 1 arrived, update 2 runs: kill it
                    services.restart("learner")
                assert actor.is_alive(), f"the actor ended: {ended}"
                assert time.monotonic() < deadline, (killed_at, view.counters, services.logs("learner")[-3000:])
                time.sleep(0.1)
            worker.stop()
            actor.join(timeout=120)
            assert ended.get("status") is not None, ended
        finally:
            if worker is not None:
                worker.stop()
                worker.close()
            view.stop()
            services.stop()
    assert killed_at == 1
    assert "version 1 (resumed at update 1)" in services.logs("learner"), services.logs("learner")[-3000:]
    said = [r.getMessage() for r in caplog.records]
    assert any(m.startswith("learner restarted after this actor's last round: sent it again") for m in said), said


def test_services_sigkilled_after_the_last_round_finish_the_run(tiny_cfg, tiny_overrides, tmp_path, caplog):
    """issue 38, docs/reliability.md: the learner SIGKILLed after the actor sent the run's
    last round, during its final update, and the discriminator SIGKILLed holding that round's
    windows before it trained on them; each is started again on its folder (as its supervisor
    or compose would). Both resume (checkpoints every update: the learner at the last round's
    version, the discriminator's first round capped at the last one) and get the round again
    from the actor, which stays after its last round until it is stopped and answers a
    restarted service's start-up publication by sending the round once more: the learner
    makes its final update and the discriminator trains on the last round. Before issue 38
    the actor left after its last round and both waited in vain. Real processes (Redis, both
    services); the actor is a RolloutWorker in this process (no Ray: its start-up alone
    exceeds Ray's 30 s raylet wait on the loaded shared machine). Slow updates (many epochs)
    hold the window between the round's arrival and its update open for the kills."""
    import logging

    from services.actor.worker import RolloutWorker
    from services.run.remote import RemoteService
    from services.wire.grpc_util import DISCRIMINATOR_SERVICE, LEARNER_SERVICE, wait_healthy

    caplog.set_level(logging.WARNING, logger="services.actor.worker")
    iterations, per_round = 4, 2  # one actor, env groups n1 and n2: two messages per service and round
    run_dir = tmp_path / "run"
    over = tiny_overrides + ["envs.team_sizes=[1,2]", f"iterations={iterations}", "checkpoint_interval=1"]
    over += ["ppo.epochs=60", "amp.epochs=60"]
    cfg = tiny_cfg(run_dir, iterations=iterations, checkpoint_interval=1, **{"ppo.epochs": 60, "amp.epochs": 60})
    token = "last-round-token"
    with RedisServer() as redis:
        services = ServiceProcesses(tmp_path, run_dir, over, redis.url, "lastround", token)
        addr, procs, start, logs = services.addr, services.procs, services.start, services.logs
        views = {
            k: RemoteService(k, addr[k], 1 << 24, 5.0, token, down_timeout_s=600) for k in ("learner", "discriminator")
        }
        worker = None
        killed: dict[str, dict] = {}
        try:
            for kind in procs:
                start(kind)
            wait_healthy(addr["learner"], LEARNER_SERVICE, 900)  # a loaded machine: minutes
            wait_healthy(addr["discriminator"], DISCRIMINATOR_SERVICE, 900)
            settings = ServiceSettings(
                redis_url=redis.url, key_prefix="lastround", auth_token=token, node_weight_cache=False
            )
            worker = RolloutWorker(
                cfg.to_dict(), 0, "actor-0", [1, 2], settings, addr["learner"], addr["discriminator"]
            )
            actor, ended = _run_in_thread(worker, iterations)
            last = iterations * per_round  # every message of every round arrived
            deadline = time.monotonic() + 1500
            while True:
                for v in views.values():
                    v.refresh()
                lrn, disc = views["learner"], views["discriminator"]
                trained = [h.get("service/round", -1) for h in disc.stats_history]
                if lrn.counters.updates >= iterations and max(trained, default=-1) >= iterations - 1:
                    break
                for kind, due in (
                    ("learner", lrn.counters.updates == iterations - 1 and lrn.counters.accepted >= last),
                    ("discriminator", disc.counters.accepted >= last and max(trained, default=-1) < iterations - 1),
                ):
                    if due and kind not in killed:
                        killed[kind] = {"updates": views[kind].counters.updates, "trained": trained}
                        services.restart(kind)  # what its supervisor / compose does
                assert actor.is_alive(), (
                    f"the actor left before it was stopped: {ended}"
                )  # it stays after its last round
                assert time.monotonic() < deadline, (killed, lrn.counters, trained, logs("learner")[-3000:])
                time.sleep(0.1)
            worker.stop()
            actor.join(timeout=120)
            assert ended.get("status") is not None, ended
        finally:
            if worker is not None:
                worker.stop()
                worker.close()
            services.stop()
    assert set(killed) == {"learner", "discriminator"}, killed
    assert killed["learner"]["updates"] == iterations - 1, killed
    # Both resumed from a checkpoint and were sent the last round again by the actor.
    assert "version 3 (resumed at update 3)" in logs("learner"), logs("learner")[-3000:]
    assert "resumed at update" in logs("discriminator"), logs("discriminator")[-3000:]
    said = [r.getMessage() for r in caplog.records]
    for kind in ("learner", "discriminator"):
        assert any(m.startswith(f"{kind} restarted after this actor's last round: sent it again") for m in said), said
    assert views["discriminator"].stats_history[-1]["service/round"] == iterations - 1
