"""Rollout-actor metrics once per node (issue 36, bounded bookkeeping).

Were every actor to serve its own endpoint, Prometheus would scrape one target and ~60
series per actor (4,096 targets and ~250k series at 4,096 actors). Instead the actor
processes of a node share a folder (services/wire/node_folder.py; beside the weights one,
under `weight_cache_root`), and one of them serves the node's sums:

    <root>/teamhoi-metrics-<uid>/<key>/
        users.lock         every process that uses the folder holds a shared lock
        proc-<id>.alive    lock: held (exclusively) by process <id> for its lifetime
        proc-<id>.json     process <id>'s samples (its ActorMetrics registry), rewritten
                           after every round and at close
        folded.json        the counters of processes that are gone, summed
        metrics.leader     lock: the process that serves the node's endpoint
        metrics.port       the port the last leader served on

<id> is the pid and a random token (a reused pid is another process). A process whose
`.alive` lock can be taken is gone (the kernel releases a lock when its holder dies, also
by SIGKILL). The leader (whoever holds `metrics.leader`; every process tries it,
non-blocking, after each of its rounds, so a dead leader is replaced within a round)
serves one HTTP endpoint that reads the folder on every scrape:

- counters and histograms (buckets, sums, counts): the sum over every process, live or
  gone, so a sum never decreases when an actor dies or restarts (Prometheus would read
  that as a counter reset);
- gauges (`policy_version`, `discriminator_version`): over the live processes only, as two
  series, label `stat` = `min` and `max`;
- `teamhoi_actor_processes`: the live actor processes of the node.

No series carries an actor's id: their number does not grow with the node's actor count
(the scrape's `instance` label names the node). A new leader binds the port of the last
one (metrics.port) where it is free, so the node keeps its `instance` across takeovers.

The leader folds the files of gone processes into folded.json, so the folder stays bounded
over any number of restarts. folded.json lists the processes it holds whose files are not
removed yet: a leader that dies between writing it and removing them never makes the next
one count them twice.
"""

from __future__ import annotations

import fcntl
import json
import os
import secrets
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from prometheus_client import CollectorRegistry
from prometheus_client.metrics_core import Metric

from services.wire.metrics import MetricsServer, serve_metrics
from services.wire.node_folder import join_folder, leave_folder, node_folder, remove_abandoned, try_lock, write_atomic

PROCESSES_METRIC = "teamhoi_actor_processes"
FOLDED = "folded.json"
LEADER = "metrics.leader"
PORT = "metrics.port"
SUMMED_TYPES = ("counter", "histogram")
STALE_TMP_S = 60.0  # a temporary file this old was left by a process that died mid-write

Labels = tuple[tuple[str, str], ...]  # sorted (name, value) pairs
SampleKey = tuple[str, Labels]  # (sample name, labels)


def metrics_folder(root: str | None, redis_url: str, prefix: str) -> Path:
    """The actor-metrics folder of one Redis and key prefix under `root` (node_folder.node_folder)."""
    return node_folder("metrics", root, redis_url, prefix)


@dataclass
class Family:
    """One metric family of a snapshot: counter, histogram or gauge."""

    name: str
    type: str
    documentation: str
    samples: dict[SampleKey, float] = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "type": self.type,
            "help": self.documentation,
            "samples": [[n, dict(labels), v] for (n, labels), v in self.samples.items()],
        }

    @staticmethod
    def from_json(d: dict) -> Family:
        samples = {(str(n), tuple(sorted(labels.items()))): float(v) for n, labels, v in d["samples"]}
        return Family(str(d["name"]), str(d["type"]), str(d["help"]), samples)


def snapshot(registry: CollectorRegistry) -> dict[str, Family]:
    """The samples of `registry` by family name (`_created` timestamps left out: a sum of them
    means nothing)."""
    out = {}
    for m in registry.collect():
        if m.type not in (*SUMMED_TYPES, "gauge"):
            raise ValueError(
                f"actor metric {m.name} is a {m.type}; node metrics take counters, histograms and gauges only"
            )
        samples = {
            (s.name, tuple(sorted(s.labels.items()))): s.value for s in m.samples if not s.name.endswith("_created")
        }
        out[m.name] = Family(m.name, m.type, m.documentation, samples)
    return out


def encode(families: dict[str, Family]) -> bytes:
    return json.dumps([f.to_json() for f in families.values()]).encode()


def decode(data: bytes) -> dict[str, Family]:
    return {f.name: f for f in (Family.from_json(d) for d in json.loads(data))}


def add_counts(total: dict[str, Family], families: dict[str, Family]) -> None:
    """total += the counters and histograms of `families`."""
    for f in families.values():
        if f.type not in SUMMED_TYPES:
            continue
        into = total.setdefault(f.name, Family(f.name, f.type, f.documentation))
        for key, v in f.samples.items():
            into.samples[key] = into.samples.get(key, 0.0) + v


@dataclass
class Folded:
    """folded.json: the summed counters of the processes that are gone, and which processes
    those are among the ones whose files are still in the folder."""

    families: dict[str, Family] = field(default_factory=dict)
    processes: list[str] = field(default_factory=list)

    def encode(self) -> bytes:
        return json.dumps(
            {"processes": self.processes, "families": [f.to_json() for f in self.families.values()]}
        ).encode()

    @staticmethod
    def read(path: Path) -> Folded:
        try:
            d = json.loads(path.read_bytes())
        except FileNotFoundError:
            return Folded()
        return Folded({f.name: f for f in map(Family.from_json, d["families"])}, [str(p) for p in d["processes"]])


def _is_alive(lock_path: Path) -> bool:
    """Whether a process holds `lock_path` (its .alive file): try the lock, non-blocking."""
    try:
        fd = os.open(lock_path, os.O_RDWR)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


@dataclass
class NodeView:
    """What the folder holds at one scrape: the live processes' samples, and the counters of
    everything (live, gone and folded)."""

    live: list[dict[str, Family]]
    counts: dict[str, Family]


def fold_and_read(folder: Path) -> NodeView:
    """The leader's read of the folder; folds the files of gone processes into folded.json
    first (one leader at a time: metrics.leader)."""
    folded = Folded.read(folder / FOLDED)
    already = set(folded.processes)
    live: list[dict[str, Family]] = []
    gone: list[tuple[str, dict[str, Family]]] = []
    present: list[str] = []
    for path in sorted(folder.glob("proc-*.json")):
        proc = path.stem
        present.append(proc)
        if proc in already:
            continue  # in folded.json; its files were not removed yet
        # liveness first, then the file: a process found gone wrote its last snapshot
        alive = _is_alive(folder / f"{proc}.alive")
        try:
            families = decode(path.read_bytes())
        except FileNotFoundError:
            continue
        if alive:
            live.append(families)
        else:
            gone.append((proc, families))
    if gone:
        for _, families in gone:
            add_counts(folded.families, families)
        folded.processes = [p for p in folded.processes if p in present] + [p for p, _ in gone]
        write_atomic(folder, FOLDED, folded.encode())
    for proc in folded.processes:
        if proc in present:
            (folder / f"{proc}.json").unlink(missing_ok=True)
            (folder / f"{proc}.alive").unlink(missing_ok=True)
    _remove_stale_tmp(folder)
    counts: dict[str, Family] = {}
    add_counts(counts, folded.families)
    for families in live:
        add_counts(counts, families)
    return NodeView(live, counts)


def _remove_stale_tmp(folder: Path) -> None:
    for p in folder.glob(".*.tmp"):
        try:
            if time.time() - p.stat().st_mtime > STALE_TMP_S:
                p.unlink(missing_ok=True)
        except FileNotFoundError:
            pass


def node_families(view: NodeView) -> Iterator[Metric]:
    """The node's series: counters and histograms summed, gauges as min and max over the
    live processes, and the live process count."""
    gauges: dict[str, Family] = {}
    lows: dict[tuple[str, SampleKey], float] = {}
    highs: dict[tuple[str, SampleKey], float] = {}
    for families in view.live:
        for f in families.values():
            if f.type != "gauge":
                continue
            gauges.setdefault(f.name, f)
            for key, v in f.samples.items():
                k = (f.name, key)
                lows[k] = min(lows.get(k, v), v)
                highs[k] = max(highs.get(k, v), v)
    for name in sorted({*view.counts, *gauges}):
        if name in view.counts:
            f = view.counts[name]
            m = Metric(f.name, f.documentation, f.type)
            for (sample, labels), v in f.samples.items():  # the registry's order: buckets by le
                m.add_sample(sample, dict(labels), v)
        else:
            f = gauges[name]
            m = Metric(f.name, f.documentation + " (min and max over the node's live actors: label stat)", "gauge")
            for k in (k for k in lows if k[0] == name):
                sample, labels = k[1]
                m.add_sample(sample, dict(labels) | {"stat": "min"}, lows[k])
                m.add_sample(sample, dict(labels) | {"stat": "max"}, highs[k])
        yield m
    m = Metric(PROCESSES_METRIC, "Live actor processes on this node", "gauge")
    m.add_sample(PROCESSES_METRIC, {}, float(len(view.live)))
    yield m


class _NodeCollector:
    """prometheus_client collector: the folder, folded and read on every scrape."""

    def __init__(self, folder: Path, lock: threading.Lock):
        self.folder, self.lock = folder, lock

    def collect(self) -> Iterable[Metric]:
        with self.lock:
            view = fold_and_read(self.folder)
        return list(node_families(view))


class NodeMetrics:
    """One actor process's part in its node's metrics: writes the samples of `registry` to
    the folder (publish(): after every round; close()), and serves the node's endpoint while
    it is the leader (`port`; 0 in the other processes)."""

    def __init__(self, registry: CollectorRegistry, folder: Path, host: str = "127.0.0.1"):
        self.registry, self.folder, self.host = registry, folder, host
        self.proc = f"proc-{os.getpid()}-{secrets.token_hex(4)}"
        self._lock = threading.Lock()  # one writer of this process's file; scrapes vs folding
        # A folder no process uses holds the counts of a node whose processes all died (a
        # crash; an earlier run on this Redis and key prefix): not this node's, now. Its sums
        # start again from zero, which Prometheus reads as the counter reset of a restart.
        remove_abandoned(folder)
        self._users_fd: int | None = join_folder(folder)
        # the .alive lock before the first snapshot: a process whose file the leader sees is
        # known alive or gone, never half-started
        self._alive_fd: int | None = os.open(folder / f"{self.proc}.alive", os.O_RDWR | os.O_CREAT, 0o600)
        fcntl.flock(self._alive_fd, fcntl.LOCK_EX)
        self._leader_fd: int | None = None
        self.server: MetricsServer | None = None
        self.publish()

    @property
    def port(self) -> int:
        return self.server.port if self.server is not None else 0

    @property
    def is_leader(self) -> bool:
        return self._leader_fd is not None

    def publish(self) -> None:
        """Write this process's samples; lead the node if no one does (non-blocking)."""
        with self._lock:
            if self._users_fd is None:
                return  # closed
            write_atomic(self.folder, f"{self.proc}.json", encode(snapshot(self.registry)))
            self._try_lead()

    def _try_lead(self) -> None:
        if self._leader_fd is not None:
            return
        fd = try_lock(self.folder / LEADER)
        if fd is None:
            return
        self._leader_fd = fd  # held until close or death: the kernel releases it then
        registry = CollectorRegistry(auto_describe=False)
        registry.register(_NodeCollector(self.folder, self._lock))
        self.server = self._serve(registry)
        write_atomic(self.folder, PORT, str(self.server.port).encode())

    def _serve(self, registry: CollectorRegistry) -> MetricsServer:
        """On the port of the node's last leader where it is free (the node's `instance` stays)."""
        try:
            last = int((self.folder / PORT).read_text())
        except (FileNotFoundError, ValueError):
            last = 0
        if last:
            try:
                return serve_metrics(registry, self.host, last)
            except OSError:  # taken by another program meanwhile
                pass
        return serve_metrics(registry, self.host, 0)

    def close(self) -> None:
        """Stop serving, write the last samples, give up the locks (the next leader folds this
        process's file); the last process of the node removes the folder."""
        server, self.server = self.server, None
        if server is not None:
            server.stop()  # before taking the lock: a scrape in flight holds it
        with self._lock:
            if self._users_fd is None:
                return
            write_atomic(self.folder, f"{self.proc}.json", encode(snapshot(self.registry)))
            for fd in (self._leader_fd, self._alive_fd):
                if fd is not None:
                    os.close(fd)
            self._leader_fd = self._alive_fd = None
            fd, self._users_fd = self._users_fd, None
            leave_folder(self.folder, fd)
