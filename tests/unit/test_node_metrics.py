"""Rollout-actor metrics once per node (services/wire/node_metrics.py, issue 36): real
writer processes (forked) share a folder, one of them serves the node's endpoint, scraped
over HTTP on loopback. Counters and histograms are summed over every process, also killed
and closed ones; gauges are min / max over the live ones; a killed leader is replaced on
the same port with the same sums; folding gone processes never counts them twice; the
number of series does not grow with the number of processes."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import pytest
from prometheus_client.parser import text_string_to_metric_families

from services.wire.metrics import ActorMetrics
from services.wire.node_metrics import FOLDED, PORT, PROCESSES_METRIC, NodeMetrics, decode

CTX = mp.get_context("fork")  # 64 writers in seconds: no interpreter start per process
CLOSE_STEPS = 1000  # a writer told to close simulates this many more steps first

Series = dict[tuple[str, tuple[tuple[str, str], ...]], float]


def _writer(folder: str, steps: int, version: int, period_s: float | None, reports, stop) -> None:
    """One actor process: its counters, histogram and gauge set once; a snapshot at start
    (and every `period_s`: its rounds); reports (pid, port) at start and when it leads."""
    m = ActorMetrics()
    m.agent_steps.inc(steps)
    m.chunks_sent.labels("learner", "accepted").inc(steps)
    m.rollout_seconds.observe(steps / 1000)
    m.policy_version.set(version)
    node = NodeMetrics(m.registry, Path(folder))
    reports.put((os.getpid(), node.port))
    led = node.is_leader
    while not stop.wait(period_s):
        node.publish()
        if node.is_leader and not led:
            led = True
            reports.put((os.getpid(), node.port))
    m.agent_steps.inc(CLOSE_STEPS)
    node.close()


@dataclass
class Writer:
    proc: mp.process.BaseProcess
    stop: object  # multiprocessing Event


@dataclass
class Node:
    folder: Path
    writers: dict[int, Writer]  # pid -> writer
    reports: object  # multiprocessing Queue of (pid, port)
    leader: int = 0
    port: int = 0

    def take_reports(self, count: int, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        for _ in range(count):
            pid, port = self.reports.get(timeout=max(deadline - time.monotonic(), 0.1))
            if port:
                self.leader, self.port = pid, port

    def kill(self, pid: int) -> None:
        os.kill(pid, signal.SIGKILL)
        self.writers.pop(pid).proc.join(10)

    def close(self, pid: int) -> None:
        w = self.writers.pop(pid)
        w.stop.set()
        w.proc.join(10)
        assert w.proc.exitcode == 0

    def end(self) -> None:
        for pid in list(self.writers):
            self.close(pid)


def _start(folder: Path, specs: list[tuple[int, int]], period_s: float | None = None) -> Node:
    """Writers of (steps, version) each, in turn (the first one leads the node)."""
    node = Node(folder, {}, CTX.Queue())
    for steps, version in specs:
        stop = CTX.Event()
        p = CTX.Process(target=_writer, args=(str(folder), steps, version, period_s, node.reports, stop), daemon=True)
        p.start()
        assert p.pid is not None
        node.writers[p.pid] = Writer(p, stop)
    node.take_reports(len(specs))
    assert node.leader in node.writers and node.port > 0
    return node


def _scrape(port: int) -> Series:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def _value(series: Series, name: str, **labels: str) -> float:
    return series[(name, tuple(sorted(labels.items())))]


def _end(node: Node):
    node.end()
    while not node.reports.empty():
        node.reports.get()


@pytest.fixture
def nodes():
    started: list[Node] = []
    yield started
    for node in started:
        for pid in list(node.writers):
            node.kill(pid)


def test_counters_summed_over_all_gauges_over_live_processes_and_folding_counts_once(tmp_path, nodes):
    folder = tmp_path / "teamhoi-metrics" / "k"
    node = _start(folder, [(1, 4), (20, 7), (300, 5)])
    nodes.append(node)
    s = _scrape(node.port)
    assert _value(s, "teamhoi_actor_agent_steps_total") == 321
    assert _value(s, "teamhoi_actor_chunks_sent_total", service="learner", outcome="accepted") == 321
    assert _value(s, "teamhoi_actor_rollout_seconds_count") == 3
    assert _value(s, "teamhoi_actor_rollout_seconds_sum") == pytest.approx(0.321)
    for le, n in (("0.005", 1), ("0.025", 2), ("0.5", 3), ("+Inf", 3)):
        assert _value(s, "teamhoi_actor_rollout_seconds_bucket", le=le) == n, le
    assert _value(s, "teamhoi_actor_policy_version", stat="min") == 4
    assert _value(s, "teamhoi_actor_policy_version", stat="max") == 7
    assert _value(s, PROCESSES_METRIC) == 3
    assert not any("actor" in dict(labels) for _, labels in s), "a series names an actor"
    assert not any(name.endswith("_created") for name, _ in s)

    # a process killed (SIGKILL: no last word): its counters stay, its gauges go
    victim = next(pid for pid in node.writers if pid != node.leader and _version_of(folder, pid) == 7)
    victim_file = next(folder.glob(f"proc-{victim}-*.json"))
    saved = victim_file.read_bytes()
    node.kill(victim)
    s = _scrape(node.port)
    assert _value(s, "teamhoi_actor_agent_steps_total") == 321
    assert _value(s, "teamhoi_actor_rollout_seconds_bucket", le="0.025") == 2
    assert _value(s, "teamhoi_actor_policy_version", stat="max") == 5
    assert _value(s, PROCESSES_METRIC) == 2
    assert (folder / FOLDED).exists() and not victim_file.exists() and not victim_file.with_suffix(".alive").exists()
    assert _scrape(node.port) == s  # folded once: scraping again changes nothing

    # a leader that died after writing folded.json but before removing the gone process's
    # files: the next read finds them listed as folded, removes them, counts them once
    victim_file.write_bytes(saved)
    victim_file.with_suffix(".alive").touch()
    assert _scrape(node.port) == s and not victim_file.exists()

    # a process that closes: its last snapshot (written at close) is kept
    other = next(pid for pid in node.writers if pid != node.leader)
    node.close(other)
    s = _scrape(node.port)
    assert _value(s, "teamhoi_actor_agent_steps_total") == 321 + CLOSE_STEPS
    assert _value(s, PROCESSES_METRIC) == 1
    left = [p.name for p in folder.glob("proc-*")]  # the gone ones' files folded away
    assert len(left) == 2 and all(name.startswith(f"proc-{node.leader}-") for name in left), left
    _end(node)
    assert not folder.exists()  # the last process of the node removed it


def _version_of(folder: Path, pid: int) -> float:
    families = decode(next(folder.glob(f"proc-{pid}-*.json")).read_bytes())
    return next(iter(families["teamhoi_actor_policy_version"].samples.values()))


def test_a_killed_leader_is_replaced_on_its_port_with_the_same_sums(tmp_path, nodes):
    folder = tmp_path / "teamhoi-metrics" / "k"
    node = _start(folder, [(1, 3), (20, 3), (300, 3)], period_s=0.05)
    nodes.append(node)
    before = _scrape(node.port)
    assert _value(before, "teamhoi_actor_agent_steps_total") == 321
    old_leader, port = node.leader, node.port
    assert int((folder / PORT).read_text()) == port
    node.kill(old_leader)
    node.take_reports(1, timeout_s=10.0)  # one of the others leads after its next round
    assert node.leader != old_leader and node.leader in node.writers
    assert node.port == port  # the node keeps its scrape target (`instance`)
    after = _scrape(node.port)
    assert _value(after, "teamhoi_actor_agent_steps_total") == 321  # the dead leader's steps too
    assert _value(after, "teamhoi_actor_rollout_seconds_count") == 3
    assert _value(after, PROCESSES_METRIC) == 2
    assert {k for k in after if k[0] != PROCESSES_METRIC} == {k for k in before if k[0] != PROCESSES_METRIC}
    _end(node)
    assert not folder.exists()


def test_the_series_are_as_many_with_64_processes_as_with_2(tmp_path, nodes):
    scraped: dict[int, Series] = {}
    for n in (2, 64):
        t0 = time.monotonic()
        node = _start(tmp_path / f"n{n}", [(10, 2)] * n)
        nodes.append(node)
        scraped[n] = _scrape(node.port)
        assert time.monotonic() - t0 < 300, "starting the writers took too long"  # bounded on a loaded machine
        _end(node)
    for n, s in scraped.items():
        assert _value(s, PROCESSES_METRIC) == n
        assert _value(s, "teamhoi_actor_agent_steps_total") == 10 * n
        assert _value(s, "teamhoi_actor_policy_version", stat="min") == 2
    assert scraped[2].keys() == scraped[64].keys()  # the same series, not only as many
    assert len(scraped[64]) == len(scraped[2]) < 100


def test_a_folder_left_by_a_node_whose_processes_all_died_is_not_summed_in(tmp_path, nodes):
    """Every process of a node SIGKILLed (a crash; or an earlier run on the same Redis and
    key prefix): its files stay. The next process to start finds no one using the folder and
    removes it first: its node's sums are its own."""
    folder = tmp_path / "teamhoi-metrics" / "k"
    crashed = _start(folder, [(1, 4), (20, 4)])
    nodes.append(crashed)
    for pid in list(crashed.writers):
        crashed.kill(pid)
    assert len(list(folder.glob("proc-*.json"))) == 2  # left behind
    node = _start(folder, [(300, 5)])
    nodes.append(node)
    s = _scrape(node.port)
    assert _value(s, "teamhoi_actor_agent_steps_total") == 300
    assert _value(s, PROCESSES_METRIC) == 1
    assert _value(s, "teamhoi_actor_policy_version", stat="min") == 5
    _end(node)
