"""Local mode's Redis comes back after a SIGKILL (issue 38; docs/reliability.md "Redis"):
the launcher's RedisServer.keep_alive() starts redis-server again on the same port with the
same users and passwords, so the URLs every service and actor holds keep working."""

from __future__ import annotations

import os
import signal
import time

import pytest
import redis

from services.weights.redis_server import RedisServer, find_redis_server
from services.wire.credentials import Role, RunCredentials


@pytest.fixture()
def server():
    try:
        find_redis_server()
    except FileNotFoundError as exc:
        pytest.skip(str(exc))
    creds = RunCredentials.generate()
    srv = RedisServer(credentials=creds, prefix="teamhoi").start().keep_alive(poll_s=0.1)
    yield srv
    srv.stop()


def _wait_new_pid(srv: RedisServer, old: int, timeout_s: float = 15.0) -> int:
    """The pid of the server that replaced `old`, once the watcher's restart has finished: it
    holds the server's lock from the death until the new process answers. Without that wait
    the next kill could hit the new process while the watcher still waited for it to answer;
    the watcher then starts it again inside the same restart (counted once), which made this
    test flaky on a loaded machine."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        proc = srv.proc
        if proc is not None and proc.pid != old and proc.poll() is None:
            with srv._lock:  # the restart in progress, if any, is over
                proc = srv.proc
            if proc is not None and proc.poll() is None:
                return proc.pid
        time.sleep(0.05)
    raise AssertionError(f"redis-server pid {old} was not replaced in {timeout_s} s")


def _retry(fn, timeout_s: float = 10.0):
    t_end = time.monotonic() + timeout_s
    while True:
        try:
            return fn()
        except redis.exceptions.ConnectionError:
            if time.monotonic() > t_end:
                raise
            time.sleep(0.1)


def test_a_sigkilled_redis_comes_back_on_its_port_with_its_passwords(server):
    port, admin_url, learner_url = server.port, server.url, server.url_for(Role.LEARNER)
    learner = redis.Redis.from_url(learner_url)
    learner.set("teamhoi:policy:weights", b"v1")
    for kill in range(2):
        old = server.proc.pid
        os.kill(old, signal.SIGKILL)
        new = _wait_new_pid(server, old)
        assert new != old and server.port == port and server.restarts == kill + 1
        # The same URL objects: same port, same admin password, same role users.
        assert server.url == admin_url and server.url_for(Role.LEARNER) == learner_url
        assert _retry(lambda: redis.Redis.from_url(admin_url).ping())
        # Empty (no persistence), and the learner's user may write its keys again.
        assert _retry(lambda: learner.get("teamhoi:policy:weights")) is None
        learner.set("teamhoi:policy:weights", b"v2")
        # The actor's user still may not write weights (the ACL file was written again).
        actor = redis.Redis.from_url(server.url_for(Role.ACTOR))
        with pytest.raises(redis.exceptions.NoPermissionError):
            actor.set("teamhoi:policy:weights", b"bad")
    learner.close()


def test_stop_is_final(server):
    pid = server.proc.pid
    server.stop()
    time.sleep(0.5)
    assert server.proc is None and server.restarts == 0
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
