"""Start and stop a private `redis-server` (local mode and tests; docs/ARCHITECTURE.md "Real components").

The server listens on 127.0.0.1 on a free port with persistence off (`--save ""
--appendonly no`): weights in Redis are a cache of what the learner and discriminator hold,
not a store of record (checkpoints are on disk). Its users are in an ACL file written per
server into its private (owner-only) folder, SHA-256 hashes only, never on its command line
(which every local user can read): `default` is the admin (random password unless given,
`url`), and with `credentials` one user per role with that role's rights
(services.wire.credentials.redis_acl_rules; `url_for(role)`), so another user of the
machine cannot read or replace weights and an actor cannot write them (docs/reliability.md).
With `tls` (cert, key, CA files) it listens with TLS only and its URLs are rediss://.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

import redis

from services.wire.credentials import Role, RunCredentials, acl_file_text, new_secret, redis_url_as

log = logging.getLogger(__name__)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class RedisTls:
    cert: str  # server certificate chain (PEM)
    key: str  # its private key
    ca: str  # the CA clients verify the server with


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

    def __init__(
        self,
        port: int | None = None,
        host: str = "127.0.0.1",
        executable: str = "redis-server",
        password: str | None = None,
        credentials: RunCredentials | None = None,
        prefix: str = "teamhoi",
        tls: RedisTls | None = None,
    ):
        if password == "":
            raise ValueError("RedisServer: an empty admin password; pass None for a random one")
        self.password = password if password is not None else new_secret()
        self.credentials = credentials or RunCredentials()
        self.prefix = prefix
        self.tls = tls
        self.host = host
        self.port = port
        self.executable = executable
        self.proc: subprocess.Popen | None = None
        self._dir: tempfile.TemporaryDirectory | None = None
        self.restarts = 0  # by keep_alive()
        self._lock = threading.Lock()  # start/stop against the keep_alive watcher
        self._stopping = threading.Event()
        self._watcher: threading.Thread | None = None

    def __repr__(self) -> str:
        return f"RedisServer({self.host}:{self.port}, users={['default'] + sorted(r.value for r in self.credentials.redis_passwords)})"

    @property
    def url(self) -> str:
        """The admin's URL (every right): the launcher's own, for set-up and clean-up only."""
        return self._url(f":{quote(self.password, safe='')}@")

    def url_for(self, role: Role) -> str:
        """The URL of `role`'s ACL user (KeyError: this server has no user for it)."""
        password = self.credentials.redis_passwords.get(role)
        if password is None:
            raise KeyError(f"this redis-server has no user for role {role.value!r}")
        return redis_url_as(self._url(""), role.value, password)

    def _url(self, auth: str) -> str:
        if self.tls is None:
            return f"redis://{auth}{self.host}:{self.port}/0"
        return f"rediss://{auth}{self.host}:{self.port}/0?ssl_ca_certs={quote(self.tls.ca, safe='/')}"

    def _args(self, port: int, folder: str) -> list[str]:
        acl = Path(folder) / "users.acl"
        fd = os.open(acl, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(acl_file_text(self.credentials, self.prefix, admin_password=self.password))
        listen = (
            ["--port", str(port)]
            if self.tls is None
            else [
                "--port",
                "0",
                "--tls-port",
                str(port),
                "--tls-cert-file",
                self.tls.cert,
                "--tls-key-file",
                self.tls.key,
                "--tls-ca-cert-file",
                self.tls.ca,
                "--tls-auth-clients",
                "no",
            ]
        )
        return listen + [
            "--bind",
            self.host,
            "--save",
            "",
            "--appendonly",
            "no",
            "--dir",
            folder,
            "--protected-mode",
            "yes",
            "--loglevel",
            "warning",
            "--aclfile",
            str(acl),
        ]

    def start(self, timeout_s: float = 10.0) -> RedisServer:
        exe = find_redis_server(self.executable)
        requested = self.port
        attempts = 1 if requested is not None else 3  # a free port can be taken before redis binds it
        err = ""
        for attempt in range(attempts):
            port = requested if requested is not None else free_port(self.host)
            self._dir = tempfile.TemporaryDirectory(prefix="teamhoi-redis-")  # mode 0700
            self.proc = subprocess.Popen(
                [exe] + self._args(port, self._dir.name),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                # Own session: a Ctrl-C to the launcher's process group must not kill Redis
                # before the services have stopped using it; stop() ends it.
                start_new_session=True,
            )
            self.port = port
            if self._wait_ready(timeout_s):
                log.info(
                    "redis-server pid %d on %s:%d (ACL users, passwords required)", self.proc.pid, self.host, self.port
                )
                return self
            err = self._kill()
            if attempt + 1 < attempts:
                log.warning("redis-server on port %d did not start (%s); retrying on another port", port, err)
        raise RuntimeError(f"redis-server did not become ready on {self.host}: {err}")

    def _wait_ready(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        client = redis.Redis.from_url(self.url, socket_connect_timeout=0.5)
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

    def _kill(self, grace_s: float = 5.0) -> str:
        err = ""
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.terminate()
                try:
                    self.proc.wait(timeout=grace_s)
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

    def keep_alive(self, poll_s: float = 0.5, max_restarts: int = 100) -> RedisServer:
        """Start the server again whenever its process dies (SIGKILL, the OOM killer) until
        stop(): on the same port, with the same users and passwords, so every client's URL
        stays valid and reconnects. Persistence is off, so it comes back empty; the weights
        are a cache the learner and discriminator publish again with their next version
        (docs/reliability.md "Redis"). The launcher's local mode uses it for the Redis it
        started; a Redis the user gave (--redis-url) is the user's to keep up."""
        self._stopping.clear()
        self._watcher = threading.Thread(
            target=self._watch, args=(poll_s, max_restarts), name="redis-keep-alive", daemon=True
        )
        self._watcher.start()
        return self

    def _watch(self, poll_s: float, max_restarts: int) -> None:
        while not self._stopping.wait(poll_s):
            with self._lock:
                if self._stopping.is_set() or self.proc is None or self.proc.poll() is None:
                    continue
                if self.restarts >= max_restarts:
                    log.error(
                        "redis-server exited %s; not restarted: %d restarts already",
                        self.proc.returncode,
                        self.restarts,
                    )
                    return
                pid, code = self.proc.pid, self.proc.returncode
                self._kill(0.0)
                self.restarts += 1
                for attempt in range(20):  # the port is ours again once the dead server's socket is gone
                    try:
                        self.start()
                        break
                    except RuntimeError as exc:
                        if attempt == 19:
                            log.error(
                                "redis-server exited %s and could not be started again on port %d: %s",
                                code,
                                self.port,
                                exc,
                            )
                            return
                        time.sleep(0.5)
                log.warning(
                    "redis-server pid %d exited %s; started again on %s:%d (pid %d, same users and "
                    "passwords, empty: the services publish their weights again)",
                    pid,
                    code,
                    self.host,
                    self.port,
                    self.proc.pid,
                )

    def stop(self, grace_s: float = 5.0) -> None:
        """SIGTERM, SIGKILL after `grace_s` (a stopped or hung server does not hold a stop up)."""
        self._stopping.set()
        with self._lock:
            if self.proc is not None:
                log.info("stopping redis-server pid %d", self.proc.pid)
            self._kill(grace_s)
        if self._watcher is not None and self._watcher is not threading.current_thread():
            self._watcher.join(timeout=5.0)
            self._watcher = None

    def __enter__(self) -> RedisServer:
        return self.start() if self.proc is None else self

    def __exit__(self, *exc) -> None:
        self.stop()
