"""Weights once per node: a node-local copy of each published version (issue 36).

Without it every actor fetched both full blobs of every version from Redis (N x 20.4 MB of
egress and of Redis client buffers per update at the stage-1 sizes, 83 GB at N = 4,096) and
kept a Redis connection per wait. With it the processes of one node share one folder
(`/dev/shm` by default, i.e. memory) per Redis and key prefix:

    <name>.leader                     lock: the one process of the node that talks to Redis
    <name>.latest                     the header (JSON, weight_store.WeightHeader) of the newest copy
    <name>-v<version>-<sha256>.blob   the bytes of one version
    users.lock                        every process that uses the folder holds a shared lock

One process per node and weight set, the *leader* (whoever holds `<name>.leader`; the kernel
releases the lock when that process dies and the next waiter takes it over), keeps one
subscription to the announcement channel, fetches each new version once (checking its
sha256 against the header, weight_store.WeightStore.fetch_bytes), writes it to a temporary
file and renames it into place, then replaces `<name>.latest` the same way: a reader sees
either the old or the new copy, never a torn one. The other processes never talk to Redis
for weights: they watch `<name>.latest` (a stat every `local_poll_s`, 50 ms, i.e. at most
that much latency on a version that takes seconds to train) and read the blob file. The
folder is the user's own (mode 0700, checked), so a copy in it is trusted like the
process's own memory: its sha256 was checked when it crossed the network, readers check its
size. Redis egress per version is then nodes x blob (plus one announcement and header per
node), and Redis' peak memory no longer grows with the actor count.

The folder's helpers (owner-only creation, atomic writes, users.lock) are
services/wire/node_folder.py's, shared with the node's actor metrics. A "node" is whatever
shares the folder: the processes of one machine (Ray's actors on a node), or of one
container (each has its own /dev/shm). The leader follows `latest` in
Redis, also downwards (a learner that restarted from an older checkpoint publishes with
rewind), so readers see what an actor reading Redis would. The last process to close the
folder removes it; a node whose processes all died leaves at most `keep` versions behind.
"""

from __future__ import annotations

import glob
import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from services.weights.weight_store import WeightHeader, WeightNotFound, WeightStore, decode_state_dict
from services.wire.node_folder import (
    join_folder,
    leave_folder,
    node_folder,
    remove_folder_if_unused,
    try_lock,
    write_atomic,
)

log = logging.getLogger(__name__)

LOCAL_POLL_S = 0.05  # how often a waiting reader looks at <name>.latest


def cache_folder(root: str | None, redis_url: str, prefix: str) -> Path:
    """The weights folder of one Redis and key prefix under `root` (node_folder.node_folder)."""
    return node_folder("weights", root, redis_url, prefix)


class NodeWeightCache:
    """The weights of one weight set as the processes of a node share them; the reading side
    of WeightStore (latest_version, wait_for_version, fetch_bytes, fetch_state_dict) over the
    node's copy. Use one per process and weight set; close() when done."""

    def __init__(
        self,
        store: WeightStore,
        root: str | None = None,
        keep: int = 2,
        poll_s: float = 1.0,
        local_poll_s: float = LOCAL_POLL_S,
    ):
        if keep < 1:
            raise ValueError(f"NodeWeightCache.keep must be >= 1, got {keep}")
        self.store = store
        self.name = store.name
        self.keep = keep
        self.poll_s = poll_s  # the leader's poll of Redis' `latest` (missed announcements)
        self.local_poll_s = local_poll_s
        self.folder = cache_folder(root, store.redis_url, store.prefix)
        self.last_wait_polled = False
        self.fetches = 0  # versions this process fetched from Redis (as the leader)
        self._stop = threading.Event()
        self._leader_fd: int | None = None
        self._leader: threading.Thread | None = None
        self._seen: tuple[int, int] | None = None  # (inode, mtime_ns) of the last <name>.latest read
        self._header: WeightHeader | None = None
        self._distrust: tuple[int, int] | None = None
        self._users_fd = join_folder(self.folder)
        self._check_against_redis()
        if not self._try_lead():
            # a follower talks to Redis no more (the leader does): its idle connections go (a
            # leader's own stay, its thread uses them)
            store.release_connections()

    def _check_against_redis(self) -> None:
        """A copy left by processes that are gone (or going) may be older than Redis (a new
        run on the same Redis and prefix, a rewind): it is not served until it is replaced, by
        the live leader or by this process once it leads. One small read of Redis per start."""
        local = self._read_latest()
        if local is None:
            return
        try:
            remote = self.store.header(self.store.latest_version()) if self.store.latest_version() is not None else None
        except Exception:  # Redis away or flushed: the node's copy is all there is
            return
        if remote is None or (remote.version, remote.sha256) != (local.version, local.sha256):
            self._distrust = self._seen

    # ------------------------------------------------------------------ folder membership
    def _leave(self) -> None:
        fd, self._users_fd = self._users_fd, None
        if fd is not None:
            leave_folder(self.folder, fd)

    # ------------------------------------------------------------------ leader
    def _try_lead(self) -> bool:
        """Become the node's leader if there is none (non-blocking)."""
        if self._leader_fd is not None:
            return True
        fd = try_lock(self.folder / f"{self.name}.leader")
        if fd is None:
            return False
        self._leader_fd = fd
        try:  # the folder is current before this process (or its node) reads it
            self._sync(self.store.latest_version())
        except Exception as exc:  # Redis away: the leader's thread retries
            log.warning("%s: node weight leader's first sync: %s: %s", self.name, type(exc).__name__, exc)
        self._leader = threading.Thread(target=self._lead, name=f"node-weights-{self.name}", daemon=True)
        self._leader.start()
        log.info(
            "%s: this process (pid %d) fetches the weights for node folder %s", self.name, os.getpid(), self.folder
        )
        return True

    @property
    def is_leader(self) -> bool:
        return self._leader_fd is not None

    def _lead(self) -> None:
        delay = 0.2
        while not self._stop.is_set():
            try:
                self._follow_redis()
                delay = 0.2
            except Exception as exc:  # Redis away or flushed: keep the copies, retry with back-off
                log.warning(
                    "%s: node weight leader: %s: %s; retry in %.1f s", self.name, type(exc).__name__, exc, delay
                )
                self.store._drop_subscription()
                self._stop.wait(delay)
                delay = min(2 * delay, 5.0)

    def _follow_redis(self) -> None:
        pubsub = self.store._subscription()
        self._sync(self.store.latest_version())  # what was published before we subscribed
        while not self._stop.is_set():
            msg = pubsub.get_message(timeout=self.poll_s)
            newest = None
            while msg is not None:  # the last of what is queued is what is latest now
                if msg.get("type") == "message":
                    newest = WeightHeader.from_json(msg["data"])
                msg = pubsub.get_message(timeout=0)
            if newest is not None:
                self._sync(newest.version, newest.sha256)
            else:  # a quiet period: poll `latest` (an announcement missed in a connection blip)
                self._sync(self.store.latest_version())

    def _sync(self, version: int | None, sha256: str | None = None) -> None:
        """Copy `version` into the folder and make it the node's latest, unless it is already
        (the same version with other bytes, re-published after a rewind, is copied again)."""
        if version is None:
            return  # nothing published (or Redis flushed): the node keeps what it has
        current = self._read_latest()
        if current is not None and current.version == version and sha256 in (None, current.sha256):
            return
        try:
            header, blob = self.store.fetch_bytes(version)
        except WeightNotFound:  # pruned meanwhile: the newest instead
            header, blob = self.store.fetch_bytes(None)
        self.fetches += 1
        write_atomic(self.folder, self._blob_name(header), blob)
        write_atomic(self.folder, f"{self.name}.latest", header.to_json().encode())
        self._prune(header)

    def _blob_name(self, header: WeightHeader) -> str:
        return f"{self.name}-v{header.version}-{header.sha256}.blob"

    def _prune(self, current: WeightHeader) -> None:
        """Keep the newest `keep` copies (by arrival: after a rewind a lower version is newest);
        a reader that opened a removed file still reads it (POSIX)."""
        keep_name = self._blob_name(current)

        def arrival(p: str) -> int:
            try:
                return os.stat(p).st_mtime_ns
            except FileNotFoundError:
                return 0

        others = sorted(
            (
                p
                for p in glob.glob(str(self.folder / f"{glob.escape(self.name)}-v*.blob"))
                if os.path.basename(p) != keep_name
            ),
            key=arrival,
            reverse=True,
        )
        for p in others[self.keep - 1 :]:
            Path(p).unlink(missing_ok=True)
        for p in self.folder.glob(f".{self.name}*.tmp"):  # left by a leader that died mid-write
            try:
                if time.time() - p.stat().st_mtime > 60:
                    p.unlink(missing_ok=True)
            except FileNotFoundError:
                pass

    # ------------------------------------------------------------------ reading side
    def _read_latest(self) -> WeightHeader | None:
        path = self.folder / f"{self.name}.latest"
        try:
            st = os.stat(path)
        except FileNotFoundError:
            return None
        if self._distrust is not None:
            if self._distrust == (st.st_ino, st.st_mtime_ns):
                return None  # the copy found at start, older than Redis: wait for its replacement
            self._distrust = None
        if self._seen == (st.st_ino, st.st_mtime_ns) and self._header is not None:
            return self._header
        try:
            header = WeightHeader.from_json(path.read_bytes())
        except FileNotFoundError:
            return None
        self._seen, self._header = (st.st_ino, st.st_mtime_ns), header
        return header

    def latest_version(self) -> int | None:
        h = self._read_latest()
        return None if h is None else h.version

    def wait_for_version(
        self, min_version: int, timeout_s: float, poll_s: float = 0.5, should_stop: Callable[[], bool] | None = None
    ) -> int:
        """Block until the node has a version >= min_version; returns it. Takes the leader's
        part over when its process died (checked every `poll_s`). TimeoutError after
        `timeout_s`, InterruptedError when `should_stop()`."""
        self.last_wait_polled = False
        deadline = time.monotonic() + timeout_s
        next_check = 0.0
        while True:
            latest = self.latest_version()
            if latest is not None and latest >= min_version:
                return latest
            now = time.monotonic()
            if now >= deadline:
                raise TimeoutError(
                    f"{self.name} v>={min_version} not on this node within {timeout_s:.0f} s "
                    f"(latest {latest}; node folder {self.folder})"
                )
            if now >= next_check:
                next_check = now + poll_s
                if should_stop is not None and should_stop():
                    raise InterruptedError(f"stopped while waiting for {self.name} v>={min_version}")
                self._try_lead()
            time.sleep(min(self.local_poll_s, max(deadline - now, 0.0)))

    def blob_path(self, version: int | None = None) -> tuple[WeightHeader, Path]:
        """(header, file) of the node's copy of `version` (default: the newest)."""
        header = self._read_latest()
        if header is None or (version is not None and header.version != version):
            raise WeightNotFound(
                f"{self.name} v{'latest' if version is None else version} not in node folder "
                f"{self.folder} (newest there: {None if header is None else header.version})"
            )
        return header, self.folder / self._blob_name(header)

    def fetch_bytes(self, version: int | None = None) -> tuple[WeightHeader, bytes]:
        """The node's copy of `version` (default: newest); a version the node no longer (or not
        yet) holds is read from Redis directly, as WeightStore.fetch_bytes would."""
        for _ in range(3):  # the copy may be replaced between reading the header and the file
            try:
                header, path = self.blob_path(version)
                blob = path.read_bytes()
            except (WeightNotFound, FileNotFoundError):
                if version is None and self._read_latest() is not None:
                    continue
                return self.store.fetch_bytes(version)
            if len(blob) != header.size_bytes:
                raise WeightNotFound(
                    f"{self.name} v{header.version}: node copy {path} has {len(blob)} B, "
                    f"header says {header.size_bytes} B"
                )
            return header, blob
        return self.store.fetch_bytes(version)

    def fetch_state_dict(self, version: int | None = None) -> tuple[WeightHeader, dict[str, Any]]:
        header, blob = self.fetch_bytes(version)
        return header, decode_state_dict(blob, header.format)

    def close(self) -> None:
        self._stop.set()
        if self._leader is not None:
            self._leader.join(timeout=5)
        if self._leader_fd is not None:
            os.close(self._leader_fd)  # releases the lock: another process of the node leads
            self._leader_fd = None
        self._leave()


def remove_node_folder(root: str | None, redis_url: str, prefix: str, wait_s: float = 5.0) -> bool:
    """Remove this node's copies of one Redis' weights once no process uses them (the local
    launcher at the end of a run: its redis-server, and so the folder's key, dies with it;
    actors killed by Ray never close theirs). False: still in use after `wait_s`."""
    return remove_folder_if_unused(cache_folder(root, redis_url, prefix), wait_s)
