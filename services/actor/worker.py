"""The rollout actor: environments grouped by team size + batched policy inference
(`teamhoi.rl.rollout.Sampler`), streaming chunks to the learner and AMP windows to the
discriminator service, weights from Redis.

`RolloutWorker` is a plain class (unit-testable in-process); the launcher wraps it with
`ray.remote(max_restarts=...)`. One iteration of `run()`:

1. wait until the policy version it must collect with is published (pub/sub with a polling
   fallback): iteration k needs version >= k - max_policy_lag (0: synchronous PPO);
2. fetch the newest policy weights it does not have, and the newest discriminator weights
   (never waits for those: style rewards use the version last fetched, stamped per chunk);
3. `Sampler.collect()`: horizon T of every env group, task + blended style rewards;
4. send one TrajectoryChunk per env group to the learner and one AmpWindowBatch per group
   to the discriminator service.

Redis faults (docs/reliability.md): while Redis is unreachable or has lost the weights
(restart without persistence, FLUSHALL) the actor keeps the weights it has and retries
with capped back-off for up to `weight_wait_timeout_s`; the services re-publish their
current versions, so a wait ends as soon as Redis is back.

Restarts: Ray re-runs `__init__` after a crash. The actor id is stable (given by the
launcher), its incarnation is counted in Redis, it registers again and starts from the
newest published version; chunks it re-sends for a version it had already sent are
deduplicated by the services (same ChunkId).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import grpc
import ray
import redis
import torch

from services.weights.weight_store import WeightNotFound, WeightStore
from services.wire.auth import client_channel, target_host
from services.wire.codec import ChunkMeta, amp_to_proto, chunk_to_proto
from services.wire.grpc_util import channel_options, retry_after_s
from services.wire.limits import MAX_EPISODE_ENDS_PER_CHUNK
from services.wire.metrics import ActorMetrics
from services.wire.node_metrics import NodeMetrics, metrics_folder
from services.wire.proto import service_pb2, service_pb2_grpc, trajectory_pb2
from services.wire.settings import ServiceSettings
from teamhoi.config import TrainConfig
from teamhoi.rl.rollout import Sampler

log = logging.getLogger(__name__)

# RESOURCE_EXHAUSTED is not retried when it is a refusal beyond a cap (docs/reliability.md):
# sending the same message again cannot succeed (a message above the size limit is refused
# the same way). With a retry-after (grpc_util.abort_retry_after) it is back-pressure: the
# discriminator is too far behind this chunk's round; the actor waits and sends it again.
_RETRYABLE = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
BACKPRESSURE_MAX_DELAY_S = 5.0  # cap of the back-off while a service asks to wait


def _redis_errors() -> tuple[type[BaseException], ...]:
    return (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError, redis.exceptions.BusyLoadingError)


def _progress_mark(progress):
    """progress() or None when it cannot say (Redis away: no evidence either way)."""
    if progress is None:
        return None
    try:
        return progress()
    except Exception:  # noqa: BLE001 - a failed look is no progress, never an error of the call
        return None


class ChunkSequences:
    """The `sequence` of every chunk an actor sends: the last part of its dedup key (actor,
    env group, policy version, sequence; docs/services.md), the chunk's index among its
    (env group, policy version)'s in this incarnation, so a restarted actor re-sending a
    version its previous incarnation sent is a DUPLICATE.

    Bounded (issue 36): within one timeline versions only grow, so after each round the
    counts of versions older than the oldest it sent are forgotten (`prune`) and the map
    holds one round's groups. A rewound learner (restarted from an older checkpoint) takes the
    actor back to versions it sent before, whose counts are gone: `rewind` starts a new
    timeline whose sequences lie past every one of the earlier timelines (the timeline's
    index above the low TIMELINE_SHIFT bits), so a discriminator that kept running, whose
    dedup table still holds what this actor sent at those versions, accepts the new
    timeline's chunks instead of calling them DUPLICATE."""

    TIMELINE_SHIFT = 32  # a timeline's chunks per (group, version) stay far below 2**32

    def __init__(self) -> None:
        self._counts: dict[tuple[str, int], int] = {}
        self.timeline = 0

    def __len__(self) -> int:
        return len(self._counts)

    def next(self, group: str, version: int) -> int:
        """The sequence of the next chunk of (group, version)."""
        return (self.timeline << self.TIMELINE_SHIFT) + self._counts.get((group, version), 0)

    def sent(self, group: str, version: int) -> None:
        """One chunk of (group, version) went out."""
        self._counts[(group, version)] = self._counts.get((group, version), 0) + 1

    def prune(self, oldest_version: int | None) -> None:
        """Forget the counts of versions older than `oldest_version` (the oldest this round sent)."""
        if oldest_version is None:
            return
        for key in [k for k in self._counts if k[1] < oldest_version]:
            del self._counts[key]

    def rewind(self) -> None:
        """The learner went back to an older version: a new timeline (class docstring)."""
        self.timeline += 1
        self._counts.clear()


def group_name(team_size: int, table: str) -> str:
    """The env group's id in ChunkId.env_group (unique within the actor, readable in logs);
    no one parses it: team size and table travel as the chunk's typed fields."""
    return f"n{team_size}/{table}"


def episode_ends_to_send(values) -> list[float]:
    """One env group's finished episodes' r_form, at most what the learner accepts."""
    if len(values) > MAX_EPISODE_ENDS_PER_CHUNK:
        log.warning(
            "%d episodes ended in one env group's collect; the chunk carries the first %d for snapshot selection",
            len(values),
            MAX_EPISODE_ENDS_PER_CHUNK,
        )
        values = values[:MAX_EPISODE_ENDS_PER_CHUNK]
    return [float(v) for v in values]


@dataclass(frozen=True)
class RoundMessage:
    """One env group's share of a round: its TrajectoryChunk for the learner and, with a
    discriminator, its AmpWindowBatch (both encoded, compressed as the settings say)."""

    env_group: str
    policy_version: int
    chunk: trajectory_pb2.TrajectoryChunk
    windows: trajectory_pb2.AmpWindowBatch | None


class RoundSender:
    """The Submits of one round in a background thread, while the actor collects the next
    (issue 36: under max_policy_lag >= 1 round k+1 may be collected with the weights round k
    was, so the actor need not wait for round k's replies). At most one round in flight:
    `start` of the next waits for the previous one (bounded memory: one round's messages).
    An error of the thread is kept and raised by `wait` in the caller's thread, the actor's
    main loop (never swallowed)."""

    def __init__(self, name: str) -> None:
        self._name = name
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def start(self, send: Callable[[], None]) -> None:
        if self._thread is not None:
            raise RuntimeError("a round is still in flight: wait() for it first")

        def run() -> None:
            try:
                send()
            except BaseException as exc:  # noqa: BLE001 - raised again in the main loop by wait()
                self._error = exc

        self._thread = threading.Thread(target=run, name=self._name, daemon=True)
        self._thread.start()

    def wait(self) -> None:
        """Until the round in flight (if any) is sent; raises what its thread raised."""
        self.join()
        self._thread = None
        error, self._error = self._error, None
        if error is not None:
            raise error

    def join(self) -> None:
        """Until the round in flight is sent (stop / close: its error, if any, stays for `wait`)."""
        thread = self._thread
        if thread is not None:
            thread.join()


class RolloutWorker:
    def __init__(
        self,
        cfg_dict: dict,
        actor_index: int,
        actor_id: str,
        team_sizes: list[int],
        settings: ServiceSettings,
        learner_address: str,
        discriminator_address: str | None,
    ):
        logging.basicConfig(level=settings.log_level, format=f"%(levelname)s {actor_id} %(name)s: %(message)s")
        self.cfg = TrainConfig.from_dict(cfg_dict)
        if self.cfg.torch_threads:
            torch.set_num_threads(self.cfg.torch_threads)
        self.settings = settings
        self.actor_id = actor_id
        self.actor_index = int(actor_index)
        self.team_sizes = list(team_sizes)
        self.policy_store = WeightStore(settings.redis_url, "policy", prefix=settings.key_prefix)
        self.disc_store = WeightStore(settings.redis_url, "discriminator", prefix=settings.key_prefix)
        self._stop = threading.Event()
        self.incarnation = (
            int(
                self._redis_retry(
                    "incarnation",
                    lambda: self.policy_store._r.incr(f"{settings.key_prefix}:actor:{actor_id}:incarnation"),
                )
            )
            - 1
        )
        # Where this actor reads weights: its node's copy (one process per node fetches each
        # version from Redis, services/weights/node_weights.py) or Redis itself.
        self.policy_weights, self.disc_weights = self.policy_store, self.disc_store
        if settings.node_weight_cache:
            from services.weights.node_weights import NodeWeightCache

            self.policy_weights = NodeWeightCache(
                self.policy_store, settings.weight_cache_root, poll_s=settings.weight_poll_s
            )
            self.disc_weights = NodeWeightCache(
                self.disc_store, settings.weight_cache_root, poll_s=settings.weight_poll_s
            )
        self.sampler = Sampler(self.cfg, actor_index=self.actor_index, team_sizes=self.team_sizes)
        self.groups = [group_name(g.team_size, g.table) for g in self.sampler.groups]
        opts = channel_options(settings.max_message_bytes)

        self._learner_channel = client_channel(learner_address, opts, settings.auth_token, settings.tls)
        self.learner = service_pb2_grpc.LearnerStub(self._learner_channel)
        # Sharded ingress (docs/services.md): the learner replica that owns each env group,
        # from the Register reply ("" = rank 0, the learner above); one channel per replica,
        # which verifies the replica's certificate as the learner's (the group's identity: a
        # replica's address is picked when it starts, no certificate can name it).
        self._learner_tls_name = target_host(learner_address)
        self._routes: dict[str, Any] = {}
        self._replica_channels: dict[str, tuple[grpc.Channel, Any]] = {}
        self._map_version = 0  # the ownership the routes follow
        self._map_seen = 0  # the newest one a reply named
        self.use_disc = discriminator_address is not None and self.sampler.use_amp
        self._disc_channel = (
            client_channel(discriminator_address, opts, settings.auth_token, settings.tls) if self.use_disc else None
        )
        self.disc = service_pb2_grpc.DiscriminatorStub(self._disc_channel) if self.use_disc else None
        # This process's metrics, served summed with the other actors of its node by one of
        # them (services/wire/node_metrics.py): the series do not grow with the actor count.
        self.metrics = ActorMetrics()
        self.node_metrics = (
            NodeMetrics(
                self.metrics.registry,
                metrics_folder(settings.weight_cache_root, settings.redis_url, settings.key_prefix),
                settings.metrics_host,
            )
            if settings.actor_metrics
            else None
        )
        self._sent = ChunkSequences()
        self._last_round: dict[str, list] = {}  # service -> the messages of the round sent last
        self._marks: dict[str, tuple[int, float, bool] | None] = {}  # service -> its publication seen last
        self._sender = RoundSender(f"{actor_id}-send")
        self.iterations_done = 0
        self.agent_steps = 0
        self.max_policy_lag = self.cfg.max_policy_lag
        self.next_round = self._register()
        log.info(
            "actor %s (index %d, incarnation %d, pid %d): groups %s, starts at policy v%d",
            actor_id,
            actor_index,
            self.incarnation,
            os.getpid(),
            self.groups,
            self.next_round,
        )

    # ------------------------------------------------------------------ control
    def _register_request(self) -> service_pb2.RegisterRequest:
        req = service_pb2.RegisterRequest(actor_id=self.actor_id, incarnation=self.incarnation)
        for g, name in zip(self.sampler.groups, self.groups):
            req.groups.add(env_group=name, team_size=g.team_size, num_envs=g.num_envs, table=g.table)
        return req

    def _register(self) -> int:
        """Register with both services; returns the policy version to collect with next."""
        req = self._register_request()
        reply = self._call(self.learner.Register, req, self.settings.control_deadline_s, "learner")
        self._route(reply)
        if self.disc is not None:
            self._call(self.disc.Register, req, self.settings.control_deadline_s, "discriminator")
        self.max_policy_lag = int(reply.max_policy_lag)
        return int(reply.policy_version)

    def _route(self, reply: service_pb2.RegisterReply) -> None:
        """Each env group's chunks to the replica the learner's reply names (a learner that
        names none, or "": to the learner itself)."""
        addresses = list(reply.shard_addresses) or [""] * len(self.groups)
        if len(addresses) != len(self.groups):
            raise RuntimeError(f"learner named {len(addresses)} shard addresses for {len(self.groups)} env groups")
        opts = channel_options(self.settings.max_message_bytes)
        for address in set(addresses) - set(self._replica_channels) - {""}:
            channel = client_channel(
                address, opts, self.settings.auth_token, self.settings.tls, tls_name=self._learner_tls_name
            )
            self._replica_channels[address] = (channel, service_pb2_grpc.LearnerStub(channel))
        for address in set(self._replica_channels) - set(addresses):
            self._replica_channels.pop(address)[0].close()
        self._routes = {
            name: self._replica_channels[a][1] if a else self.learner for name, a in zip(self.groups, addresses)
        }
        self._map_version = self._map_seen = max(self._map_seen, int(reply.shard_map_version))

    def _reroute(self) -> None:
        """A reply named a newer ownership than the routes follow: register with the learner
        again (between rounds) for the new addresses."""
        reply = self._call(self.learner.Register, self._register_request(), self.settings.control_deadline_s, "learner")
        self._route(reply)

    def _call(self, method, request, deadline_s: float, service: str, attempts: int = 20, progress=None):
        """Unary call with a deadline; retries transient failures with capped back-off, and
        waits out back-pressure (a retry-after answer) for as long as the service makes
        progress (`progress()`: a value that changes when it does, e.g. its published
        version): a discriminator rounds behind holds the actor back, never ends the run
        (issue 36). Without progress for weight_wait_timeout_s (as long as it waits for new
        weights) the service is stuck and the call raises."""
        delay = 0.2
        attempt = 0
        held_since = None
        seen = None
        while True:
            try:
                return method(request, timeout=deadline_s)
            except grpc.RpcError as exc:
                wait = retry_after_s(exc)
                if wait is not None and not self._stop.is_set():
                    now = time.monotonic()
                    mark = _progress_mark(progress)
                    if held_since is None or (mark is not None and mark != seen):
                        if held_since is None:
                            log.info("%s asks to wait (%s)", service, exc.details())
                        held_since, seen = now, mark
                    elif now - held_since > self.settings.weight_wait_timeout_s:
                        raise
                    self.metrics.backpressure_waits.labels(service).inc()
                    # the service's hint, doubled while it keeps asking, at most the cap
                    time.sleep(min(max(wait, delay), BACKPRESSURE_MAX_DELAY_S))
                    delay = min(delay * 2, BACKPRESSURE_MAX_DELAY_S)
                    continue
                attempt += 1
                if exc.code() not in _RETRYABLE or attempt >= attempts or self._stop.is_set():
                    raise
                log.warning(
                    "%s call failed (%s: %s); retry %d in %.1f s",
                    service,
                    exc.code().name,
                    exc.details(),
                    attempt,
                    delay,
                )
                time.sleep(delay)
                delay = min(delay * 2, 5.0)

    def _redis_retry(self, what: str, fn):
        """fn() retried while Redis is unreachable (restart, network), for at most
        weight_wait_timeout_s; the weights in use stay in use meanwhile."""
        deadline = time.monotonic() + self.settings.weight_wait_timeout_s
        delay = 0.2
        while True:
            try:
                return fn()
            except _redis_errors() as exc:
                if time.monotonic() > deadline or self._stop.is_set():
                    raise
                log.warning(
                    "%s: Redis unreachable (%s: %s); keeping the current weights, retry in %.1f s",
                    what,
                    type(exc).__name__,
                    exc,
                    delay,
                )
                time.sleep(delay)
                delay = min(2 * delay, 5.0)

    def _metrics_host(self) -> str:
        """Where Prometheus reaches its node's actor metrics (the node's IP when bound to a wildcard)."""
        host = self.settings.metrics_host
        if host in ("0.0.0.0", "::", ""):
            try:
                return ray.util.get_node_ip_address()
            except Exception:  # not inside Ray (unit use): the loopback is all there is
                return "127.0.0.1"
        return host

    def _publish_metrics(self) -> None:
        """This process's samples to its node's folder (after every round); it serves the
        node's endpoint if no process does (its leader died)."""
        if self.node_metrics is not None:
            self.node_metrics.publish()

    def pid(self) -> int:
        return os.getpid()

    def stop(self) -> None:
        self._stop.set()
        self._sender.join()  # its retries end on the stop; what it raised, run() raises

    def status(self) -> dict[str, Any]:
        return {
            "actor_id": self.actor_id,
            "incarnation": self.incarnation,
            "pid": os.getpid(),
            "iterations": self.iterations_done,
            "agent_steps": self.agent_steps,
            "policy_version": self.sampler.policy_version,
            "discriminator_version": self.sampler.discriminator_version,
            # the node's endpoint in the process that serves it (node_metrics), 0 in the others:
            # Prometheus scrapes one target per node
            "metrics_port": self.node_metrics.port if self.node_metrics else 0,
            "groups": list(self.groups),
            "metrics_host": self._metrics_host(),
        }

    # ------------------------------------------------------------------ weights
    def _sync_policy(self, min_version: int) -> None:
        """Use the newest published policy; block only while it is older than `min_version`
        (max_policy_lag 0: the version this round must be collected with)."""
        t0 = time.perf_counter()
        if self._have_policy and self.sampler.policy_version >= min_version:
            latest = self._redis_retry("policy", self.policy_weights.latest_version)
            if latest is None or latest <= self.sampler.policy_version:
                return  # within the lag and nothing newer announced (or Redis flushed): keep the weights
        while True:
            self._redis_retry(
                "policy",
                lambda: self.policy_weights.wait_for_version(
                    min_version,
                    self.settings.weight_wait_timeout_s,
                    poll_s=self.settings.weight_poll_s,
                    should_stop=lambda: self._stop.is_set() or self._learner_went_back() or self._new_start(),
                ),
            )
            if self.policy_weights.last_wait_polled:
                self.metrics.weight_poll_fallbacks.inc()
            try:
                header, state = self._redis_retry("policy", self.policy_weights.fetch_state_dict)  # newest
            except WeightNotFound:  # flushed between the wait and the fetch: wait for the re-publication
                log.warning("policy weights vanished from Redis (flush?); waiting for the learner to re-publish")
                continue
            if header.version >= min_version:
                break
            # A learner restarted from an older checkpoint published with rewind between the
            # wait and the fetch: the newest is older than this round may use. Wait again (it
            # ends when the learner makes min_version anew, or at once when it is older than
            # the policy held: `_learner_went_back`, followed by the main loop).
            log.warning(
                "policy v%d fetched, older than the v%d waited for (the learner went back meanwhile); waiting again",
                header.version,
                min_version,
            )
        self.sampler.set_policy(state, header.version)
        self._have_policy = True
        self.metrics.wait_seconds.observe(time.perf_counter() - t0)
        self.metrics.weight_fetches.labels("policy").inc()
        self.metrics.policy_version.set(header.version)

    def _learner_went_back(self) -> bool:
        """Redis' newest policy is older than ours: the learner restarted from an older
        checkpoint (it published with rewind) and will never publish the version awaited."""
        latest = self.policy_weights.latest_version()
        return latest is not None and latest < self.sampler.policy_version

    def _new_start(self) -> bool:
        """A service's newest publication is a start (a new incarnation, WeightHeader.start)
        not seen since this actor sent its last round: that incarnation may lack the round
        (it died with the process that had it), and would wait for it while this actor waits
        for the version that round makes (issue 38: a learner resumed at the version it had
        published). `_answer_restarts` sends the round again."""
        if not any(self._last_round.values()):
            return False
        for service in ("learner", "discriminator"):
            mark = self._publication(service)
            if mark is not None and mark[2] and mark != self._marks.get(service):
                return True
        return False

    def _answer_restarts(self) -> bool:
        """Each service's newest publication against the one seen last: a learner that came
        back older than this actor's policy is followed back, a (re)start's publication (an
        update's or the Redis watchdog's re-publication is the same process's) is answered by
        sending that service the last round again (the first message as a probe). Returns
        True when this actor collects again from an older version (rewound)."""
        for service in ("learner", "discriminator"):
            mark, seen = self._publication(service), self._marks.get(service)
            if mark is None or mark == seen:
                continue
            self._marks[service] = mark
            if service == "learner" and mark[0] < self.sampler.policy_version:
                self._follow_learner_back()  # restarted from an older checkpoint
                return True
            if mark[2]:
                self._resend_last_round(service)
                if self._follow_registration():
                    return True
        return False

    def _follow_learner_back(self) -> None:
        self._go_back(self._register())

    def _go_back(self, served: int) -> None:
        """Collect with the older version `served` of a learner restarted from a checkpoint,
        in a new timeline of chunk sequences (`ChunkSequences.rewind`)."""
        log.warning(
            "learner serves v%d, older than this actor's v%d (restarted from a checkpoint); collecting with v%d",
            served,
            self.sampler.policy_version,
            served,
        )
        self.next_round = served
        self._have_policy = False
        self._sent.rewind()

    def _sync_discriminators(self) -> None:
        """Take the newest discriminator weights without waiting; keep the ones in use when
        Redis has none (flushed, restarting). Only the very first fetch waits for v0."""
        if not self.sampler.use_amp:
            return
        deadline = time.monotonic() + self.settings.weight_wait_timeout_s
        while True:
            try:
                latest = self.disc_weights.latest_version()
                if latest is not None and self._have_disc and latest <= self.sampler.discriminator_version:
                    return
                if latest is not None:
                    header, state = self.disc_weights.fetch_state_dict(latest)
                    break
            except (WeightNotFound, *_redis_errors()) as exc:
                log.warning(
                    "discriminator weights unavailable (%s)%s",
                    exc,
                    "; keeping the ones in use" if self._have_disc else "",
                )
            if self._have_disc:
                return
            if time.monotonic() > deadline or self._stop.is_set():
                raise TimeoutError(
                    "no discriminator weights in Redis within weight_wait_timeout_s: the "
                    "discriminator service publishes v0 at start"
                )
            time.sleep(self.settings.weight_poll_s)
        self.sampler.set_discriminators(state, header.version)
        self._have_disc = True
        self.metrics.weight_fetches.labels("discriminator").inc()
        self.metrics.discriminator_version.set(header.version)

    _have_policy = False
    _have_disc = False

    # ------------------------------------------------------------------ streaming
    # Set by the round's Submits (the sender thread, `_submit`), read by the main loop after
    # the round is sent (`_follow_registration`): the Submits touch nothing the main loop
    # uses while it collects (the sampler, next_round, the policy it holds).
    _rewound = False  # the learner went back: the rest of this round belongs to a forgotten timeline
    _served: int | None = None  # the learner's version when a Submit registered again
    _round_version = 0  # the policy version the round being sent was collected with

    def _encode(self, result, groups) -> list[RoundMessage]:
        """The round's messages, one per env group (`groups`: the sampler's at the end of the
        collect); the first chunk carries the rollout metrics."""
        messages = []
        compress = self.settings.wire_compression
        for gi, (chunk, name, group) in enumerate(zip(result.chunks, self.groups, groups)):
            meta = ChunkMeta(
                self.actor_id, name, sequence=self._sent.next(name, chunk.policy_version), incarnation=self.incarnation
            )
            msg = chunk_to_proto(chunk, meta, compress=compress)
            if gi == 0:
                msg.rollout_metrics.update({k: float(v) for k, v in result.metrics.items()})
                msg.rollout_metrics["agent_steps"] = float(result.agent_steps)
            # this group's finished episodes, for the learner's snapshot selection
            msg.episode_end_r_form.extend(
                episode_ends_to_send(result.final_r_form.get((group.team_size, group.table), []))
            )
            windows = amp_to_proto(chunk, meta, compress=compress) if self.disc is not None else None
            messages.append(RoundMessage(name, chunk.policy_version, msg, windows))
        return messages

    def _start_send(self, result) -> None:
        """Send `result` from the sender thread (`RoundSender`); the round before must have
        been waited for (`_finish_send`)."""
        self._rewound = False
        self._served = None
        self._round_version = self.sampler.policy_version
        # What this round sends, kept until the next round: the last round's messages are
        # sent again to a service incarnation that lost them (`_await_the_end`).
        self._last_round = {"learner": [], "discriminator": []}
        self._marks = {service: self._publication(service) for service in self._last_round}
        groups = list(self.sampler.groups)  # the next collect may regroup (team_size_draw)
        oldest = min((c.policy_version for c in result.chunks), default=None)
        self._sender.start(lambda: self._send(self._encode(result, groups), oldest))

    def _finish_send(self) -> bool:
        """Wait for the round in flight (raising what its thread raised) and follow what its
        Submits learnt; True when the learner went back (the round collected meanwhile, if
        any, belongs to the timeline it forgot: collect again from `next_round`)."""
        self._sender.wait()
        return self._follow_registration()

    def _follow_registration(self) -> bool:
        """A Submit registered again (`_served`): follow a learner that serves an older
        version than the policy this actor holds (`_go_back`; True), or start the next round
        no earlier than the version it serves."""
        served, self._served = self._served, None
        if served is None:
            return False
        if served < self.sampler.policy_version:
            self._go_back(served)
            return True
        self.next_round = max(self.next_round, served)
        return False

    def _send(self, messages: list[RoundMessage], oldest_version: int | None) -> None:
        for message in messages:
            if self._rewound:  # the rest of this round belongs to a timeline the learner forgot
                break
            self._last_round["learner"].append(message.chunk)
            self._submit_chunk(message.chunk)
            if message.windows is not None:
                self._last_round["discriminator"].append(message.windows)
                self._submit(
                    "discriminator", self.disc.SubmitWindows, message.windows, progress=self.disc_store.latest_version
                )
            self._sent.sent(message.env_group, message.policy_version)
        self._sent.prune(oldest_version)
        if self._map_seen > self._map_version:
            self._reroute()

    def _submit_chunk(self, msg) -> str | None:
        """One TrajectoryChunk to its env group's owner; to the learner (rank 0) when that
        replica does not answer (it restarted elsewhere: the learner takes any group's chunk)
        or no longer owns the group after registering again."""
        stub = self._routes.get(msg.id.env_group, self.learner)
        if stub is not self.learner:
            try:
                # not sent again on this stub after registering again: the new reply may
                # name other owners, and the registration closes the channels of replicas
                # it no longer names (this one's among them)
                outcome = self._submit("learner", stub.SubmitChunk, msg, attempts=3, again_after_register=False)
            except grpc.RpcError as exc:
                if exc.code() not in _RETRYABLE:
                    raise
                log.warning("learner replica unreachable (%s); sending to the learner", exc.code().name)
                self._routes[msg.id.env_group] = self.learner
                outcome = None
            if outcome is not None or self._rewound:
                return outcome
        return self._submit("learner", self.learner.SubmitChunk, msg)

    def _submit(
        self, service: str, method, msg, progress=None, attempts: int = 20, again_after_register: bool = True
    ) -> str | None:
        """Send one message; returns its outcome ("accepted", "duplicate", "stale"), None when
        the service would not take it (registered again and the learner went back:
        `_rewound`, `_served`; or unregistered twice; or registered again with
        `again_after_register` off: the caller sends it where the new routes say)."""
        size = msg.ByteSize()
        try:
            reply = self._call(
                method, msg, self.settings.submit_deadline_s, service, attempts=attempts, progress=progress
            )
        except grpc.RpcError as exc:
            if exc.code() == grpc.StatusCode.FAILED_PRECONDITION:
                # Deregistered after missing a batch deadline, or the service was restarted
                # (forgot its registrations, maybe resumed an older checkpoint): register
                # again, then send this chunk once more unless the learner went back (a
                # restarted service still needs it; a round that is gone answers STALE).
                log.warning("%s: %s; registering again", service, exc.details())
                self.metrics.chunks_sent.labels(service, "unregistered").inc()
                # The main loop follows the served version once the round is sent
                # (`_follow_registration`): it may be collecting the next round meanwhile.
                self._served = self._register()
                if self._served < self._round_version:  # the learner went back: stop this round
                    self._rewound = True
                    return None
                if not again_after_register:
                    return None
                try:
                    reply = self._call(method, msg, self.settings.submit_deadline_s, service)
                except grpc.RpcError as again:
                    if again.code() != grpc.StatusCode.FAILED_PRECONDITION:
                        raise
                    self.metrics.chunks_sent.labels(service, "unregistered").inc()
                    return None
            else:
                raise
        self._map_seen = max(self._map_seen, int(reply.shard_map_version))
        outcome = service_pb2.SubmitOutcome.Name(reply.outcome).removeprefix("SUBMIT_").lower()
        self.metrics.chunks_sent.labels(service, outcome).inc()
        self.metrics.sent_bytes.labels(service).inc(size)
        return outcome

    # ------------------------------------------------------------------ the end of the run
    def _publication(self, service: str) -> tuple[int, float, bool] | None:
        """(version, time, start) of the service's newest publication in Redis (None: none,
        Redis away, or no discriminator): a service publishes at every update and once at
        every start, marked so (WeightHeader.start: the version it began or resumed at)."""
        if service == "discriminator" and self.disc is None:
            return None
        store = self.policy_store if service == "learner" else self.disc_store
        try:
            latest = store.latest_version()
            if latest is None:
                return None
            header = store.header(latest)
        except (WeightNotFound, *_redis_errors()):
            return None
        return header.version, header.time, header.start

    def _resend_last_round(self, service: str) -> None:
        """The last round's messages to `service` again: the first one as a probe (a service
        that has it answers DUPLICATE or STALE: nothing more is sent); when it was missing
        (ACCEPTED, after registering with a restarted service) every other one too."""
        msgs = self._last_round.get(service, [])
        if not msgs:
            return
        progress = self.disc_store.latest_version if service == "discriminator" else None

        def submit(msg):
            if service == "learner":
                return self._submit_chunk(msg)
            return self._submit(service, self.disc.SubmitWindows, msg, progress=progress)

        outcome = submit(msgs[0])
        if outcome != "accepted" or self._rewound:
            return
        log.warning("%s restarted after this actor's last round: sent it again (%d messages)", service, len(msgs))
        for msg in msgs[1:]:
            if submit(msg) is None and self._rewound:
                return

    def _await_the_end(self) -> bool:
        """After the run's last round: stay until stop() (the launcher stops the actors once
        the learner made its final update and the discriminator trained on the last round),
        so that a service restarted meanwhile still gets that round (docs/reliability.md,
        issue 38). A (re)started service's first publication is marked a start
        (WeightHeader.start) and stays the newest until its next update, which needs the
        round: a start not seen before is answered by sending that service the last round
        again (the first message as a probe); a learner that came back older than this
        actor's policy is followed back and the rounds from there are collected again.
        Updates send nothing: a run without restarts sends no message twice. Returns False
        to collect again, True to leave (stopped, or weight_wait_timeout_s passed: the
        launcher is gone)."""
        deadline = time.monotonic() + self.settings.weight_wait_timeout_s
        while not self._stop.is_set():
            if time.monotonic() > deadline:
                log.warning(
                    "actor %s: not stopped within weight_wait_timeout_s after its last round; leaving",
                    self.actor_id,
                )
                return True
            if self._answer_restarts():
                return False
            self._publish_metrics()  # the last round's sends; the node's endpoint if its leader died
            self._stop.wait(self.settings.weight_poll_s)
        return True

    # ------------------------------------------------------------------ main loop
    def run(self, max_rounds: int | None = None) -> dict[str, Any]:
        """Collect and stream until `stop()`; after the round before `max_rounds` (= the
        run's iteration budget: the learner makes no version >= it) stay, sending the last
        round again to a service that restarted, until `stop()` (`_await_the_end`)."""
        while not self._stop.is_set():
            k = self.next_round
            if max_rounds is not None and k >= max_rounds:
                if self._finish_send():
                    continue  # the last round's Submits found the learner gone back
                if self._await_the_end():
                    break
                continue
            try:
                self._sync_policy(max(k - self.max_policy_lag, 0))
            except InterruptedError:
                # the services are looked at once the round in flight is sent: its Submits
                # may be registering again, sending to the same services
                if self._finish_send():
                    continue
                if self._stop.is_set():
                    break
                if self._learner_went_back():
                    self._follow_learner_back()  # waiting for a version the restarted learner will not make
                else:
                    self._answer_restarts()  # a restarted service lacks the round sent last: again
                continue
            self._sync_discriminators()
            t0 = time.perf_counter()
            result = self.sampler.collect()
            self.metrics.rollout_seconds.observe(time.perf_counter() - t0)
            self.metrics.agent_steps.inc(result.agent_steps)
            # Round k-1's Submits ran while round k was collected (max_policy_lag >= 1; under
            # lag 0 they were waited for below). One round in flight at most.
            if self._finish_send():
                continue  # the learner went back: round k belongs to the timeline it forgot
            self._start_send(result)
            self.iterations_done += 1
            self.agent_steps += result.agent_steps
            self._publish_metrics()
            # Round k is done; a restarted actor may have been handed a newer version than k
            # (a learner gone back, found by its Submits, sets next_round back: _go_back).
            self.next_round = max(self.next_round, k + 1, self.sampler.policy_version + 1)
            if self.max_policy_lag == 0:
                self._finish_send()  # lag 0: the next round needs the version this one makes
        self._finish_send()
        return self.status()

    def close(self) -> None:
        self._stop.set()
        self._sender.join()  # before its channels close under it
        for weights in {
            id(w): w for w in (self.policy_weights, self.disc_weights, self.policy_store, self.disc_store)
        }.values():
            weights.close()
        for ch in (self._learner_channel, self._disc_channel, *(c for c, _ in self._replica_channels.values())):
            if ch is not None:
                ch.close()
        if self.node_metrics is not None:
            self.node_metrics.close()
