"""The distributed mode end to end: a real redis-server, the real learner and discriminator
gRPC services on loopback, a local Ray cluster and real rollout actors (MuJoCo CarryEnv).

- acceptance: 2 actors with team sizes {1,2,3} and {2,4} train 3 iterations; both weight
  versions advance; advantages are normalised within each team size; every chunk sent is
  accepted exactly once (learner, discriminator, actor and Prometheus counters agree, the
  actors' counters as their node's one endpoint sums them);
- a killed actor process is restarted by Ray and training goes on, with no chunk counted twice;
- with the same seed and max_policy_lag 0 the first PPO update sees the same batch as the
  single-process trainer's;
- faults (docs/reliability.md): Redis SIGKILLed and restarted on the same port mid-run, a
  FLUSHALL mid-run, one actor SIGKILLed 5 times in one run: each run ends normally.

One Ray session (2 CPUs) and one redis-server are shared by the module (Ray start-up is the
slow part); every test uses its own Redis key prefix.
"""

from __future__ import annotations

import functools
import os
import signal
import time
from dataclasses import replace

import numpy as np
import pytest
import redis as redis_lib
import torch

from services.weights.redis_server import RedisServer
from services.wire.node_metrics import metrics_folder
from services.wire.settings import ServiceSettings

pytestmark = pytest.mark.integration


@pytest.fixture
def tiny_cfg(tiny_cfg):
    """The shared shrunk smoke preset without iteration checkpoints (none of these runs resumes)."""
    return functools.partial(tiny_cfg, checkpoint_interval=0)


def service_run(cfg, redis_url, actor_team_sizes, prefix, **settings):
    from services.run.launcher import ServiceRun

    s = replace(ServiceSettings(redis_url=redis_url, key_prefix=prefix), **settings)
    return ServiceRun(cfg, s, actor_team_sizes, manage_ray=False)


def test_two_actors_three_iterations(scrape, metric, ray_session_two_cpus, redis_url, tmp_path, tiny_cfg):
    cfg = tiny_cfg(tmp_path, [1, 2, 3, 4], iterations=3)
    groups = {"actor-0": [1, 2, 3], "actor-1": [2, 4]}
    run = service_run(cfg, redis_url, list(groups.values()), "accept")
    T, E = cfg.ppo.horizon, cfg.envs.envs_per_group
    per_iter_chunks = sum(len(v) for v in groups.values())
    per_iter_samples = sum(T * E * n for sizes in groups.values() for n in sizes)
    try:
        run.start()
        run.run_until(3, timeout_s=240)
        actor_status = ray_session_two_cpus.get([a.status.remote() for a in run.actors], timeout=30)
        learner_text = scrape(run.learner.metrics_server.port)
        disc_text = scrape(run.disc.metrics_server.port)
        # the actors' node endpoint (services/wire/node_metrics.py): one of the two serves it;
        # the last round's sends reach its file within a poll of the actor's wait at the end
        node_ports = [s["metrics_port"] for s in actor_status if s["metrics_port"]]
        assert len(node_ports) == 1, actor_status
        accepted = 'teamhoi_actor_chunks_sent_total{outcome="accepted",service="learner"}'
        deadline = time.monotonic() + 15
        while True:
            node_text = scrape(node_ports[0])
            if metric(node_text, accepted) == 3 * per_iter_chunks or time.monotonic() > deadline:
                break
            time.sleep(0.2)
    finally:
        run.stop()

    # Versions advanced: 3 PPO updates, 3 discriminator updates, published to Redis.
    assert run.learner.version == 3 and run.learner.store.latest_version() == 3
    assert run.disc.version == 3 and run.disc.store.latest_version() == 3
    # Per-team-size advantage statistics (spec 8) of every update.
    for stats in run.learner.stats_history:
        assert stats["service/policy_lag_max"] == 0  # synchronous PPO
        for n in (1, 2, 3, 4):
            assert abs(stats[f"ppo/advantage_mean_after/n{n}"]) < 1e-5, (n, stats)
            assert abs(stats[f"ppo/advantage_std_after/n{n}"] - 1.0) < 1e-3, (n, stats)
        assert stats["ppo/samples_per_team_size/n2"] == 2 * T * E * 2  # both actors hold n = 2
        assert stats["service/chunks"] == per_iter_chunks
    # No chunk lost or double-counted.
    for svc in (run.learner, run.disc):
        c = svc.counters
        assert (c.accepted, c.duplicate, c.stale, c.invalid) == (3 * per_iter_chunks, 0, 0, 0), svc.name
        assert c.samples == 3 * per_iter_samples, svc.name
        assert svc.assembler.timed_out_total == 0
    assert sum(s["agent_steps"] for s in actor_status) == 3 * per_iter_samples
    assert all(s["iterations"] == 3 and s["incarnation"] == 0 for s in actor_status)
    assert metric(learner_text, 'teamhoi_learner_chunks_total{outcome="accepted"}') == 3 * per_iter_chunks
    assert metric(learner_text, "teamhoi_learner_samples_total") == 3 * per_iter_samples
    assert metric(learner_text, "teamhoi_learner_version") == 3
    assert metric(disc_text, 'teamhoi_discriminator_chunks_total{outcome="accepted"}') == 3 * per_iter_chunks
    # the node's sums over both actors: no series per actor
    assert metric(node_text, accepted) == 3 * per_iter_chunks
    assert metric(node_text, "teamhoi_actor_agent_steps_total") == 3 * per_iter_samples
    assert metric(node_text, "teamhoi_actor_processes") == 2
    assert metric(node_text, 'teamhoi_actor_policy_version{stat="min"}') >= 2
    assert "actor=" not in node_text
    # the run's end removed the node's metrics folder (Ray killed the actors; none closed it)
    assert not metrics_folder(None, redis_url, "accept").exists()
    # The display records carry the single-process trainer's keys.
    assert [r.metrics["policy_version"] for r in run.records] == [1, 2, 3]
    assert (
        run.done_line() == f"done: iterations=3 samples={3 * per_iter_samples} policy_version=3 discriminator_version=3"
    )


def _status_once_up(ray, actor, timeout_s: float = 300.0) -> dict:
    """The actor's status(); an actor that is still restarting (a kill that came with the last
    update, on a loaded machine) is asked again until it answers."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return ray.get(actor.status.remote(), timeout=60)
        except ray.exceptions.ActorUnavailableError:
            assert time.monotonic() < deadline, f"the actor did not come back within {timeout_s:.0f} s"
            time.sleep(1.0)


def test_killed_actor_is_restarted_and_training_continues(ray_session_two_cpus, redis_url, tmp_path, tiny_cfg):
    """One actor SIGKILLed 5 times in one run (docs/reliability.md): Ray restarts it each time,
    training goes on, and no chunk is counted twice."""
    cfg = tiny_cfg(tmp_path, [1, 2], iterations=7)
    run = service_run(cfg, redis_url, [[1, 2], [2]], "kill")
    kills: list[int] = []

    def kill(r):  # one kill per update from update 1 on, until 5 kills
        if len(kills) < 5 and r.learner.counters.updates >= len(kills) + 1:
            try:
                pid = ray_session_two_cpus.get(r.actors[1].pid.remote(), timeout=60)
            except Exception:  # still restarting from the previous kill
                return
            if pid not in kills:
                os.kill(pid, signal.SIGKILL)
                kills.append(pid)

    try:
        run.start()
        run.run_until(7, on_tick=kill, timeout_s=420)
        status = _status_once_up(ray_session_two_cpus, run.actors[1])
    finally:
        run.stop()
    assert len(kills) == 5, kills
    assert run.actor_restarts >= 1  # kills within ACTOR_RESTART_GRACE_S of the last count as one incident
    assert status["pid"] not in kills and status["incarnation"] == 5  # a new process, re-registered
    assert run.learner.version == 7 and run.learner.counters.updates == 7
    c = run.learner.counters
    # Every round has exactly one chunk per (actor, group): re-sent chunks were deduplicated.
    assert c.accepted == 7 * 3 and c.invalid == 0
    assert c.samples == 7 * cfg.ppo.horizon * cfg.envs.envs_per_group * (1 + 2 + 2)
    assert run.learner.assembler.timed_out_total == 0


def test_policy_lag_one_trains_with_bounded_lag(ray_session_two_cpus, redis_url, tmp_path, tiny_cfg):
    cfg = tiny_cfg(tmp_path, [1, 2], iterations=4, max_policy_lag=1)
    run = service_run(cfg, redis_url, [[1, 2], [2]], "lag")
    try:
        run.start()
        run.run_until(4, timeout_s=240)
    finally:
        run.stop()
    c = run.learner.counters
    assert run.learner.version == 4 and (c.accepted, c.stale, c.duplicate) == (4 * 3, 0, 0)
    lags = [h["service/policy_lag_max"] for h in run.learner.stats_history]
    assert max(lags) <= 1 and all(h["service/chunks"] == 3 for h in run.learner.stats_history)


def test_first_iteration_matches_single_process(ray_session_two_cpus, redis_url, tmp_path, tiny_cfg):
    """TEAMHOI_TEST_DEVICE (default cpu): the learners' device in both runs
    (scripts/device-check.sh runs this test on cuda)."""
    from teamhoi.train.single_process import SingleProcessTrainer

    device = os.environ.get("TEAMHOI_TEST_DEVICE", "cpu")
    cfg = tiny_cfg(tmp_path / "svc", [1, 2], iterations=1, seed=3, device=device)
    run = service_run(cfg, redis_url, [[1, 2]], "equiv")
    try:
        run.start()
        run.run_until(1, timeout_s=240)
    finally:
        run.stop()
    service = run.records[0].metrics  # the launcher's record: learner stats + the actor's rollout metrics

    trainer = SingleProcessTrainer(tiny_cfg(tmp_path / "sp", [1, 2], iterations=1, seed=3, device=device))
    assert str(trainer.learner.device).startswith(device)
    single = trainer.iteration()

    skip = ("update_seconds", "samples_per_s", "sample_passes_per_s")
    keys = [k for k in service if k.startswith(("ppo/", "loss/ppo", "reward/")) and not k.endswith(skip)]
    for required in (
        "ppo/advantage_mean_before/n1",
        "ppo/advantage_std_before/n2",
        "ppo/return_mean/n2",
        "ppo/samples",
        "reward/task",
        "reward/style",
    ):
        assert required in keys, required
    assert sum(k.startswith("loss/ppo") for k in keys) >= 3  # policy, value, bounds, total losses
    for k in keys:
        assert k in single, k
        np.testing.assert_allclose(service[k], single[k], rtol=1e-4, atol=1e-6, err_msg=k)


# ---------------------------------------------------------------------------- faults (docs/reliability.md)


def _register_fake(svc, token: str, groups) -> None:
    """A token holder registering an actor of its own with `svc` that never sends a chunk."""
    from services.wire.auth import client_channel
    from services.wire.proto import service_pb2, service_pb2_grpc

    req = service_pb2.RegisterRequest(actor_id="fake-actor", incarnation=0)
    for name, n in groups:
        req.groups.add(env_group=name, team_size=n, num_envs=1, table="square")
    stub_cls = service_pb2_grpc.LearnerStub if svc.name == "learner" else service_pb2_grpc.DiscriminatorStub
    with client_channel(svc.address, None, token) as ch:
        stub_cls(ch).Register(req, timeout=10)


def test_fake_registrations_hold_no_round(ray_session_two_cpus, redis_url, tmp_path, tiny_cfg):
    """issue 32 item 2: a fake actor registered with the learner and with the discriminator
    before every update (actor_timeout_s 120 s) costs no round a deadline: the run ends with
    every update, no actor is timed out, and no round waited anywhere near 120 s."""
    cfg = tiny_cfg(tmp_path, [1, 2], iterations=4)
    run = service_run(cfg, redis_url, [[1, 2]], "fakereg", actor_timeout_s=120.0)
    fakes: list[int] = []

    def fake(r):
        from services.wire.credentials import Role

        if len(fakes) < 3 and r.learner.counters.updates >= len(fakes):  # before updates 1, 2, 3
            token = r.settings.for_role(Role.ACTOR).auth_token  # a holder of the actors' token
            for svc in (r.learner, r.disc):
                _register_fake(svc, token, [("n1/square", 1), ("n2/square", 2)])
            fakes.append(r.learner.counters.updates)

    try:
        run.start()
        # on_iteration too: it sees every update, where a loaded machine's ticks can miss some
        # (CI: updates 2..4 between two ticks, 2 fakes)
        run.run_until(4, on_tick=fake, on_iteration=lambda rec: fake(run), timeout_s=200)  # a stalled round: 120 s
        run._wait_discriminator(4)
        snaps = {svc.name: svc.assembler.snapshot() for svc in (run.learner, run.disc)}
        waits = {svc.name: [svc.metrics.wait_seconds.collect()[0]] for svc in (run.learner, run.disc)}
    finally:
        run.stop()
    assert len(fakes) == 3 and fakes[0] == 0, fakes  # the first before update 1: every update had one registered
    assert run.learner.counters.updates == 4 and run.disc.counters.updates == 4
    for name, snap in snaps.items():
        assert "fake-actor" in snap["registered"] and "fake-actor" not in snap["counted"], (name, snap)
        assert snap["timed_out_total"] == 0, (name, snap)
    for svc in (run.learner, run.disc):
        assert all(h["service/chunks"] == 2 for h in svc.stats_history), svc.name
        assert svc.assembler.timed_out_total == 0
    # honest rollouts: the poisoning guard drops nothing (item 3)
    assert all(h["service/outlier_chunks"] == 0 for h in run.learner.stats_history)
    for name, (family,) in waits.items():  # no round waited for the fake (bucket 60 s: every round below it)
        below = {s.labels["le"]: s.value for s in family.samples if s.name.endswith("_bucket")}
        assert below["60.0"] == below["+Inf"] == 4, (name, below)


def test_slow_discriminator_is_back_pressure_not_the_end(
    ray_session_two_cpus, redis_url, tmp_path, monkeypatch, scrape, metric, tiny_cfg
):
    """issue 32 item 2: a discriminator slower than the learner (its updates delayed, at most
    1 round buffered ahead) holds the actors back (RESOURCE_EXHAUSTED with a retry-after,
    which they wait on) instead of ending their loops: the run ends with every update of both
    services."""
    from services.discriminator.server import DiscriminatorService

    real_update = DiscriminatorService.update

    def slow_update(self, batch):
        stats = real_update(self, batch)
        # The artificial delay (nothing else of the update changes): the first update lasts
        # until the learner has run so far ahead that an actor was told to wait (bounded), the
        # others 0.5 s; so the back-pressure is exercised however fast this machine is.
        deadline = time.monotonic() + 120
        while (
            not self.metrics.registry.get_sample_value("teamhoi_discriminator_chunks_total", {"outcome": "ahead"})
            and time.monotonic() < deadline
        ):
            time.sleep(0.05)
        time.sleep(0.5)
        return stats

    monkeypatch.setattr(DiscriminatorService, "update", slow_update)
    monkeypatch.setenv("TEAMHOI_MAX_FUTURE_ROUNDS", "1")  # InputLimits.from_env, as the services read it
    iterations = 6
    cfg = tiny_cfg(tmp_path, [1, 2], iterations=iterations)
    run = service_run(cfg, redis_url, [[1, 2], [2]], "slowdisc")
    try:
        run.start()
        assert run.disc.limits.max_future_rounds == 1
        run.run_until(iterations, timeout_s=300)
        run._wait_discriminator(iterations)
        disc_text = scrape(run.disc.metrics_server.port)
    finally:
        run.stop()
    assert run.learner.counters.updates == iterations and run.disc.counters.updates == iterations
    ahead = metric(disc_text, 'teamhoi_discriminator_chunks_total{outcome="ahead"}')
    assert ahead > 0  # the back-pressure was exercised: the old answer here ended the actor loops
    c = run.disc.counters
    assert (c.accepted, c.invalid, c.stale) == (iterations * 3, 0, 0)
    assert run.disc.assembler.timed_out_total == 0 and run.actor_restarts == 0
    assert all(h["service/outlier_chunks"] == 0 for h in run.learner.stats_history)


def test_redis_killed_and_restarted_mid_run(scrape, metric, ray_session_two_cpus, tmp_path, tiny_cfg):
    server = RedisServer().start()
    port, password = server.port, server.password
    cfg = tiny_cfg(tmp_path, [1, 2], iterations=6)
    run = service_run(cfg, server.url, [[1, 2]], "redis-kill")
    events: dict[str, float] = {}

    def fault(r):
        nonlocal server
        if "killed" not in events and r.learner.counters.updates >= 2:
            os.kill(server.proc.pid, signal.SIGKILL)  # no goodbye: connections just drop
            server.stop()
            events["killed"] = time.monotonic()
            events["killed_at_update"] = r.learner.counters.updates
        elif "killed" in events and "restarted" not in events and time.monotonic() - events["killed"] > 3.0:
            server = RedisServer(port=port, password=password).start()  # same port, empty (no persistence)
            events["restarted"] = time.monotonic()

    try:
        run.start()
        run.run_until(6, on_tick=fault, timeout_s=300)
        failures = metric(scrape(run.learner.metrics_server.port), "teamhoi_learner_publish_failures_total ")
        republished = metric(scrape(run.learner.metrics_server.port), "teamhoi_learner_republishes_total ") + metric(
            scrape(run.disc.metrics_server.port), "teamhoi_discriminator_republishes_total "
        )
    finally:
        run.stop()
        server.stop()
    assert "restarted" in events, events
    assert run.learner.counters.updates == 6 and run.learner.version == 6
    assert run.disc.counters.updates >= 5  # the discriminator may finish its last round after the learner
    # While Redis was away something had to give: a publication retried or a version re-published.
    assert failures + republished >= 1, (failures, republished)
    assert run.learner.counters.invalid == 0


def test_flushall_mid_run(scrape, metric, ray_session_two_cpus, tmp_path, tiny_cfg):
    with RedisServer() as server:
        cfg = tiny_cfg(tmp_path, [1, 2], iterations=5)
        run = service_run(cfg, server.url, [[1, 2]], "flush")
        flushed = {}

        def flush(r):
            if not flushed and r.learner.counters.updates >= 2:
                redis_lib.Redis.from_url(server.url).flushall()
                flushed["at"] = r.learner.counters.updates

        try:
            run.start()
            run.run_until(5, on_tick=flush, timeout_s=300)
            republished = metric(scrape(run.learner.metrics_server.port), "teamhoi_learner_republishes_total ")
            latest = run.learner.store.latest_version()
        finally:
            run.stop()
    assert flushed
    assert run.learner.counters.updates == 5 and latest == 5
    # The flush took `latest` away; unless the next update published first, the watchdog put it back.
    assert republished >= 1 or flushed["at"] < 5


# ---------------------------------------------------------------------------- trainer callbacks


def test_service_runs_the_trainer_callbacks_as_the_trainer_does(ray_session_two_cpus, redis_url, tmp_path, tiny_cfg):
    """Polyak averaging and snapshot selection (teamhoi.train.callbacks) run in the learner
    service after every update as in the single-process trainer: the same judged episodes
    (sent by the actor with each group's chunk), the average in the learner checkpoint, the
    selection state beside it, and the `ppo/clip` / `selection/*` statistics logged."""
    from services.run.launcher import ServiceRun
    from teamhoi.train.checkpoint import load_newest
    from teamhoi.train.single_process import SingleProcessTrainer

    extra = {"seed": 5, "shaping.select_best_window": 2, "shaping.policy_average_decay": 0.5, "envs.episode_length": 8}
    cfg = tiny_cfg(tmp_path / "svc", [1, 2], iterations=4, **extra)
    run = ServiceRun(
        cfg,
        ServiceSettings(redis_url=redis_url, key_prefix="callbacks"),
        [[1, 2]],
        run_dir=tmp_path / "svc",
        manage_ray=False,
    )
    try:
        run.start()
        run.run_until(4, timeout_s=240)
    finally:
        run.stop()
    state = load_newest(tmp_path / "svc")[1]
    assert state["learner"]["average"] is not None
    history = state["selection"]["history"]
    assert len(history) == 2 and state["selection"]["window"] == 2

    trainer = SingleProcessTrainer(tiny_cfg(tmp_path / "sp", [1, 2], iterations=4, **extra))
    single = [trainer.iteration() for _ in range(4)]
    expected = trainer.selector.state_dict()["history"]
    # Episodes end at the same steps in both (fixed episode length): the same groups and
    # counts; r_form values as close as the two hosts' float paths allow.
    assert [sorted(h) for h in history] == [sorted(h) for h in expected] and any(expected)
    for got, want in zip(history, expected):
        for group, values in want.items():
            assert len(got[group]) == len(values), group
            np.testing.assert_allclose(got[group], values, rtol=1e-3, atol=1e-4, err_msg=str(group))
    records = [r.metrics for r in run.records]
    for key in ("ppo/clip", "ppo/log_std", "ppo/learning_rate"):
        assert all(key in m for m in records), key
    scored = [i for i, m in enumerate(single) if "selection/score" in m]
    assert scored, "no window had a finished episode of every group: the test judges nothing"
    assert [i for i, m in enumerate(records) if "selection/score" in m] == scored


# -- learner groups (issue 27) ------------------------------------------------------------
# With learner.replicas = 2 and amp.replicas = 2 the services' learners are rank 0 of two
# groups of local follower processes, and the first update equals the single-process
# trainer's (same seed, max_policy_lag 0), as the one-process service's does above.


def test_first_iteration_with_two_replicas_matches_single_process(ray_session_two_cpus, redis_url, tmp_path, tiny_cfg):
    from teamhoi.train.single_process import SingleProcessTrainer

    cfg = tiny_cfg(tmp_path / "svc", [1, 2], iterations=1, seed=3, **{"learner.replicas": 2, "amp.replicas": 2})
    run = service_run(cfg, redis_url, [[1, 2]], "group")
    try:
        run.start()
        assert [g.kind for g in run.groups] == ["ppo", "disc"]
        procs = [p for g in run.groups for p in g.procs]
        assert len(procs) == 2 and all(p.is_alive() for p in procs)
        run.run_until(1, timeout_s=240)
    finally:
        run.stop()
    assert not any(p.is_alive() for p in procs)  # the followers exit with the run
    service = run.records[0].metrics

    trainer = SingleProcessTrainer(tiny_cfg(tmp_path / "sp", [1, 2], iterations=1, seed=3))
    single = trainer.iteration()
    skip = ("update_seconds", "samples_per_s", "sample_passes_per_s")
    keys = [k for k in service if k.startswith(("ppo/", "loss/ppo", "amp/")) and not k.endswith(skip)]
    for required in ("ppo/advantage_std_before/n2", "ppo/samples", "ppo/grad_norm", "loss/ppo_value_loss"):
        assert required in keys and required in single, required
    for k in keys:
        if k in single:
            np.testing.assert_allclose(service[k], single[k], rtol=1e-4, atol=1e-6, err_msg=k)
    # After the update both groups' rank 0 holds the one-process learners' weights. The
    # attention key biases are the exception: softmax ignores a shift shared by all keys,
    # so their gradient is rounding noise, which Adam turns into steps of about the
    # learning rate of either sign; they agree within 2 x lr x steps.
    for group_learner, one in ((run.learner.ppo.learner, trainer.learner), (run.disc.disc.learner, trainer.disc)):
        ref = one.model.state_dict()
        opt = getattr(one, "optimizer", None)
        noise = (
            0.0
            if opt is None
            else 2.0 * opt.param_groups[0]["lr"] * max(float(st["step"]) for st in opt.state.values())
        )
        for k, v in group_learner.model.state_dict().items():
            tol = max(1e-5, noise) if k.endswith("attn.k.bias") else 1e-5
            assert torch.allclose(v.double(), ref[k].double(), atol=tol, rtol=0), (
                f"{k} differs by {float((v.double() - ref[k].double()).abs().max())}"
            )
    assert run.disc.disc.discriminator_version == 1
