"""The common body of the learner and discriminator gRPC services.

Both services do the same thing around different learners: register actors, decode and
validate chunks (INVALID_ARGUMENT naming the field), deduplicate and batch them
(`BatchAssembler`), run one update per batch on a dedicated update thread (so Submit
RPCs return at once and never hit their deadline behind a long update), publish the new
weights to Redis, checkpoint, and export metrics. Subclasses supply `decode`, `update`,
`weights` and the checkpoint state.

Trust (docs/reliability.md): nothing a client sends is decoded before the sender is known
(registered actor, registered env group, matching team size), every buffer is capped
(`InputLimits`, `BatchAssembler` caps: RESOURCE_EXHAUSTED beyond), no single caller can hold
a round (a registration that never delivers is awaited by none and evicted when the table is
full; a chunk too far ahead of the discriminator is back-pressure, RESOURCE_EXHAUSTED with a
retry-after the actor waits on, grpc_util.abort_retry_after), every update is checked
(non-finite weights are rolled back, counted, never published or checkpointed), publishing
retries while Redis is away and a watchdog re-publishes the current version when Redis lost
it (flush, restart), and a failed checkpoint write (disk full) is a warning and a metric.
"""

from __future__ import annotations

import collections
import json
import logging
import threading
import time
from dataclasses import dataclass, fields
from typing import Any

import grpc
import torch

from services.update.assembler import (
    ACCEPTED,
    AHEAD,
    DUPLICATE,
    FUTURE,
    OVERFLOW,
    STALE,
    Batch,
    BatchAssembler,
    RoundState,
)
from services.update.learner_group import GroupLeader, LearnerGroupError
from services.update.round_state import round_state_to_proto
from services.weights.weight_store import WeightPermissionDenied, WeightStore, encode_state_dict
from services.wire.allocator import keep_freed_memory
from services.wire.codec import ChunkKey, ChunkSpec, ChunkValidationError
from services.wire.grpc_util import abort_invalid, abort_retry_after, add_health, bind, make_server, set_not_serving
from services.wire.limits import InputLimits, id_problem
from services.wire.metrics import ChunkServiceMetrics, MetricsServer, serve_metrics
from services.wire.proto import service_pb2
from services.wire.settings import ServiceSettings

log = logging.getLogger(__name__)

_HISTORY_PAGE = 100  # update statistics returned per Status call
# Back-off asked of an actor whose chunk is too far ahead of the discriminator's round: the
# discriminator makes one update in about that time or more; the actor caps its own back-off.
AHEAD_RETRY_S = 0.5

_OUTCOME = {
    ACCEPTED: service_pb2.SUBMIT_ACCEPTED,
    DUPLICATE: service_pb2.SUBMIT_DUPLICATE,
    STALE: service_pb2.SUBMIT_STALE,
}


# Update statistics a service (and a monitor of it) keeps in memory: enough for any reader
# that is not hours behind (the launcher reads them every 0.2 s, a remote monitor pages them
# by 100), bounded over a run of any length (issue 36: 20k iterations x ~100 figures each).
STATS_KEPT = 1024


class StatsHistory:
    """The statistics of updates 1..len(self) (index i = update i + 1, as a list's), of
    which the newest `keep` stay in memory; an index older than those raises IndexError."""

    def __init__(self, keep: int = STATS_KEPT):
        if keep < 1:
            raise ValueError(f"StatsHistory keeps at least one entry, got {keep}")
        self._kept: collections.deque = collections.deque(maxlen=int(keep))
        self._total = 0

    def __len__(self) -> int:
        return self._total

    @property
    def first_kept(self) -> int:
        """Index of the oldest entry still in memory."""
        return self._total - len(self._kept)

    def append(self, stats: dict[str, float]) -> None:
        self._kept.append(stats)
        self._total += 1

    def _slot(self, i: int) -> int:
        i = i + self._total if i < 0 else i
        if not self.first_kept <= i < self._total:
            raise IndexError(f"update statistics {i} not kept (kept: {self.first_kept}..{self._total - 1})")
        return i - self.first_kept

    def __getitem__(self, i):
        if isinstance(i, slice):  # an absolute range; what is no longer kept is left out
            start, stop, step = i.indices(self._total)
            return [self._kept[j - self.first_kept] for j in range(max(start, self.first_kept), stop, step)]
        return self._kept[self._slot(i)]

    def __iter__(self):
        return iter(self._kept)

    def truncate(self, n: int) -> None:
        """Forget the entries of index >= n (a service resumed from an older checkpoint redoes them)."""
        while self._total > max(n, 0) and self._kept:
            self._kept.pop()
            self._total -= 1
        self._total = min(self._total, max(n, 0))


@dataclass
class Counters:
    accepted: int = 0
    duplicate: int = 0
    stale: int = 0
    invalid: int = 0
    samples: int = 0
    updates: int = 0


# Submit outcomes with a Counters field (the others, e.g. "unregistered", "overflow", "ahead",
# are counted in the metrics only).
COUNTED_OUTCOMES = frozenset(f.name for f in fields(Counters))


def _announcement(header) -> service_pb2.WeightAnnouncement:
    if header is None:
        return service_pb2.WeightAnnouncement()
    return service_pb2.WeightAnnouncement(
        name=header.name, version=header.version, step=header.step, sha256=header.sha256, size_bytes=header.size_bytes
    )


def submit_message_fields(grpc_service_name: str) -> list[str]:
    """Top-level field names of the message a service's Submit* RPC receives."""
    service = service_pb2.DESCRIPTOR.services_by_name[grpc_service_name.rsplit(".", 1)[-1]]
    submit = next(m for m in service.methods if m.name.startswith("Submit"))
    return [f.name for f in submit.input_type.fields]


def trained_to_the_end(updates: int, last_stats: dict[str, float], iterations: int) -> bool:
    """Whether a service has trained the run's last round (policy version iterations - 1). Its
    update count says so too, except after a restart: a resumed discriminator skips the round
    whose windows died with the killed process, so it ends the run one update short (issue 38:
    a chaos run's discriminator at 299 of 300 waited to the end for an update that could not
    come). The serve loop's exit and the launcher's wait both ask this."""
    return updates >= iterations or trained_last_round(last_stats, iterations)


def trained_last_round(update_stats: dict[str, float], iterations: int) -> bool:
    """Whether the update these statistics came from trained the run's last round (policy
    version iterations - 1): a service's own update, or one the launcher reads back."""
    return update_stats.get("service/round", -1.0) >= iterations - 1


class ChunkService:
    """Base class; see the module docstring. `name` is 'learner' or 'discriminator'."""

    name: str = ""
    grpc_service_name: str = ""
    in_process = True  # the launcher's view of it is the service itself (services.run.remote.ServiceView)
    learning: Any  # the subclass's teamhoi.train.core PolicyLearning / DiscriminatorLearning

    def __init__(
        self,
        settings: ServiceSettings,
        spec: ChunkSpec,
        store: WeightStore,
        address: str,
        metrics_port: int,
        expected_actors: int,
        max_policy_lag: int,
        accept_future: bool,
        round_quorum: float = 1.0,
        straggler_deadline_s: float = 0.0,
        start_round: int = 0,
        start_version: int = 0,
        limits: InputLimits | None = None,
        max_message_bytes: int | None = None,
    ):
        self.settings = settings
        self.spec = spec
        self.store = store
        self.limits = (limits or InputLimits()).validate()
        # The receive limit: derived from the configuration by the subclass (twice the largest
        # message, services.wire.limits.message_limit), never above the settings' ceiling.
        self.max_message_bytes = min(
            int(max_message_bytes or settings.max_message_bytes), int(settings.max_message_bytes)
        )
        self.metrics = ChunkServiceMetrics(self.name)
        # Zeros for every field a refusal can name, from start-up: the dashboard's by-field
        # panel has series before the first refusal (as the chunk outcomes, docs/metrics.md).
        for field_name in submit_message_fields(self.grpc_service_name):
            self.metrics.invalid.labels(field_name)
        self.assembler: BatchAssembler[Any] = BatchAssembler(
            max_policy_lag=max_policy_lag,
            expected_actors=expected_actors,
            actor_timeout_s=settings.actor_timeout_s,
            accept_future=accept_future,
            start_round=start_round,
            max_future_rounds=self.limits.max_future_rounds,
            round_quorum=round_quorum,
            straggler_deadline_s=straggler_deadline_s,
        )
        self.counters = Counters()
        self.version = int(start_version)
        self.last_stats: dict[str, float] = {}
        self.stats_history = StatsHistory()
        # Updates made before this process started (resumed from a checkpoint): entry i of
        # stats_history is update history_start + i + 1; Status pages it by update number.
        self.history_start = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._in_update = False  # between assembler.take() and the counters' increment
        self._checkpointed_updates = 0  # updates of the newest checkpoint this process wrote or resumed from
        self._failed: BaseException | None = None
        self._address = address
        self._metrics_port_req = metrics_port
        self.server: grpc.Server | None = None
        self.port = 0
        self.metrics_server: MetricsServer | None = None
        self._thread: threading.Thread | None = None
        self.health = None
        self.last_header = None  # WeightHeader of the newest publication
        self._last_blob: tuple[int, int, bytes, str] | None = None  # (version, step, blob, format) published
        self._publish_lock = threading.RLock()  # re-entrant: the watchdog checks and re-publishes under it
        self._actor_groups: dict[str, dict[str, int]] = {}  # actor -> {env group: registered team size}
        self.rejected_updates = 0
        self._last_checkpoint_time = time.monotonic()
        self._last_refusal_log = -1e9
        self._suppressed_refusals = 0
        self.republish_check_s = 1.0  # watchdog period: is our version still in Redis?
        self._skipped_reported = 0
        self._watchdog: threading.Thread | None = None

    # ------------------------------------------------------------------ subclass hooks
    def decode(self, request) -> tuple[ChunkKey, Any, int]:
        """(dedup key, decoded item, agent samples) or raise ChunkValidationError."""
        raise NotImplementedError

    def update(self, batch: Batch) -> dict[str, float]:
        raise NotImplementedError

    def weights(self) -> dict[str, Any]:
        """The state dict to publish for actors."""
        raise NotImplementedError

    def checkpoint(self, updates: int, force: bool = False) -> bool:
        """Write a checkpoint when due (every checkpoint_interval updates, the last one, or
        checkpoint_due_by_time()) or `force`d (the service is stopping); `updates` = updates
        done including this one. True if written (or handed to a background writer, whose
        failure the next call raises; `finish_checkpoints` waits for it)."""
        return False

    def finish_checkpoints(self) -> None:
        """Wait for checkpoints still being written (raises a failed write's error); the
        service calls it when it stops. Inline writers have nothing to wait for."""

    @property
    def max_concurrent_rpcs(self) -> int:
        """Calls in flight at once: one submission and one control call per admitted actor,
        plus a handler thread's worth for operators and probes; beyond it RESOURCE_EXHAUSTED
        at once (docs/reliability.md "Bounded memory on every input")."""
        return 2 * self.limits.max_actors + self.settings.server_workers

    def register_reply(self, request: service_pb2.RegisterRequest) -> service_pb2.RegisterReply:
        raise NotImplementedError

    @property
    def shard_map_version(self) -> int:
        """The ownership of env groups actors route by (the learner's; 0: none)."""
        return 0

    def add_servicer(self, server: grpc.Server) -> None:
        raise NotImplementedError

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> ChunkService:
        keep_freed_memory()  # before the first chunk: its buffers are reused, not re-faulted
        # actors need it before their first rollout; marked a start: after their last round
        # they send a restarted service that round again
        self.publish(self.version, step=self.counters.updates, start=True)
        self.server = make_server(
            self.max_message_bytes,
            self.settings.server_workers,
            self.settings.caller_tokens(),
            max_concurrent_rpcs=self.max_concurrent_rpcs,
        )
        self.add_servicer(self.server)
        self.health = add_health(self.server, self.grpc_service_name)
        host, self.port = bind(self.server, self._address, self.settings.tls)
        self.address = f"{host}:{self.port}"
        self.metrics_server = serve_metrics(self.metrics.registry, self.settings.metrics_host, self._metrics_port_req)
        self.server.start()
        self._thread = threading.Thread(target=self._update_loop, name=f"{self.name}-update", daemon=True)
        self._thread.start()
        self._watchdog = threading.Thread(target=self._watch_redis, name=f"{self.name}-redis-watch", daemon=True)
        self._watchdog.start()
        log.info(
            "%s service on %s (metrics :%d), version %d",
            self.name,
            self.address,
            self.metrics_server.port,
            self.version,
        )
        return self

    def stop(self, grace_s: float = 2.0) -> None:
        self._stop.set()
        if self.health is not None:
            set_not_serving(self.health, self.grpc_service_name)
        if self.server is not None:
            self.server.stop(grace_s).wait(grace_s + 1)
        if self._thread is not None:
            self._thread.join(timeout=60)
            # Stopped (SIGTERM, Ctrl-C) between updates: the last completed update is
            # checkpointed, so a --resume loses nothing (an update cut short by the stop is
            # checkpointed in the loop itself, before its publish).
            if (
                not self._thread.is_alive()
                and not self._in_update
                and self._failed is None
                and self.counters.updates > self._checkpointed_updates
            ):
                self._safe_checkpoint(self.counters.updates, force=True)
        try:
            self.finish_checkpoints()
        except Exception as exc:  # noqa: BLE001 - as _safe_checkpoint: the previous checkpoint stays
            self.metrics.checkpoint_failures.inc()
            log.warning("%s: the last checkpoint write failed (%r); the previous checkpoint stays", self.name, exc)
        if self._watchdog is not None:
            self._watchdog.join(timeout=10)
        if self.metrics_server is not None:
            self.metrics_server.stop()
        self.store.close()

    def refresh(self) -> None:
        """ServiceView: the service is its own view; nothing to fetch."""

    def restore_counters(self, saved: dict) -> None:
        """Counters of a resumed run (from the checkpoint), before start()."""
        for name in vars(self.counters):
            if name in saved:
                setattr(self.counters, name, int(saved[name]))
        self.history_start = self.counters.updates
        self._checkpointed_updates = self.counters.updates
        # The Prometheus counters continue from the checkpoint too, so what a scrape says
        # equals what Status says after a restart (docs/reliability.md).
        c = self.counters
        for outcome in ("accepted", "duplicate", "stale", "invalid"):
            if getattr(c, outcome):
                self.metrics.chunks.labels(outcome).inc(getattr(c, outcome))
        if c.samples:
            self.metrics.samples.inc(c.samples)
        if c.updates:
            self.metrics.updates.inc(c.updates)

    @property
    def failed(self) -> BaseException | None:
        return self._failed

    def publish(self, version: int, step: int = 0, start: bool = False) -> None:
        """Publish `version`, retrying (capped back-off) while Redis is unreachable: a Redis
        restart must cost a wait, not the update loop. Gives up only when the service stops.
        start: the service's first publication (WeightHeader.start)."""
        blob, fmt = encode_state_dict(self.weights())
        self._publish_blob(version, step, blob, fmt, start=start)

    def _publish_blob(
        self, version: int, step: int, blob: bytes, fmt: str, republish: bool = False, start: bool = False
    ) -> None:
        delay = 0.2
        while True:
            try:
                with self._publish_lock:
                    # rewind: a version above ours in Redis was left by an earlier incarnation
                    # of this service (resumed from an older checkpoint); it is deleted so
                    # `latest` is ours and pruning never removes what we serve.
                    header = self.store.publish_bytes(version, blob, step=step, fmt=fmt, rewind=True, start=start)
                    self._last_blob = (version, step, blob, fmt)
                break
            except WeightPermissionDenied:  # this process's Redis user may not write: configuration, no retry
                raise
            except Exception as exc:  # redis ConnectionError / TimeoutError / BusyLoading ...
                self.metrics.publish_failures.inc()
                if self._stop.is_set():
                    raise
                log.warning("%s: publishing v%d failed (%r); retrying in %.1f s", self.name, version, exc, delay)
                self._stop.wait(delay)
                delay = min(delay * 2, 5.0)
        self.last_header = header
        self.metrics.version.set(version)
        self.metrics.publish_bytes.set(header.size_bytes)
        if republish:
            self.metrics.republishes.inc()
            log.warning("%s: re-published v%d (Redis had lost it: flushed or restarted)", self.name, version)
        else:
            log.info("%s: published v%d (%d B, sha256 %s..)", self.name, version, header.size_bytes, header.sha256[:12])

    def _watch_redis(self) -> None:
        """Re-publish the current version when Redis no longer has it as `latest` (FLUSHALL,
        a restarted Redis without persistence): actors waiting for it would wait forever."""
        while not self._stop.wait(self.republish_check_s):
            last = self._last_blob
            if last is None:
                continue
            try:
                latest = self.store.latest_version()
                present = latest is not None and latest >= last[0] and self.store.has_version(last[0])
            except Exception as exc:  # Redis down: nothing to do until it is back
                log.debug("%s: Redis check failed: %r", self.name, exc)
                continue
            if present:
                continue
            # Check and re-publish under one lock: re-publishing v (with rewind) after the update
            # loop published v+1 would delete v+1.
            with self._publish_lock:
                if self._last_blob is not last:  # the update loop published meanwhile
                    continue
                try:
                    self._publish_blob(*last, republish=True)
                except Exception as exc:
                    log.warning("%s: re-publish failed: %r", self.name, exc)

    def checkpoint_due_by_time(self) -> bool:
        """settings.checkpoint_every_s have passed since the last checkpoint (or the start)."""
        every = self.settings.checkpoint_every_s
        return bool(every) and time.monotonic() - self._last_checkpoint_time >= every

    def _safe_checkpoint(self, updates: int, force: bool = False) -> None:
        """A failed checkpoint write (disk full, I/O error) leaves the previous checkpoint in
        place (writes are atomic) and training continues: warning + metric, never a crash."""
        try:
            if self.checkpoint(updates, force):
                self._last_checkpoint_time = time.monotonic()
                self._checkpointed_updates = updates
        except Exception as exc:
            self.metrics.checkpoint_failures.inc()
            log.warning(
                "%s: checkpoint after update %d failed (%r); the previous checkpoint stays, training continues",
                self.name,
                updates,
                exc,
            )

    # ------------------------------------------------------------------ poisoning guard
    def modules_to_check(self) -> dict[str, torch.nn.Module]:
        """The modules whose every weight must be finite after an update (subclass)."""
        raise NotImplementedError

    def snapshot(self) -> Any:
        """State to restore when an update is rejected (subclass)."""
        raise NotImplementedError

    def restore(self, snap: Any) -> None:
        raise NotImplementedError

    def trained_learner(self) -> Any:
        """The learner the updates run on (a GroupLeader when it leads a learner group; subclass)."""
        raise NotImplementedError

    def non_finite_weights(self) -> list[str]:
        bad = []
        for mod_name, mod in self.modules_to_check().items():
            for k, v in mod.state_dict().items():
                if torch.is_floating_point(v) and not bool(torch.isfinite(v).all()):
                    bad.append(f"{mod_name}.{k}")
        return bad

    MAX_CONSECUTIVE_UPDATE_ERRORS = 3  # then the loop fails (NOT_SERVING): a bug, not bad luck

    def guarded_update(self, batch: Batch) -> dict[str, float]:
        """update(batch), rolled back when it leaves any weight non-finite or raises: the
        version still advances (actors wait for it) but carries the previous weights, and the
        rejected update is counted (teamhoi_<svc>_rejected_updates_total). An update that
        raises MAX_CONSECUTIVE_UPDATE_ERRORS times in a row fails the service, and so does
        at once a learner group that lost a replica and cannot re-form (LearnerGroupError).
        A group whose follower was killed re-forms with the follower's restart
        (GroupLeader.recover); the update is then made again from the state before it, so a
        killed follower costs no update and no service restart (issue 38)."""
        snap = self.snapshot()
        try:
            try:
                stats = self.update(batch)
            except LearnerGroupError:
                group = self.trained_learner()
                if not (isinstance(group, GroupLeader) and group.recover()):
                    raise
                log.warning("%s: update of round %d made again on the re-formed learner group", self.name, batch.round)
                self.learning.restore(snap)
                stats = self.update(batch)
            bad = self.non_finite_weights()
            self._consecutive_errors = 0
        except LearnerGroupError:
            raise
        except Exception as exc:
            self._consecutive_errors = getattr(self, "_consecutive_errors", 0) + 1
            if self._consecutive_errors >= self.MAX_CONSECUTIVE_UPDATE_ERRORS:
                raise
            log.exception(
                "%s: update of round %d raised (%d in a row); rolled back",
                self.name,
                batch.round,
                self._consecutive_errors,
            )
            bad = [f"update raised {exc!r}"]
            if not self.count_samples_done(batch):
                self.count_samples(batch)
        if not bad:
            stats["service/rejected_update"] = 0.0
            return stats
        self.restore(snap)
        self.rejected_updates += 1
        self.metrics.rejected_updates.inc()
        log.error(
            "%s: update of round %d produced non-finite weights (%s%s); rolled back, v%d carries the previous weights",
            self.name,
            batch.round,
            ", ".join(bad[:3]),
            " ..." if len(bad) > 3 else "",
            self.version + 1,
        )
        return {
            "service/rejected_update": 1.0,
            "service/chunks": float(len(batch.items)),
            "service/round": float(batch.round),
        }

    def _update_loop(self) -> None:
        try:
            while not self._stop.is_set():
                if not self.assembler.wait_ready(timeout_s=0.5, stop=self._stop):
                    continue
                skipped = self.assembler.skipped_rounds_total
                batch = self.assembler.take()
                self._in_update = True
                if skipped > self._skipped_reported:
                    self.metrics.skipped_rounds.inc(skipped - self._skipped_reported)
                    log.warning(
                        "%s: skipped %d round(s) no chunk arrived for (now at round %d)",
                        self.name,
                        skipped - self._skipped_reported,
                        batch.round,
                    )
                    self._skipped_reported = skipped
                if batch.timed_out_actors:
                    self.metrics.actor_timeouts.inc(len(batch.timed_out_actors))
                    log.warning(
                        "%s: update of round %d without actors %s (no chunk within %.0f s; deregistered)",
                        self.name,
                        batch.round,
                        batch.timed_out_actors,
                        self.settings.actor_timeout_s,
                    )
                if batch.stragglers:
                    log.info(
                        "%s: round %d closed without %d straggling actor(s) (round_quorum / straggler_deadline_s)",
                        self.name,
                        batch.round,
                        batch.stragglers,
                    )
                if batch.dropped_stale:
                    with self._lock:
                        self.counters.stale += batch.dropped_stale
                    self.metrics.chunks.labels(STALE).inc(batch.dropped_stale)
                self.metrics.wait_seconds.observe(batch.wait_s)
                t0 = time.perf_counter()
                stats = self.guarded_update(batch)
                self.metrics.update_seconds.observe(time.perf_counter() - t0)
                stats = {k: float(v) for k, v in stats.items()}
                updates = self.counters.updates + 1
                stats["service/update"] = float(updates)  # its place in the run (history after a restart)
                self._safe_checkpoint(updates, force=self._stop.is_set())
                t0 = time.perf_counter()
                self.publish(self.version + 1, step=updates)  # in Redis before any status reports it
                self.metrics.publish_seconds.observe(time.perf_counter() - t0)
                with self._lock:  # the version, the update count and the statistics change together
                    self.counters.updates = updates
                    self.version += 1
                    self.last_stats = stats
                    self.stats_history.append(stats)
                self._in_update = False
                self.metrics.updates.inc()
                self.metrics.set_update_stats(stats)
                self.metrics.buffered_chunks.set(self.assembler.buffered)
        except BaseException as exc:  # surface to Status/launcher instead of a silently dead thread
            if self._stop.is_set():
                log.warning("%s update loop ended during shutdown: %r", self.name, exc)
                return
            self._failed = exc
            log.exception("%s update loop failed", self.name)
            if self.health is not None:
                set_not_serving(self.health, self.grpc_service_name)

    # ------------------------------------------------------------------ RPC bodies
    def rpc_register(self, request: service_pb2.RegisterRequest, context) -> service_pb2.RegisterReply:
        lim = self.limits
        if len(request.groups) > lim.max_groups_per_actor:
            self.metrics.refused_registrations.labels("groups").inc()
            context.abort(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"groups: {len(request.groups)} env groups; at most {lim.max_groups_per_actor} per actor",
            )
        problem = id_problem(request.actor_id, lim)
        if problem is not None:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"actor_id: {problem}")
        if not request.groups:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "groups: empty; register at least one env group")
        for g in request.groups:
            problem = id_problem(g.env_group, lim)
            if problem is not None:
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"groups.env_group: {problem}")
        groups = [g.env_group for g in request.groups]
        if len(set(groups)) != len(groups):
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"groups.env_group: duplicates in {groups[:8]}")
        bad = [g.team_size for g in request.groups if g.team_size not in self.spec.team_sizes]
        if bad:
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"groups.team_size: {bad[:8]} not trained by this {self.name}; allowed {list(self.spec.team_sizes)}",
            )
        if request.incarnation < 0:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"incarnation: {request.incarnation} is negative")
        with self._lock:
            if request.actor_id not in self._actor_groups and len(self._actor_groups) >= lim.max_actors:
                # Actors the assembler deregistered (deadline) are forgotten here, so the cap
                # counts the live ones: only when the table looks full, so a registration
                # costs O(1), not O(registered actors) (issue 36).
                for a in [a for a in self._actor_groups if not self.assembler.is_registered(a)]:
                    del self._actor_groups[a]
            if request.actor_id not in self._actor_groups and len(self._actor_groups) >= lim.max_actors:
                # A registration that never delivered a chunk holds no round; it must not
                # hold a table slot against an actor of the run either.
                victim = self.assembler.evict_idle()
                if victim is not None:
                    self._actor_groups.pop(victim, None)
                    self.metrics.evicted_registrations.inc()
                    n = self.assembler.evicted_total
                    if n & (n - 1) == 0:  # 1st, 2nd, 4th, 8th ...: a register flood must not flood the log
                        log.warning(
                            "%s: registration table full (%d); evicted %r, which never sent a chunk "
                            "(%d evictions so far)",
                            self.name,
                            lim.max_actors,
                            victim,
                            n,
                        )
            if request.actor_id not in self._actor_groups and len(self._actor_groups) >= lim.max_actors:
                self.metrics.refused_registrations.labels("actors").inc()
                context.abort(
                    grpc.StatusCode.RESOURCE_EXHAUSTED,
                    f"actor_id: {lim.max_actors} actors already registered with the {self.name} "
                    f"(InputLimits.max_actors)",
                )
            self._actor_groups[request.actor_id] = {g.env_group: int(g.team_size) for g in request.groups}
            # Inside the lock: between the two tables a concurrent registration's prune above
            # would forget this actor's groups (seen with 1,024 actors registering at once:
            # their first chunks were refused as of unregistered groups).
            self.assembler.register(request.actor_id, request.incarnation, groups)
        self.metrics.registered_actors.set(self.assembler.registered_actors)
        log.info(
            "%s: actor %s (incarnation %d) registered groups %s",
            self.name,
            request.actor_id,
            request.incarnation,
            groups,
        )
        return self.register_reply(request)

    def _refuse(self, context, request, err: ChunkValidationError):
        """Count and answer INVALID_ARGUMENT naming the field (context.abort raises)."""
        with self._lock:
            self.counters.invalid += 1
        self.metrics.chunks.labels("invalid").inc()
        self.metrics.invalid.labels(err.field).inc()  # `field` is ours (column names), never client text
        now = time.monotonic()
        with self._lock:
            # At most one line per second: a hostile client must not flood the log (every
            # refusal is counted in the metrics anyway).
            quiet = now - self._last_refusal_log < 1.0
            if not quiet:
                self._last_refusal_log, suppressed, self._suppressed_refusals = now, self._suppressed_refusals, 0
            else:
                self._suppressed_refusals += 1
        if not quiet:
            log.warning(
                "%s: refused chunk from %r: %s%s",
                self.name,
                (request.id.actor_id or "?")[:64],
                err,
                f" ({suppressed} more refusals not logged)" if suppressed else "",
            )
        abort_invalid(context, err)

    def _count(self, outcome: str) -> None:
        with self._lock:
            if outcome in COUNTED_OUTCOMES:
                setattr(self.counters, outcome, getattr(self.counters, outcome) + 1)
        self.metrics.chunks.labels(outcome).inc()

    def rpc_submit(self, request, context) -> service_pb2.SubmitReply:
        if self._failed is not None:
            context.abort(grpc.StatusCode.UNAVAILABLE, f"{self.name} update loop failed: {self._failed!r}")
        size = request.ByteSize()
        self.metrics.received_bytes.inc(size)
        self.metrics.chunk_bytes.observe(size)
        # Who sends it is checked before a single tensor is decoded: an unknown sender costs
        # nothing but this lookup.
        actor_id, env_group = request.id.actor_id, request.id.env_group
        if not self.assembler.is_registered(actor_id):
            # A deregistered (timed-out) or unknown actor must register (and so fetch the
            # newest weights) before its chunks count.
            self._count("unregistered")
            context.abort(
                grpc.StatusCode.FAILED_PRECONDITION,
                f"actor {actor_id[: self.limits.max_id_chars]!r} is not registered with the {self.name}; "
                "call Register first",
            )
        with self._lock:
            registered_n = self._actor_groups.get(actor_id, {}).get(env_group)
        if registered_n is None:
            self._refuse(
                context,
                request,
                ChunkValidationError(
                    "id.env_group",
                    f"{env_group[: self.limits.max_id_chars]!r} is not an env group actor {actor_id!r} registered",
                ),
            )
        if registered_n != request.team_size:
            self._refuse(
                context,
                request,
                ChunkValidationError(
                    "team_size",
                    f"{request.team_size}, but env group {env_group!r} was registered with team size {registered_n}",
                ),
            )
        if not self.assembler.accept_future and request.id.policy_version > self.assembler.current:
            # The service is behind this actor: it was restarted from an older checkpoint.
            # The actor must register again and collect with the version served now.
            self._count("unregistered")
            context.abort(
                grpc.StatusCode.FAILED_PRECONDITION,
                f"policy_version {request.id.policy_version} is newer than this {self.name}'s round "
                f"{self.assembler.current} (restarted from a checkpoint?); call Register again",
            )
        if self.assembler.is_ahead(request.id.policy_version):
            self._ahead(context, request.id.policy_version)
        try:
            key, item, samples = self.decode(request)
        except ChunkValidationError as err:
            self._refuse(context, request, err)
        outcome = self.assembler.offer(key, (item, samples))
        if outcome == FUTURE:
            self._refuse(
                context,
                request,
                ChunkValidationError(
                    "policy_version",
                    f"{key.policy_version} is newer than this {self.name}'s round {self.assembler.current}",
                ),
            )
        if outcome == AHEAD:
            self._ahead(context, key.policy_version)
        if outcome == OVERFLOW:
            self._count("overflow")
            context.abort(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"env group {key.env_group!r} of actor {key.actor_id!r} already has "
                f"{self.assembler.max_buffered_per_group} chunks buffered (one per round an honest actor sends)",
            )
        self._count(outcome)
        self.metrics.buffered_chunks.set(self.assembler.buffered)
        return service_pb2.SubmitReply(
            outcome=_OUTCOME[outcome], current_version=self.version, shard_map_version=self.shard_map_version
        )

    def _ahead(self, context, policy_version: int):
        """Back-pressure (context.abort raises): the discriminator is more than
        max_future_rounds behind this chunk; the actor waits and sends it again."""
        self._count(AHEAD)
        abort_retry_after(
            context,
            f"policy_version {policy_version} is more than {self.assembler.max_future_rounds} "
            f"rounds ahead of this {self.name}'s round {self.assembler.current}; send it again "
            "later",
            AHEAD_RETRY_S,
        )

    def rpc_status(self, request, context) -> service_pb2.ServiceStatus:
        with self._lock:
            c = self.counters
            return service_pb2.ServiceStatus(
                service=self.name,
                version=self.version,
                updates=c.updates,
                chunks_accepted=c.accepted,
                chunks_duplicate=c.duplicate,
                chunks_stale=c.stale,
                chunks_invalid=c.invalid,
                samples=c.samples,
                registered_actors=self.assembler.registered_actors,
                buffered_chunks=self.assembler.buffered,
                metrics_port=self.metrics_server.port if self.metrics_server else 0,
                stats_json=json.dumps(self.last_stats),
                actors_timed_out=self.assembler.timed_out_total,
                # history_from counts updates of the whole run: a resumed service serves the
                # updates it made itself (each carries service/update).
                history_json=[
                    json.dumps(h)
                    for h in self.stats_history[max(0, request.history_from - self.history_start) :][:_HISTORY_PAGE]
                ]
                if request.history_from >= 0
                else [],
                healthy=self._failed is None,
                error=repr(self._failed) if self._failed is not None else "",
                published=_announcement(self.last_header),
                # Per-actor strings only when asked (`teamhoi status`): the launcher's monitor
                # asks five times a second, and at thousands of actors the list is megabytes.
                registered_groups=self.assembler.registered_groups() if request.include_groups else [],
                round_state=round_state_to_proto(self.assembler.round_state()) if request.include_round else None,
            )

    def round_state(self) -> RoundState | None:
        """What the round being assembled waits for (ServiceView; built on request only)."""
        return self.assembler.round_state()

    def count_samples_done(self, batch: Batch) -> bool:
        return getattr(self, "_counted_round", None) == batch.round

    def count_samples(self, batch: Batch) -> int:
        self._counted_round = batch.round
        n = sum(s for _, s in batch.items)
        with self._lock:
            self.counters.samples += n
        self.metrics.samples.inc(n)
        return n
