"""Versioned weight blobs in Redis with a pub/sub announcement (docs/ARCHITECTURE.md "Weights").

Layout for a weight set NAME ("policy", "discriminator") under a key prefix P:

    P:NAME:blob:<version>     the bytes (safetensors of a flat tensor dict, see encode_state_dict)
    P:NAME:header:<version>   JSON {"name", "version", "step", "sha256", "size_bytes", "format", "time", "start"}
    P:NAME:versions           sorted set of published versions (score = version)
    P:NAME:latest             the newest version (integer string)
    channel P:NAME:announce   a JSON header is published after blob, header and latest are set

Publishing writes blob + header + versions + latest in one MULTI/EXEC transaction, so a
reader that sees `latest` (or the announcement) always finds the blob. Readers verify the
sha256 of what they fetched against the header. Only the newest `keep` versions are kept;
older ones are deleted at publish time (a reader that asks for a pruned version gets a
clear `WeightNotFound`, and should fetch `latest` instead).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import redis
import torch
from safetensors.torch import load, save

from services.wire.credentials import redis_url_without_secret
from services.wire.settings import INFERENCE_DTYPES

log = logging.getLogger(__name__)


class WeightNotFound(KeyError):
    pass


class WeightCorrupt(ValueError):
    pass


class WeightPermissionDenied(PermissionError):
    """Redis refused this process's user a write (its ACL rules, services/wire/credentials.py):
    a configuration error, never retried."""


@dataclass(frozen=True)
class WeightHeader:
    name: str
    version: int
    step: int
    sha256: str
    size_bytes: int
    format: str  # "safetensors" | "torch"
    time: float
    # Published by a service's start (the version it began or resumed at), not by an update
    # or a re-publication: actors send a restarted service the run's last round again
    # (services.actor.worker `_await_the_end`, issue 38).
    start: bool = False

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str | bytes) -> WeightHeader:
        d = json.loads(text)
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d or k != "start"})


# ---------------------------------------------------------------------------------------------
# state_dict <-> bytes
# ---------------------------------------------------------------------------------------------


def _flatten(prefix: str, obj: Any, out: dict[str, Any]) -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, str) or "/" in k:
                raise TypeError(f"state dict key {prefix + str(k)!r}: keys must be str without '/'")
            _flatten(f"{prefix}{k}/", v, out)
    else:
        out[prefix[:-1]] = obj


def encode_state_dict(state: dict[str, Any]) -> tuple[bytes, str]:
    """Serialise a (possibly nested) dict of tensors / arrays / numbers.

    Nested dicts and plain numbers (normaliser counts) are flattened into a flat tensor dict
    with '/'-joined keys and written as safetensors (no pickle: weights from Redis are data,
    never code). Anything else (optimizer state with lists) falls back to torch.save; the
    header's `format` says which.
    """
    flat: dict[str, Any] = {}
    _flatten("", state, flat)
    tensors: dict[str, torch.Tensor] = {}
    for k, v in flat.items():
        if isinstance(v, torch.Tensor):
            tensors[k] = v.detach().cpu().contiguous()
        elif isinstance(v, np.ndarray) or isinstance(v, (int, float, bool, np.generic)):
            tensors[k] = torch.as_tensor(np.asarray(v)).contiguous()
        else:
            buf = io.BytesIO()
            torch.save(state, buf)
            return buf.getvalue(), "torch"

    return save(tensors), "safetensors"


def decode_state_dict(blob: bytes, fmt: str) -> dict[str, Any]:
    """Inverse of encode_state_dict: returns the nested dict of torch tensors."""
    if fmt == "torch":
        return torch.load(io.BytesIO(blob), weights_only=True)
    if fmt != "safetensors":
        raise ValueError(f"unknown weight format {fmt!r}; expected 'safetensors' or 'torch'")

    flat = load(blob)
    nested: dict[str, Any] = {}
    for key, value in flat.items():
        node = nested
        parts = key.split("/")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return nested


def cast_for_inference(state: dict[str, Any], dtype: str) -> dict[str, Any]:
    """The blob actors load, optionally smaller (issue 36): float32 tensors of two or more
    dimensions (the weight matrices: nearly all the bytes) in `dtype`; biases, norms, scalars
    (the action log-std) and the float64 normaliser statistics stay as they are. Samplers
    load it into their float32 modules (load_state_dict copies with a cast), so inference
    still runs in float32 on weights rounded once; tests/unit/test_inference_dtype.py states
    how far actions and log-probs move (bfloat16: 8 significant bits, float16: 11)."""
    if dtype not in INFERENCE_DTYPES:
        raise ValueError(f"inference dtype {dtype!r}; allowed {', '.join(INFERENCE_DTYPES)}")
    if dtype == "float32":
        return state
    target = getattr(torch, dtype)

    def cast(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: cast(x) for k, x in v.items()}
        if isinstance(v, torch.Tensor) and v.dtype == torch.float32 and v.dim() >= 2:
            return v.to(target)
        return v

    return cast(state)


# ---------------------------------------------------------------------------------------------
# Redis store
# ---------------------------------------------------------------------------------------------


def _redis_errors():
    return redis.exceptions


class WeightStore:
    """Publish / fetch versioned weights of one weight set in Redis."""

    def __init__(
        self, redis_url: str, name: str, prefix: str = "teamhoi", keep: int = 3, subscribe_per_wait: bool = False
    ):
        """subscribe_per_wait: open and close a subscription in every wait_for_version, as
        before issue 36 (bench fanout --per-actor measures that behaviour); default one kept."""
        if keep < 1:
            raise ValueError(f"WeightStore.keep must be >= 1, got {keep}")
        self.redis_url = redis_url
        self.name = name
        self.prefix = prefix
        self.keep = keep
        self._r = redis.Redis.from_url(redis_url, socket_timeout=30, socket_connect_timeout=10)
        self.last_wait_polled = False  # did the last wait_for_version end by polling?
        self.subscribe_per_wait = subscribe_per_wait

    # keys ---------------------------------------------------------------------------------------
    def _k(self, *parts: Any) -> str:
        return ":".join([self.prefix, self.name, *map(str, parts)])

    @property
    def channel(self) -> str:
        return self._k("announce")

    # publish ------------------------------------------------------------------------------------
    def publish_bytes(
        self,
        version: int,
        blob: bytes,
        step: int = 0,
        fmt: str = "safetensors",
        rewind: bool = False,
        start: bool = False,
    ) -> WeightHeader:
        """Publish one version. rewind: first delete every version above it (left by an earlier
        incarnation of the publisher that got further than the checkpoint it resumed from), so
        the new one is `latest` and the newest kept; without it a lower version would be pruned
        at once and readers would fetch the dead incarnation's weights. start: the header's
        `start` (the publisher's first publication after it started)."""
        if version < 0:
            raise ValueError(f"version must be >= 0, got {version}")
        try:
            return self._publish_bytes(version, blob, step, fmt, rewind, start)
        except _redis_errors().NoPermissionError as exc:
            user = self._r.connection_pool.connection_kwargs.get("username") or "default"
            raise WeightPermissionDenied(
                f"Redis user {user!r} may not publish {self._k('*')} ({exc}): only the user of the service that "
                f"publishes the {self.name} weights may, with the key prefix its ACL rules were drawn for ($TEAMHOI_KEY_PREFIX={self.prefix}; "
                "deploy/make-certs.sh --prefix)"
            ) from None

    def _publish_bytes(self, version: int, blob: bytes, step: int, fmt: str, rewind: bool, start: bool) -> WeightHeader:
        newer = self._r.zrangebyscore(self._k("versions"), f"({int(version)}", "+inf") if rewind else []
        header = WeightHeader(
            name=self.name,
            version=int(version),
            step=int(step),
            sha256=hashlib.sha256(blob).hexdigest(),
            size_bytes=len(blob),
            format=fmt,
            time=time.time(),
            start=bool(start),
        )
        pipe = self._r.pipeline(transaction=True)
        for v in newer:
            v = v.decode()
            pipe.delete(self._k("blob", v), self._k("header", v))
            pipe.zrem(self._k("versions"), v)
        pipe.set(self._k("blob", version), blob)
        pipe.set(self._k("header", version), header.to_json())
        pipe.zadd(self._k("versions"), {str(version): version})
        pipe.set(self._k("latest"), str(version))
        pipe.execute()
        if newer:
            log.warning(
                "%s: removed versions %s above v%d (an earlier incarnation's)",
                self.name,
                [int(v) for v in newer],
                version,
            )
        self._r.publish(self.channel, header.to_json())
        self._prune()
        return header

    def publish_state_dict(self, version: int, state: dict[str, Any], step: int = 0) -> WeightHeader:
        blob, fmt = encode_state_dict(state)
        return self.publish_bytes(version, blob, step=step, fmt=fmt)

    def _prune(self) -> None:
        """Delete all but the newest `keep` versions."""
        old = self._r.zrange(self._k("versions"), 0, -(self.keep + 1))
        if not old:
            return
        pipe = self._r.pipeline(transaction=True)
        for v in old:
            v = v.decode()
            pipe.delete(self._k("blob", v), self._k("header", v))
            pipe.zrem(self._k("versions"), v)
        pipe.execute()

    # read ---------------------------------------------------------------------------------------
    def latest_version(self) -> int | None:
        v = self._r.get(self._k("latest"))
        return None if v is None else int(v)

    def has_version(self, version: int) -> bool:
        return bool(self._r.exists(self._k("blob", version)))

    def versions(self) -> list[int]:
        return [int(v) for v in self._r.zrange(self._k("versions"), 0, -1)]

    def header(self, version: int) -> WeightHeader:
        h = self._r.get(self._k("header", version))
        if h is None:
            raise WeightNotFound(f"{self.name} v{version} not in Redis (kept: {self.versions()})")
        return WeightHeader.from_json(h)

    def fetch_bytes(self, version: int | None = None) -> tuple[WeightHeader, bytes]:
        """Fetch one version (default: latest) and verify its checksum."""
        if version is None:
            # `latest` and the blob are read in two steps; if that version was pruned in
            # between (keep newer publications happened meanwhile), read `latest` again.
            for _ in range(2):
                try:
                    return self._fetch_bytes(None)
                except WeightNotFound:
                    continue
        return self._fetch_bytes(version)

    def _fetch_bytes(self, version: int | None) -> tuple[WeightHeader, bytes]:
        if version is None:
            version = self.latest_version()
            if version is None:
                raise WeightNotFound(
                    f"no {self.name} weights published yet at {redis_url_without_secret(self.redis_url)}"
                )
        pipe = self._r.pipeline(transaction=True)
        pipe.get(self._k("header", version))
        pipe.get(self._k("blob", version))
        h, blob = pipe.execute()
        if h is None or blob is None:
            raise WeightNotFound(f"{self.name} v{version} not in Redis (kept: {self.versions()})")
        header = WeightHeader.from_json(h)
        digest = hashlib.sha256(blob).hexdigest()
        if digest != header.sha256 or len(blob) != header.size_bytes:
            raise WeightCorrupt(
                f"{self.name} v{version}: sha256 {digest[:12]}.. / {len(blob)} B, header says "
                f"{header.sha256[:12]}.. / {header.size_bytes} B"
            )
        return header, blob

    def fetch_state_dict(self, version: int | None = None) -> tuple[WeightHeader, dict[str, Any]]:
        header, blob = self.fetch_bytes(version)
        return header, decode_state_dict(blob, header.format)

    def wait_for_version(
        self, min_version: int, timeout_s: float, poll_s: float = 0.5, should_stop: Callable[[], bool] | None = None
    ) -> int:
        """Block until a version >= min_version is published; returns it.

        Listens on the announcement channel through one subscription this store keeps for
        its lifetime (issue 36: a subscription per wait meant a new Redis connection per
        actor per version, against Redis' 10,000 clients); also polls `latest` every
        `poll_s` seconds, so a missed message (sent between waits, connection blip) only
        costs one poll period. An announcement only wakes the wait; the version is the one
        `latest` names: the subscription queues every announcement since the last wait, and
        a publisher restarted from an older checkpoint (rewind) removed the versions the
        older ones name, so a wait for one of those must go on until it is made again.
        Uses of the polling path are logged. Raises TimeoutError after `timeout_s`.
        """
        self.last_wait_polled = False
        deadline = time.monotonic() + timeout_s
        try:
            pubsub = self._subscription()
            while True:
                latest = self.latest_version()  # also covers announcements sent before we subscribed
                if latest is not None and latest >= min_version:
                    return latest
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(
                        f"{self.name} v>={min_version} not published within {timeout_s:.0f} s (latest {latest})"
                    )
                if should_stop is not None and should_stop():
                    raise InterruptedError(f"stopped while waiting for {self.name} v>={min_version}")
                msg = pubsub.get_message(timeout=min(poll_s, remaining))
                if msg is not None:
                    while pubsub.get_message(timeout=0) is not None:
                        pass  # the rest queued: `latest`, read next, is what the newest of them left
                else:
                    latest = self.latest_version()
                    if latest is not None and latest >= min_version:
                        log.info("%s v%d found by polling (no announcement received)", self.name, latest)
                        self.last_wait_polled = True
                        return latest
        except (_redis_errors().ConnectionError, _redis_errors().TimeoutError):
            self._drop_subscription()  # subscribe again on the next wait, on a new connection
            raise
        finally:
            if self.subscribe_per_wait:
                self._drop_subscription()

    _pubsub = None

    def _subscription(self):
        """This store's subscription to its announcement channel (made on first use)."""
        if self._pubsub is None:
            pubsub = self._r.pubsub(ignore_subscribe_messages=True)
            pubsub.subscribe(self.channel)
            self._pubsub = pubsub
        return self._pubsub

    def _drop_subscription(self) -> None:
        pubsub, self._pubsub = self._pubsub, None
        if pubsub is not None:
            try:
                pubsub.close()
            except Exception:  # closing a broken connection: nothing left to release
                pass

    def release_connections(self) -> None:
        """Close this store's idle Redis connections (the client opens new ones when used
        again): a process that reads its node's copy (node_weights) holds none meanwhile."""
        self._r.connection_pool.disconnect(inuse_connections=False)  # a leader's subscription stays

    def close(self) -> None:
        self._drop_subscription()
        self._r.close()
