"""Start and stop a private `redis-server` (local mode and tests; ARCHITECTURE "Real components").

The server listens on 127.0.0.1 on a free port with persistence off (`--save ""
--appendonly no`): weights in Redis are a cache of what the learner and discriminator hold,
not a store of record (checkpoints are on disk). It requires a password (`--requirepass`,
random per server unless given), carried by `url` (redis://:<password>@host:port/0), so
another user of the machine cannot read or replace weights (docs/reliability.md).
"""

from __future__ import annotations

import logging
import shutil
import socket
import subprocess
import tempfile
import time

log = logging.getLogger(__name__)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def find_redis_server(executable: str = "redis-server") -> str:
    """The redis-server executable on PATH (also `teamhoi train`'s check before it starts anything)."""
    exe = shutil.which(executable)
    if exe is None:
        raise FileNotFoundError(
            f"{executable!r} not found on PATH; install redis-server (scripts/setup.sh does) or pass --redis-url"
        )
    return exe


class RedisServer:
    """A redis-server child process. Use as a context manager or call start()/stop()."""

    def __init__(self, port: int | None = None, host: str = "127.0.0.1", executable: str = "redis-server",
                 password: str | None = None):
        from services.common.auth import new_secret

        self.password = password if password is not None else new_secret()
        self.host = host
        self.port = port
        self.executable = executable
        self.proc: subprocess.Popen | None = None
        self._dir: tempfile.TemporaryDirectory | None = None

    @property
    def url(self) -> str:
        auth = f":{self.password}@" if self.password else ""
        return f"redis://{auth}{self.host}:{self.port}/0"

    def start(self, timeout_s: float = 10.0) -> "RedisServer":
        exe = find_redis_server(self.executable)
        requested = self.port
        attempts = 1 if requested is not None else 3  # a free port can be taken before redis binds it
        err = ""
        for attempt in range(attempts):
            port = requested if requested is not None else free_port(self.host)
            self._dir = tempfile.TemporaryDirectory(prefix="teamhoi-redis-")
            self.proc = subprocess.Popen(
                [exe, "--port", str(port), "--bind", self.host, "--save", "", "--appendonly", "no",
                 "--dir", self._dir.name, "--protected-mode", "yes", "--loglevel", "warning"]
                + (["--requirepass", self.password] if self.password else []),
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                # Own session: a Ctrl-C to the launcher's process group must not kill Redis
                # before the services have stopped using it; stop() ends it.
                start_new_session=True,
            )
            self.port = port
            if self._wait_ready(timeout_s):
                log.info("redis-server pid %d on %s:%d (password required)", self.proc.pid, self.host, self.port)
                return self
            err = self._kill()
            if attempt + 1 < attempts:
                log.warning("redis-server on port %d did not start (%s); retrying on another port", port, err)
        raise RuntimeError(f"redis-server did not become ready on {self.host}: {err}")

    def _wait_ready(self, timeout_s: float) -> bool:
        import redis

        deadline = time.monotonic() + timeout_s
        client = redis.Redis(host=self.host, port=self.port, password=self.password or None,
                             socket_connect_timeout=0.5)
        try:
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    return False
                try:
                    if client.ping():
                        return True
                except redis.exceptions.ConnectionError:
                    time.sleep(0.05)
            return False
        finally:
            client.close()

    def _kill(self) -> str:
        err = ""
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.terminate()
                try:
                    self.proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()
            if self.proc.stderr is not None:
                err = self.proc.stderr.read().decode(errors="replace").strip()
                self.proc.stderr.close()
            self.proc = None
        if self._dir is not None:
            self._dir.cleanup()
            self._dir = None
        return err

    def stop(self) -> None:
        if self.proc is not None:
            log.info("stopping redis-server pid %d", self.proc.pid)
        self._kill()

    def __enter__(self) -> "RedisServer":
        return self.start() if self.proc is None else self

    def __exit__(self, *exc) -> None:
        self.stop()
