"""Ctrl-C and SIGTERM in `teamhoi train --local | --cluster`: everything this process started
is stopped within a bound, whatever state Redis or the services are in.

`StopGuard` turns the first SIGINT or SIGTERM into a KeyboardInterrupt in the main thread
(the launcher's `finally` then stops actors, services, Ray and Redis in reverse start order;
each service checkpoints its last completed update on SIGTERM) and arms a watchdog: if the
process is still running `hard_stop_s` after the signal (a service that does not leave, a
Redis that does not answer, a library that swallowed the KeyboardInterrupt), every process
descended from this one is killed (SIGKILL) and the process exits 128 + signal at once. A
second signal does that immediately.

Ray's driver installs its own SIGTERM handler (`sys.exit`) in `ray.init`; `reinstall()` puts
the guard's back afterwards (services.run.launcher.start_ray).

Descendants are read from /proc (Linux): the supervised services and the private
redis-server run in sessions of their own (a terminal's Ctrl-C must not reach them before
the launcher has stopped their users) but remain this process's children, and Ray's
processes (GCS, raylet, its `DashboardAgent` / `RuntimeEnvAgent`, workers) are children of
this process or of its raylet. `reap()` kills what is left of a snapshot taken before the
orderly stop: a Ray agent whose raylet was killed is reparented away from us and would
otherwise stay running.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger(__name__)

HARD_STOP_S = 8.0  # the orderly stop's budget; the process is gone within ~HARD_STOP_S + 1 s
REAP_GRACE_S = 2.0  # SIGTERM, then SIGKILL, for leftovers of the orderly stop


@dataclass(frozen=True)
class Proc:
    """A process by pid and start time (a pid reused by an unrelated process is not ours)."""

    pid: int
    start: int
    name: str

    def alive(self) -> bool:
        st = _stat(self.pid)
        return st is not None and st[2] == self.start and st[3] != "Z"


def _stat(pid: int) -> tuple[int, str, int, str] | None:
    """(ppid, comm, start time, state) of a process, None when it is gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            raw = fh.read().decode(errors="replace")
    except OSError:
        return None
    comm = raw[raw.index("(") + 1 : raw.rindex(")")]
    rest = raw[raw.rindex(")") + 2 :].split()
    return int(rest[1]), comm, int(rest[19]), rest[0]


def descendants(pid: int | None = None) -> list[Proc]:
    """Every living process descended from `pid` (default: this one), parents first."""
    root = os.getpid() if pid is None else pid
    children: dict[int, list[int]] = {}
    info: dict[int, tuple[int, str, int, str]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            st = _stat(int(entry))
            if st is not None:
                info[int(entry)] = st
                children.setdefault(st[0], []).append(int(entry))
    out, todo = [], list(children.get(root, []))
    while todo:
        p = todo.pop(0)
        ppid, comm, start, state = info[p]
        if state != "Z":
            out.append(Proc(p, start, comm))
        todo += children.get(p, [])
    return out


def signal_all(procs: list[Proc], sig: int) -> list[Proc]:
    """Send `sig` to those of `procs` still alive; returns them."""
    hit = []
    for p in procs:
        if p.alive():
            try:
                os.kill(p.pid, sig)
                hit.append(p)
            except ProcessLookupError:
                pass
    return hit


def reap(snapshot: list[Proc], grace_s: float = REAP_GRACE_S) -> list[Proc]:
    """Stop what is left of `snapshot` (SIGTERM, SIGKILL after `grace_s`); returns what was left."""
    left = [p for p in snapshot if p.alive()]
    if not left:
        return []
    signal_all(left, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    while time.monotonic() < deadline and any(p.alive() for p in left):
        time.sleep(0.05)
    signal_all(left, signal.SIGKILL)
    return left


class StopGuard:
    """SIGINT / SIGTERM of the launcher (module docstring). `signum`: the first stop signal.
    Use `stop_guard()`: the outermost one (a curriculum's, else the launcher's) owns the
    handlers, and on leaving stops what is left of the processes it has seen."""

    _active: StopGuard | None = None

    def __init__(self, hard_stop_s: float = HARD_STOP_S):
        self.hard_stop_s = hard_stop_s
        self.signum: int | None = None
        self.known: dict[int, Proc] = {}  # descendants seen (note_processes, the signal)
        self._previous: dict[int, object] = {}
        self._done = threading.Event()
        # Last words of a hard stop (the launcher's: the newest checkpoint, the resume command).
        self.farewell: Callable[[], None] | None = None

    def __enter__(self) -> StopGuard:
        StopGuard._active = self
        self._install()
        return self

    def __exit__(self, *exc) -> None:
        try:
            left = reap(list(self.known.values()))
            if left:
                log.warning(
                    "stopped %d process(es) the run left behind: %s",
                    len(left),
                    ", ".join(f"{p.name} ({p.pid})" for p in left),
                )
        finally:
            self._done.set()  # the orderly stop is over: the watchdog stands down
            for sig, handler in self._previous.items():
                signal.signal(sig, handler)
            self._previous = {}
            StopGuard._active = None

    def _install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous = signal.signal(sig, self._handle)
            self._previous.setdefault(sig, previous)

    @classmethod
    def reinstall(cls) -> None:
        """Put the active guard's handlers back (after `ray.init` replaced SIGTERM's)."""
        if cls._active is not None:
            cls._active._install()

    def note_processes(self) -> None:
        """Remember this process's descendants now (before an orderly stop kills parents
        whose children would then no longer be found under this process)."""
        self.known.update({p.pid: p for p in descendants()})

    @property
    def exit_code(self) -> int:
        return 128 + int(self.signum) if self.signum is not None else 0

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum is not None else ""

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            self.hard_stop(f"{signal.Signals(signum).name} again")
        self.signum = signum
        self.note_processes()
        threading.Thread(target=self._watch, name="stop-watchdog", daemon=True).start()
        raise KeyboardInterrupt(self.name)

    def _watch(self) -> None:
        if not self._done.wait(self.hard_stop_s):
            self.hard_stop(f"still stopping {self.hard_stop_s:g} s after {self.name}")

    def hard_stop(self, reason: str) -> None:
        """Kill every descendant process and leave now (exit 128 + the first signal)."""
        self.note_processes()
        killed = signal_all(list(self.known.values()), signal.SIGKILL)
        names = ", ".join(sorted({p.name for p in killed})) or "none"
        print(f"stop: {reason}: killed {len(killed)} process(es) still running ({names}); exiting", flush=True)
        try:
            if self.farewell is not None:
                self.farewell()
        finally:
            sys.stdout.flush()
            os._exit(self.exit_code or 130)


@contextlib.contextmanager
def stop_guard(hard_stop_s: float = HARD_STOP_S):
    """The active StopGuard, or a new one owned by this block."""
    if StopGuard._active is not None:
        yield StopGuard._active
        return
    with StopGuard(hard_stop_s) as guard:
        yield guard
