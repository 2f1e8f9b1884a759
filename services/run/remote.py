"""A service run elsewhere (its own process or container), seen through its Status RPC.

`teamhoi train --local` (the learner and the discriminator under a supervisor,
services.run.supervisor) and `teamhoi train --cluster` with `TEAMHOI_EXTERNAL_SERVICES=1`
(`python -m services.learner` / `python -m services.discriminator`, compose) watch their
services through `RemoteService`: the same view (version, counters, per-update statistics,
failure) as of in-process services.

A service may die and come back (supervisor, compose `restart: on-failure`), resumed from
its newest checkpoint: `refresh` then keeps answering from what it saw last while the
service is unreachable, for at most `down_timeout_s` (`ServiceSettings.service_down_timeout_s`),
and when the service is back at an older update count it drops the statistics of the
updates the service will redo (`redone_updates` counts them).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from typing import Any, Protocol

import grpc

from services.update.assembler import RoundState
from services.update.chunk_service import Counters, StatsHistory
from services.update.round_state import round_state_from_proto
from services.wire.auth import client_channel
from services.wire.grpc_util import DISCRIMINATOR_SERVICE, LEARNER_SERVICE, channel_options, wait_healthy
from services.wire.proto import service_pb2, service_pb2_grpc

log = logging.getLogger(__name__)

_PAGE = 100  # the services' history page (services.update.chunk_service._HISTORY_PAGE)
_UNREACHABLE = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)


@dataclass
class _Port:
    port: int


class ServiceView(Protocol):
    """What the launcher watches of the learner or the discriminator, wherever it runs: the
    service object itself (`ChunkService`, in this process: tests and benchmarks) or its
    Status RPC (`RemoteService`: a supervised process, a container, another host)."""

    name: str  # "learner" | "discriminator"
    in_process: bool  # True: the service itself, its metrics served by this process
    version: int
    counters: Counters
    stats_history: list[dict[str, float]]  # statistics of every update seen, in order
    metrics_server: Any  # `.port`: the service's metrics port (0: none yet)

    @property
    def address(self) -> str: ...

    @property
    def failed(self) -> BaseException | None: ...

    def refresh(self) -> None:
        """Bring the view up to date (a no-op for the service itself)."""

    def round_state(self) -> RoundState | None:
        """What the service's round being assembled waits for (None: it does not answer)."""

    def stop(self) -> None: ...


class ServiceUnreachable(RuntimeError):
    """The service did not answer for longer than its bound (down_timeout_s)."""


class RemoteService:
    """A `ServiceView` of a service in another process, through its Status RPC."""

    in_process = False

    def __init__(
        self,
        name: str,
        address: str,
        max_message_bytes: int,
        deadline_s: float,
        auth_token: str | None = None,
        tls=None,
        down_timeout_s: float = 300.0,
    ):
        if name not in ("learner", "discriminator"):
            raise ValueError(f"RemoteService name must be 'learner' or 'discriminator', got {name!r}")
        self.name = name
        self.address = address
        self.deadline_s = deadline_s
        self.down_timeout_s = float(down_timeout_s)

        self.tls = tls
        self._channel = client_channel(address, channel_options(max_message_bytes), auth_token, tls)
        stub_cls = service_pb2_grpc.LearnerStub if name == "learner" else service_pb2_grpc.DiscriminatorStub
        self._stub = stub_cls(self._channel)
        self.counters = Counters()
        self.version = 0
        # stats_history[i]: the statistics of update base + i + 1 (base: the service's update
        # count when this monitor first saw it; 0 for a fresh run).
        self.base: int | None = None
        self.stats_history = StatsHistory()  # the newest STATS_KEPT kept (bounded over the run)
        self.failed: BaseException | None = None
        self.metrics_server = _Port(0)
        self.down_since: float | None = None
        self.failing_since: float | None = None  # reports unhealthy (about to exit and be restarted)
        self.redone_updates = 0  # updates the service made, lost (restart) and makes again
        self.lost_statistics = 0  # updates whose statistics died with a killed service before being read

    def wait_ready(self, timeout_s: float = 120.0) -> RemoteService:
        wait_healthy(
            self.address, LEARNER_SERVICE if self.name == "learner" else DISCRIMINATOR_SERVICE, timeout_s, tls=self.tls
        )
        self.refresh()
        return self

    @property
    def is_down(self) -> bool:
        return self.down_since is not None

    def refresh(self) -> None:
        """Fetch the status and every update's statistics not seen yet. While the service is
        unreachable keep the last view (ServiceUnreachable after down_timeout_s)."""
        try:
            st = self._fetch()
        except grpc.RpcError as exc:
            if exc.code() not in _UNREACHABLE:
                raise
            now = time.monotonic()
            if self.down_since is None:
                self.down_since = now
                log.warning(
                    "%s at %s unreachable (%s); waiting up to %.0f s for it to come back",
                    self.name,
                    self.address,
                    exc.code().name,
                    self.down_timeout_s,
                )
            elif now - self.down_since > self.down_timeout_s:
                raise ServiceUnreachable(
                    f"{self.name} at {self.address} unreachable for {now - self.down_since:.0f} "
                    f"s (service_down_timeout_s {self.down_timeout_s:g})"
                ) from exc
            return
        if self.down_since is not None:
            log.warning(
                "%s at %s answers again (after %.1f s), at update %d",
                self.name,
                self.address,
                time.monotonic() - self.down_since,
                st.updates,
            )
            self.down_since = None
        self.version = int(st.version)
        self.counters = Counters(
            st.chunks_accepted, st.chunks_duplicate, st.chunks_stale, st.chunks_invalid, st.samples, st.updates
        )
        self.metrics_server = _Port(int(st.metrics_port))
        if st.healthy:
            self.failing_since = None
            return
        # A service that reports a failure (its update loop failed: e.g. a learner group
        # whose follower was killed) exits non-zero next, and its supervisor (compose
        # `restart: on-failure`) starts it again from its checkpoint: wait for that as for a
        # service that is down, and fail only when it still reports the failure after
        # down_timeout_s (issue 38: a SIGKILLed follower must not end a compose run).
        now = time.monotonic()
        if self.failing_since is None:
            self.failing_since = now
            log.warning(
                "%s at %s reports a failure (%s); waiting up to %.0f s for its restart",
                self.name,
                self.address,
                st.error[:300],
                self.down_timeout_s,
            )
        elif now - self.failing_since > self.down_timeout_s:
            self.failed = RuntimeError(f"{self.name} at {self.address}: {st.error}")

    def round_state(self) -> RoundState | None:
        try:
            st = self._stub.Status(
                service_pb2.StatusRequest(history_from=-1, include_round=True), timeout=self.deadline_s
            )
        except grpc.RpcError as exc:
            if exc.code() not in _UNREACHABLE:
                raise
            return None
        return round_state_from_proto(st.round_state)

    def _status(self, history_from: int):
        return self._stub.Status(service_pb2.StatusRequest(history_from=history_from), timeout=self.deadline_s)

    def _fetch(self):
        if self.base is None:
            self.base = int(self._status(-1).updates)
        while True:
            seen = self.base + len(self.stats_history)
            st = self._status(seen)
            if st.updates < seen:  # restarted from an older checkpoint: it redoes these updates
                redo = seen - int(st.updates)
                self.redone_updates += redo
                log.warning(
                    "%s is back at update %d (had made %d): %d updates are redone", self.name, st.updates, seen, redo
                )
                if st.updates < self.base:
                    self.base, self.stats_history = int(st.updates), StatsHistory()
                else:
                    self.stats_history.truncate(int(st.updates) - self.base)
                continue
            for text in st.history_json:
                h = json.loads(text)
                n = int(h.get("service/update", self.base + len(self.stats_history) + 1))
                while self.base + len(self.stats_history) + 1 < n:  # died before we read them
                    self.lost_statistics += 1
                    self.stats_history.append({"service/update": float(self.base + len(self.stats_history) + 1)})
                if n == self.base + len(self.stats_history) + 1:
                    self.stats_history.append(h)
            if len(st.history_json) < _PAGE or self.base + len(self.stats_history) >= st.updates:
                return st

    def stop(self) -> None:
        """The service is not ours to stop; just close the channel."""
        self._channel.close()
