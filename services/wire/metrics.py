"""Prometheus metrics of the services (names are a contract: docs/metrics.md lists them).

Each service owns a private `CollectorRegistry` (several services share one process in
local mode and in tests) and serves it with prometheus_client's HTTP server on its own
port (0 = a free port; the port is reported by the service's Status RPC and logged).

Names: `teamhoi_<service>_<what>[_total|_seconds|_bytes]`, service in {learner,
discriminator, actor}. The learner and the discriminator share the chunk-intake metrics
(`ChunkServiceMetrics`) so one dashboard panel works for both. Rollout actors do not serve
their own registries: one process per node serves the node's sums
(services/wire/node_metrics.py).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

log = logging.getLogger(__name__)

SUBMIT_OUTCOMES = ("accepted", "duplicate", "stale", "invalid", "overflow", "unregistered", "ahead")
_SECONDS_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300)
_BYTES_BUCKETS = tuple(2**k for k in range(10, 31, 2))  # 1 KiB .. 1 GiB


@dataclass
class MetricsServer:
    port: int
    _server: object
    _thread: object

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=2)


def serve_metrics(registry: CollectorRegistry, host: str = "127.0.0.1", port: int = 0) -> MetricsServer:
    """Serve `registry` on http://host:port/metrics (port 0: the OS picks a free one)."""
    server, thread = start_http_server(port, addr=host, registry=registry)
    bound = int(server.server_address[1])
    log.info("prometheus metrics on http://%s:%d/metrics", host, bound)
    return MetricsServer(bound, server, thread)


class ChunkServiceMetrics:
    """Intake and update metrics shared by the learner and discriminator services."""

    def __init__(self, service: str, registry: CollectorRegistry | None = None):
        if service not in ("learner", "discriminator"):
            raise ValueError(f"service must be 'learner' or 'discriminator', got {service!r}")
        self.service = service
        self.registry = registry if registry is not None else CollectorRegistry()
        p = f"teamhoi_{service}_"
        r = self.registry
        self.chunks = Counter(
            p + "chunks",
            "Chunks received, by outcome "
            "(accepted|duplicate|stale|invalid|overflow|unregistered|ahead: too far ahead, the "
            "actor waits and sends it again)",
            ["outcome"],
            registry=r,
        )
        for o in SUBMIT_OUTCOMES:
            self.chunks.labels(o)  # export zeros from the start: rate() needs the series to exist
        self.invalid = Counter(
            p + "invalid_chunks", "Chunks refused with INVALID_ARGUMENT, by offending field", ["field"], registry=r
        )
        self.received_bytes = Counter(p + "received_bytes", "Serialized bytes of chunks received", registry=r)
        self.chunk_bytes = Histogram(
            p + "chunk_bytes", "Serialized size of one received chunk", buckets=_BYTES_BUCKETS, registry=r
        )
        self.samples = Counter(p + "samples", "Agent samples consumed by updates", registry=r)
        self.samples_by_team_size = Counter(
            p + "team_size_samples", "Agent samples consumed, by team size", ["team_size"], registry=r
        )
        self.updates = Counter(p + "updates", "Completed updates", registry=r)
        self.update_seconds = Histogram(
            p + "update_seconds", "Wall time of one update", buckets=_SECONDS_BUCKETS, registry=r
        )
        self.wait_seconds = Histogram(
            p + "batch_wait_seconds",
            "Time from the first chunk of a batch to the update",
            buckets=_SECONDS_BUCKETS,
            registry=r,
        )
        self.publish_seconds = Histogram(
            p + "publish_seconds",
            "Wall time of publishing one weight version to Redis",
            buckets=_SECONDS_BUCKETS,
            registry=r,
        )
        self.version = Gauge(p + "version", "Newest published weight version", registry=r)
        self.publish_bytes = Gauge(p + "weights_bytes", "Size of the last published weight blob", registry=r)
        self.registered_actors = Gauge(p + "registered_actors", "Actors currently registered", registry=r)
        self.buffered_chunks = Gauge(p + "buffered_chunks", "Chunks waiting for the next update", registry=r)
        self.actor_timeouts = Counter(
            p + "actor_timeouts", "Actors deregistered for missing a batch deadline", registry=r
        )
        # docs/reliability.md: faults survived, each counted
        self.rejected_updates = Counter(
            p + "rejected_updates",
            "Updates rolled back: non-finite weights after the update (never published or checkpointed)",
            registry=r,
        )
        self.publish_failures = Counter(
            p + "publish_failures", "Weight publications that failed and were retried", registry=r
        )
        self.republishes = Counter(
            p + "republishes",
            "Current weights re-published because Redis lost them (latest missing or lower: flush, restart)",
            registry=r,
        )
        self.checkpoint_failures = Counter(
            p + "checkpoint_failures",
            "Checkpoint writes that failed (disk full, I/O error); the previous checkpoint stays",
            registry=r,
        )
        self.refused_registrations = Counter(
            p + "refused_registrations", "Register calls refused, by reason", ["reason"], registry=r
        )
        self.evicted_registrations = Counter(
            p + "evicted_registrations",
            "Registrations that never delivered a chunk, removed to make room for a new one (table full)",
            registry=r,
        )
        self.outlier_chunks = Counter(
            p + "outlier_chunks",
            "Chunks dropped from an update: their observations "
            "stray too far from the observation normaliser's statistics (learner)",
            registry=r,
        )
        self.skipped_rounds = Counter(
            p + "skipped_rounds",
            "Rounds no chunk arrived for, skipped after the round deadline (discriminator)",
            registry=r,
        )
        self.stat = Gauge(
            p + "update_stat", "Scalar statistics of the last update (loss terms etc.)", ["stat"], registry=r
        )
        self.dropped_rollout_metrics = Counter(
            p + "dropped_rollout_metrics",
            "Rollout-metric names of chunks "
            "dropped: beyond the run's max_rollout_metrics distinct names (no new "
            "label, no history field)",
            registry=r,
        )
        self._stat_names: set[str] = set()

    def set_update_stats(self, stats: dict[str, float]) -> None:
        """`update_stat{stat=...}` = the finite statistics of this update, and only those: a
        statistic the last update did not report (or reported as NaN, e.g. `success/n3` when no
        3-agent episode ended in its rollouts) is removed, so Prometheus marks its series stale
        and a dashboard shows a gap instead of the old value as a flat line."""
        finite = {k: float(v) for k, v in stats.items() if math.isfinite(v)}
        for name in self._stat_names - finite.keys():
            self.stat.remove(name)
        for name, v in finite.items():
            self.stat.labels(name).set(v)
        self._stat_names = set(finite)


class ActorMetrics:
    """Metrics of one rollout actor process. No label names the actor: the node's actors are
    served summed (services/wire/node_metrics.py), so the series do not grow with them."""

    def __init__(self, registry: CollectorRegistry | None = None):
        self.registry = registry if registry is not None else CollectorRegistry()
        r, p = self.registry, "teamhoi_actor_"
        self.agent_steps = Counter(p + "agent_steps", "Agent steps simulated", registry=r)
        self.chunks_sent = Counter(
            p + "chunks_sent",
            "Messages sent, by destination service and outcome",
            ["service", "outcome"],
            registry=r,
        )
        self.backpressure_waits = Counter(
            p + "backpressure_waits",
            "Waits before sending a message again because the service asked to (too far ahead of its round)",
            ["service"],
            registry=r,
        )
        self.sent_bytes = Counter(p + "sent_bytes", "Serialized bytes sent, by service", ["service"], registry=r)
        self.weight_fetches = Counter(
            p + "weight_fetches", "Weight sets fetched from Redis, by name", ["name"], registry=r
        )
        self.weight_poll_fallbacks = Counter(
            p + "weight_poll_fallbacks", "Waits for weights that ended by polling, not by announcement", registry=r
        )
        self.rollout_seconds = Histogram(
            p + "rollout_seconds", "Wall time of one rollout (all env groups)", buckets=_SECONDS_BUCKETS, registry=r
        )
        self.wait_seconds = Histogram(
            p + "weight_wait_seconds",
            "Time blocked waiting for new policy weights",
            buckets=_SECONDS_BUCKETS,
            registry=r,
        )
        self.policy_version = Gauge(p + "policy_version", "Policy version in use", registry=r)
        self.discriminator_version = Gauge(p + "discriminator_version", "Discriminator version in use", registry=r)
