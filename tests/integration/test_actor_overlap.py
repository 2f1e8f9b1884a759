"""Actors submit while the next collection runs (issue 36, docs/services.md "Large clusters"):
a real learner service (gRPC on loopback, a redis-server) whose SubmitChunk is slowed, and a
RolloutWorker in this process (real MuJoCo environments, weights from Redis). Under
max_policy_lag 1 the actor collects round k+1 while round k's Submits wait for their replies
(one round in flight), and the learner gets every chunk exactly once, in order; under lag 0
no collect starts before the round before it is sent (the next round needs the version it
makes); under lag 1 a learner restarted from an older checkpoint mid-round is followed back
once the round in flight is sent."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import pytest

from services.learner.server import LearnerService
from services.update.learners import build_run_learners
from services.wire.proto import service_pb2
from services.wire.settings import ServiceSettings

pytestmark = pytest.mark.integration

TEAM_SIZES = [1, 2]
# The held Submit gives up after this (the test then fails), below the actor's deadline for it
# (no retry: each chunk is sent once); minutes, for a loaded machine.
HOLD_TIMEOUT_S = 300.0
SUBMIT_DEADLINE_S = 600.0


class Received(NamedTuple):
    service: int  # id() of the LearnerService that answered
    env_group: str
    policy_version: int
    sequence: int
    outcome: str


@dataclass
class SubmitLog:
    """What the slowed service saw: each Submit's chunk id and outcome, in arrival order, and
    how often a Submit and a collect of the actor were under way together."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    in_flight: int = 0
    collecting: bool = False
    collects_done: int = 0
    overlaps: int = 0  # a Submit arrived during a collect, or a collect started during a Submit
    collects_done_while_held: int = 0
    received: list[Received] = field(default_factory=list)  # in arrival order
    # Submits to a service that made this many updates wait until `restarting` (the test
    # stops it then): it makes no later update, however fast the actor.
    hold_after_updates: int | None = None
    restarting: threading.Event = field(default_factory=threading.Event)
    next_collect_done: threading.Condition = field(init=False)

    def __post_init__(self) -> None:
        self.next_collect_done = threading.Condition(self.lock)


def _slowed_learner(monkeypatch, submits: SubmitLog, hold_first: bool, delay_s: float):
    """LearnerService.rpc_submit after `delay_s`; with `hold_first` the first Submit (round 0's
    first chunk) waits, besides, until the actor has collected round 1: an actor that waited
    for round 0's replies before collecting again never gets there (the hold times out)."""
    real_submit = LearnerService.rpc_submit

    def slowed_submit(self, request, context):
        with submits.lock:
            submits.in_flight += 1
            submits.overlaps += submits.collecting
            if hold_first and not submits.received and submits.in_flight == 1:
                submits.next_collect_done.wait_for(lambda: submits.collects_done >= 2, HOLD_TIMEOUT_S)
                submits.collects_done_while_held = submits.collects_done
        if submits.hold_after_updates is not None and self.counters.updates >= submits.hold_after_updates:
            submits.restarting.wait(HOLD_TIMEOUT_S)
        try:
            time.sleep(delay_s)
            reply = real_submit(self, request, context)
        finally:
            with submits.lock:
                submits.in_flight -= 1
        outcome = service_pb2.SubmitOutcome.Name(reply.outcome)
        with submits.lock:
            submits.received.append(
                Received(id(self), request.id.env_group, request.id.policy_version, request.id.sequence, outcome)
            )
        return reply

    monkeypatch.setattr(LearnerService, "rpc_submit", slowed_submit)


def _observe_collects(worker, submits: SubmitLog) -> None:
    real_collect = worker.sampler.collect

    def collect(*args, **kwargs):
        with submits.lock:
            submits.collecting = True
            submits.overlaps += bool(submits.in_flight)
        try:
            return real_collect(*args, **kwargs)
        finally:
            with submits.lock:
                submits.collecting = False
                submits.collects_done += 1
                submits.next_collect_done.notify_all()

    worker.sampler.collect = collect


def _learner(cfg, settings, version: int = 0, address: str | None = None) -> LearnerService:
    """A learner service at `version` (a learner restarted from its checkpoint of that version
    serves it: it publishes it with rewind, as a start)."""
    built = build_run_learners(cfg)
    built.ppo.policy_version = version
    return LearnerService(cfg, built.ppo, settings, expected_actors=1, address=address).start()


def _run(
    tiny_cfg,
    tmp_path,
    redis_url,
    prefix: str,
    lag: int,
    iterations: int,
    submits: SubmitLog,
    back_to: tuple[int, int] | None = None,
):
    """The learner service and one actor (its collects observed) until the service made
    version `iterations`; returns the service, stopped. `back_to` (after, version): once the
    service made `after` updates it is stopped and one restarted from a checkpoint of
    `version` serves on its address instead (the learner went back)."""
    from services.actor.worker import RolloutWorker

    cfg = tiny_cfg(tmp_path, TEAM_SIZES, iterations=iterations, max_policy_lag=lag, **{"amp.enabled": "false"})
    settings = replace(
        ServiceSettings(redis_url=redis_url),
        key_prefix=prefix,
        node_weight_cache=False,
        submit_deadline_s=SUBMIT_DEADLINE_S,
    )
    svc = _learner(cfg, settings)
    if back_to is not None:
        submits.hold_after_updates = back_to[0]
    worker = None
    ended: dict = {}
    thread = None
    try:
        worker = RolloutWorker(cfg.to_dict(), 0, "actor-0", TEAM_SIZES, settings, svc.address, None)
        assert worker.max_policy_lag == lag
        _observe_collects(worker, submits)

        def act():
            try:
                ended["status"] = worker.run(max_rounds=iterations)
            except BaseException as exc:  # reported below
                ended["error"] = exc

        thread = threading.Thread(target=act, daemon=True)
        thread.start()
        deadline = time.monotonic() + 900
        while svc.version < iterations:
            assert svc.failed is None, svc.failed
            # a chunk older than the lag allows: collected with weights the actor should not use
            assert all(r.outcome != "SUBMIT_STALE" for r in submits.received), submits.received
            if back_to is not None and svc.counters.updates >= back_to[0]:
                submits.restarting.set()
                svc.stop()
                svc = _learner(cfg, settings, back_to[1], svc.address)
                back_to = None
            assert thread.is_alive(), ended
            assert time.monotonic() < deadline, (svc.counters, ended)
            time.sleep(0.05)
    finally:
        if worker is not None:
            worker.stop()
            if thread is not None:
                thread.join(timeout=120)
            worker.close()
        svc.stop()
    assert "error" not in ended, ended
    return svc


def _assert_each_chunk_once_in_order(received: list[Received], rounds: int) -> None:
    """`rounds` chunks of each env group, in the order they were made, all accepted."""
    for group in {r.env_group for r in received}:
        ids = [(r.policy_version, r.sequence) for r in received if r.env_group == group]
        assert len(ids) == rounds and ids == sorted(set(ids)), (group, ids)
    assert {r.outcome for r in received} == {"SUBMIT_ACCEPTED"}, received
    assert len(received) == rounds * len(TEAM_SIZES)


def test_with_lag_1_the_actor_collects_the_next_round_while_its_submits_wait(
    tiny_cfg, tmp_path, redis_url, monkeypatch
):
    iterations = 4
    submits = SubmitLog()
    _slowed_learner(monkeypatch, submits, hold_first=True, delay_s=0.5)
    svc = _run(tiny_cfg, tmp_path, redis_url, "overlap-lag1", 1, iterations, submits)
    # round 1 was collected while round 0's first Submit waited for its reply
    assert submits.collects_done_while_held >= 2 and submits.overlaps >= 1, submits
    _assert_each_chunk_once_in_order(submits.received, iterations)
    assert svc.counters.accepted == iterations * len(TEAM_SIZES) and svc.counters.duplicate == 0
    assert svc.counters.updates == iterations


def test_with_lag_0_no_collect_starts_while_a_submit_waits(tiny_cfg, tmp_path, redis_url, monkeypatch):
    iterations = 3
    submits = SubmitLog()
    _slowed_learner(monkeypatch, submits, hold_first=False, delay_s=0.5)
    svc = _run(tiny_cfg, tmp_path, redis_url, "overlap-lag0", 0, iterations, submits)
    assert submits.collects_done == iterations and submits.overlaps == 0, submits
    _assert_each_chunk_once_in_order(submits.received, iterations)
    assert svc.counters.accepted == iterations * len(TEAM_SIZES) and svc.counters.updates == iterations


@pytest.mark.parametrize("delay_s", [0.5, 0.05])
def test_with_lag_1_a_learner_gone_back_mid_round_is_followed_and_gets_each_chunk_once(
    tiny_cfg, tmp_path, redis_url, monkeypatch, caplog, delay_s
):
    """The learner stopped after update 3 (Submits in flight or the next round being
    collected) and restarted from its checkpoint of version 1: the actor's Submits find it
    (unregistered: register again, it serves v1), the main loop follows it back once the round
    in flight is sent, drops the round collected meanwhile (the timeline the learner forgot)
    and collects again from v1; the restarted learner gets each of those rounds' chunks once,
    in order, and goes on to the end. Submits slowed by `delay_s`: 0.5 s, the actor collects
    while they wait; 0.05 s, it seldom waits for weights within its lag, so its subscription
    holds announcements of versions the restart removed (none may end its wait for v2)."""
    import logging

    caplog.set_level(logging.WARNING, logger="services.actor.worker")
    iterations = 5
    submits = SubmitLog()
    _slowed_learner(monkeypatch, submits, hold_first=False, delay_s=delay_s)
    svc = _run(tiny_cfg, tmp_path, redis_url, f"overlap-back-{delay_s}", 1, iterations, submits, back_to=(3, 1))
    assert svc.version == iterations and svc.counters.updates == iterations - 1
    said = [r.getMessage() for r in caplog.records]
    assert any(m.startswith("learner serves v1, older than this actor's") for m in said), said
    _assert_each_chunk_once_in_order([r for r in submits.received if r.service == id(svc)], iterations - 1)


def test_a_rewind_between_the_wait_and_the_fetch_is_waited_out(tiny_cfg, tmp_path, redis_url, caplog):
    """The wait for v2 ended, then a learner restarted from its checkpoint of v1 published it
    with rewind before the actor fetched: the newest is v1, older than the round may use. The
    actor does not collect with it: it waits again until v2 is made anew, and uses that."""
    import logging

    from services.actor.worker import RolloutWorker
    from services.weights.weight_store import WeightStore

    caplog.set_level(logging.WARNING, logger="services.actor.worker")
    prefix = "overlap-fetch-rewind"
    cfg = tiny_cfg(tmp_path, TEAM_SIZES, iterations=3, max_policy_lag=0, **{"amp.enabled": "false"})
    settings = replace(ServiceSettings(redis_url=redis_url), key_prefix=prefix, node_weight_cache=False)
    svc = _learner(cfg, settings)
    store = WeightStore(redis_url, "policy", prefix=prefix)
    worker = None
    republisher = None
    try:
        worker = RolloutWorker(cfg.to_dict(), 0, "actor-0", TEAM_SIZES, settings, svc.address, None)
        _, blob = store.fetch_bytes(0)
        store.publish_bytes(1, blob)
        store.publish_bytes(2, blob)
        waits = []
        real_wait = worker.policy_weights.wait_for_version

        def wait_then_go_back(*args, **kwargs):
            result = real_wait(*args, **kwargs)
            if not waits:  # the learner went back to v1 after this wait ended, and makes v2 again later
                store.publish_bytes(1, blob, rewind=True, start=True)
                nonlocal republisher
                republisher = threading.Timer(0.5, lambda: store.publish_bytes(2, blob))
                republisher.start()
            waits.append(store.latest_version())  # what the fetch after this wait finds
            return result

        worker.policy_weights.wait_for_version = wait_then_go_back
        worker._sync_policy(2)
        assert worker.sampler.policy_version == 2
        assert waits == [1, 2], waits  # the first wait's v2 gone at its fetch; the second wait's made anew
        said = [r.getMessage() for r in caplog.records]
        assert any(m.startswith("policy v1 fetched, older than the v2 waited for") for m in said), said
    finally:
        if republisher is not None:
            republisher.join(timeout=30)
        if worker is not None:
            worker.close()
        store.close()
        svc.stop()
