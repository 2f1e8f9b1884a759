"""The local mode's service supervisor: the learner and the discriminator as their own
processes (`python -m services.learner` / `python -m services.discriminator`, as in the
cluster), restarted when they die.

Each `SupervisedService` owns one child process on loopback ports that its first
incarnation binds itself (port 0: the kernel picks, so no port is chosen here and bound
later, when another user could have taken it) and reports back through a pipe
(`$TEAMHOI_PORTS_FD`, `report_ports`); restarts bind the same ports (actors and
Prometheus keep dialling the same addresses). A child counts as healthy only when the
ports answering are held by that child (services.run.proc_net), so a process that took
a port while the service was down is never taken for it. The child reads its addresses,
the Redis URL, the run's token and every other `ServiceSettings` field from the
environment (`ServiceSettings.ENV`) and the run's configuration from `<run>/config.yaml`;
its output goes to `<run>/logs/<kind>.log`.

`poll()` (called from the launcher's supervision loop, never blocking) notices a child that
exited without being asked to, and starts it again: the new process resumes from the newest
checkpoint of `<run>/<kind>/` (services.run.serve), and its incarnation is one higher.
More than `service_max_restarts` deaths of one service within `RESTART_WINDOW_S` are a crash
loop: `ServiceCrashLoop` ends the run, naming the service, its exit code and its log. A
(re)started child that does not answer its health check within `service_start_timeout_s` is
killed and counted as a death. Children run in their own session (a terminal's Ctrl-C
reaches the launcher, which stops them with SIGTERM) and leave by themselves when the
launcher dies (`TEAMHOI_SUPERVISOR_PID`, services.run.serve).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from services.run.proc_net import listening_sockets
from services.wire.credentials import Role
from services.wire.grpc_util import DISCRIMINATOR_SERVICE, LEARNER_SERVICE, check_health
from services.wire.settings import RUN_ENV, ServiceSettings

log = logging.getLogger(__name__)

RESTART_WINDOW_S = 600.0  # deaths counted towards service_max_restarts (as ACTOR_CRASH_WINDOW_S)
HEALTH_CHECK_EVERY_S = 0.5  # while a (re)started child has not answered yet
STOP_GRACE_S = 20.0  # SIGTERM, then SIGKILL (a run that finished: its services leave by themselves)
INTERRUPT_GRACE_S = 5.0  # the same after Ctrl-C / SIGTERM (services.run.shutdown.HARD_STOP_S bounds it all)


PORTS_FD_VAR = "TEAMHOI_PORTS_FD"
ADDRESS_VAR = {
    "learner": ("TEAMHOI_LEARNER_ADDRESS", "TEAMHOI_LEARNER_METRICS_PORT"),
    "discriminator": ("TEAMHOI_DISCRIMINATOR_ADDRESS", "TEAMHOI_DISCRIMINATOR_METRICS_PORT"),
}


def report_ports(grpc_port: int, metrics_port: int, environ=os.environ) -> None:
    """The child's side: write the ports it bound to its supervisor's pipe (a no-op when not
    supervised), once."""
    fd = environ.pop(PORTS_FD_VAR, None)
    if fd is None:
        return
    try:
        os.write(int(fd), (json.dumps({"grpc": int(grpc_port), "metrics": int(metrics_port)}) + "\n").encode())
    finally:
        os.close(int(fd))


class ServiceCrashLoop(RuntimeError):
    """A supervised service died more often than service_max_restarts within RESTART_WINDOW_S."""


def service_environment(settings: ServiceSettings, kind: str, num_actors: int, base_env=None) -> dict[str, str]:
    """The environment of a supervised child: every ServiceSettings field that has a
    variable, the actor count, this process as the supervisor; no run figures of the
    caller's environment (the child takes them from the run's config.yaml). `settings` are the
    child's own (ServiceSettings.for_role): its Redis user, the callers' tokens it checks, and
    no secret of the caller's environment."""
    env = {
        k: v
        for k, v in (os.environ if base_env is None else base_env).items()
        if k not in RUN_ENV
        and k not in ServiceSettings.ENV.values()
        and k not in ServiceSettings.CREDENTIAL_ENV
        and not k.startswith("RAY_AUTH_")
    }  # the services use no Ray: not its token either
    env.update(settings.credentials.environment())
    for name, var in ServiceSettings.ENV.items():
        if name in ("ray_address", "external_services", "advertise_host"):
            continue
        value = getattr(settings, name)
        if value is None:
            continue
        env[var] = ("1" if value else "0") if isinstance(value, bool) else str(value)
    env["TEAMHOI_NUM_ACTORS"] = str(int(num_actors))
    env["TEAMHOI_SUPERVISOR_PID"] = str(os.getpid())
    env["PYTHONUNBUFFERED"] = "1"
    repo = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join(
        dict.fromkeys([repo] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    )
    return env


@dataclass
class SupervisedService:
    kind: str  # "learner" | "discriminator"
    address: str  # 127.0.0.1:port, fixed over restarts
    metrics_port: int
    command: list[str]
    env: dict[str, str] = field(repr=False)  # holds the token and the Redis URL
    log_path: Path
    max_restarts: int
    start_timeout_s: float
    tls: object = None
    proc: subprocess.Popen | None = None
    incarnation: int = -1
    deaths: list[float] = field(default_factory=list)
    restarts: int = 0
    healthy: bool = False
    _started_at: float = 0.0
    _checked_at: float = -1e9
    _stopping: bool = False
    _ports_fd: int | None = None  # the pipe the child reports its bound ports on
    _ports_read: bytes = b""

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def start(self) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self.incarnation += 1
        self._close_ports_pipe()
        read_end, write_end = os.pipe()
        try:
            with open(self.log_path, "ab") as out:
                out.write(f"--- {self.kind} incarnation {self.incarnation} ---\n".encode())
                out.flush()
                self.proc = subprocess.Popen(
                    self.command,
                    env={**self.env, PORTS_FD_VAR: str(write_end)},
                    stdout=out,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    start_new_session=True,
                    pass_fds=(write_end,),
                )
        except BaseException:
            os.close(read_end)
            raise
        finally:
            os.close(write_end)
        os.set_blocking(read_end, False)
        self._ports_fd, self._ports_read = read_end, b""
        self.healthy = False
        self._started_at = time.monotonic()
        log.info("started %s (pid %d, incarnation %d) on %s", self.kind, self.proc.pid, self.incarnation, self.address)

    def _close_ports_pipe(self) -> None:
        if self._ports_fd is not None:
            os.close(self._ports_fd)
            self._ports_fd = None

    def _take_ports(self) -> bool:
        """Read the child's report of its bound ports (non-blocking); True once it came. The
        first incarnation's ports become the service's, later ones must bind the same."""
        if self._ports_fd is None:
            return True
        try:
            data = os.read(self._ports_fd, 4096)
        except BlockingIOError:
            return False
        self._ports_read += data
        if b"\n" not in self._ports_read:
            if not data:  # the child closed its end without a report: it died or is not a service
                self._close_ports_pipe()
                log.error("%s (pid %d) closed its port report without one", self.kind, self.proc.pid)
                self.kill()
            return False
        self._close_ports_pipe()
        report = json.loads(self._ports_read.split(b"\n")[0])
        grpc_port, metrics_port = int(report["grpc"]), int(report["metrics"])
        host, _, port = self.address.rpartition(":")
        if int(port) == 0:  # the first incarnation: these are the service's ports from now on
            self.address, self.metrics_port = f"{host}:{grpc_port}", metrics_port
            address_var, metrics_var = ADDRESS_VAR[self.kind]
            self.env = {**self.env, address_var: self.address, metrics_var: str(metrics_port)}
        elif (grpc_port, metrics_port) != (int(port), self.metrics_port):
            log.error(
                "%s (pid %d) bound ports %d / %d, not its service's %s / %d; killing it",
                self.kind,
                self.proc.pid,
                grpc_port,
                metrics_port,
                self.address,
                self.metrics_port,
            )
            self.kill()
            return False
        return True

    def holds_its_ports(self) -> bool:
        """Whether the ports of the service are listened on by this very child."""
        held = {port for _, port in listening_sockets(self.proc.pid)}
        return int(self.address.rpartition(":")[2]) in held and self.metrics_port in held

    def _check_health(self) -> bool:
        name = LEARNER_SERVICE if self.kind == "learner" else DISCRIMINATOR_SERVICE
        if self.proc is None or self.proc.poll() is not None or not self._take_ports() or not self.holds_its_ports():
            return False  # not reported yet, or someone else answers on the port
        try:
            return check_health(self.address, name, timeout_s=1.0, tls=self.tls) == "SERVING"
        except Exception:
            return False

    def wait_healthy(self) -> None:
        """Block until the child answers SERVING (start-up); ServiceCrashLoop if it dies."""
        deadline = self._started_at + self.start_timeout_s
        while not self._check_health():
            if self.proc.poll() is not None:
                raise ServiceCrashLoop(
                    f"{self.kind} exited with code {self.proc.returncode} while starting; see "
                    f"{self.log_path}:\n{self.log_tail()}"
                )
            if time.monotonic() > deadline:
                self.kill()
                raise ServiceCrashLoop(
                    f"{self.kind} did not answer its health check within "
                    f"{self.start_timeout_s:g} s (service_start_timeout_s); see {self.log_path}"
                )
            time.sleep(0.2)
        self.healthy = True

    def poll(self, finished: bool = False) -> bool:
        """Restart the child if it died (True when it was restarted). `finished`: the run has
        its last update, so a child that exited 0 by itself is done, not dead."""
        if self._stopping or self.proc is None:
            return False
        code = self.proc.poll()
        now = time.monotonic()
        if code is None:
            if not self.healthy and now - self._checked_at >= HEALTH_CHECK_EVERY_S:
                self._checked_at = now
                self.healthy = self._check_health()
                if self.healthy:
                    log.warning(
                        "%s incarnation %d (pid %d) is serving again (%.1f s after its start)",
                        self.kind,
                        self.incarnation,
                        self.proc.pid,
                        now - self._started_at,
                    )
                elif now - self._started_at > self.start_timeout_s:
                    log.error(
                        "%s (pid %d) did not answer its health check within %.0f s; killing it",
                        self.kind,
                        self.proc.pid,
                        self.start_timeout_s,
                    )
                    self.kill()
            return False
        if code == 0 and finished:
            return False
        self.deaths = [t for t in self.deaths if now - t < RESTART_WINDOW_S] + [now]
        if len(self.deaths) > self.max_restarts:
            raise ServiceCrashLoop(
                f"{self.kind} died {len(self.deaths)} times within {RESTART_WINDOW_S:.0f} s "
                f"(service_max_restarts {self.max_restarts}); last exit code {code}; see "
                f"{self.log_path}:\n{self.log_tail()}"
            )
        how = f"signal {-code}" if code < 0 else f"exit code {code}"
        log.warning(
            "%s (pid %d, incarnation %d) died (%s); restarting it from its newest checkpoint",
            self.kind,
            self.proc.pid,
            self.incarnation,
            how,
        )
        self.restarts += 1
        self.start()
        return True

    def log_tail(self, lines: int = 20) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=30)

    def terminate(self) -> None:
        """SIGTERM (the service checkpoints its last completed update and exits 0); no wait."""
        self._stopping = True
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)

    def stop(self, grace_s: float = STOP_GRACE_S) -> None:
        """SIGTERM, SIGKILL after `grace_s`."""
        self.terminate()
        self.wait_or_kill(time.monotonic() + grace_s)

    def wait_or_kill(self, deadline: float) -> None:
        """Wait until `deadline` (monotonic) for the child to leave, then SIGKILL it."""
        if self.proc is None or self.proc.poll() is not None:
            return
        try:
            self.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning(
                "%s (pid %d) did not leave within its stop grace after SIGTERM; killing it", self.kind, self.proc.pid
            )
            self.kill()


class ServiceSupervisor:
    """The supervised services of one local run; `on_change` runs after every (re)start
    (the launcher rewrites services.json)."""

    def __init__(
        self,
        cfg,
        settings: ServiceSettings,
        run_dir: Path,
        num_actors: int,
        kinds: list[str],
        on_change: Callable[[], None] | None = None,
    ):
        self.services: dict[str, SupervisedService] = {}
        self.on_change = on_change
        config_path = run_dir / "config.yaml"  # written by the launcher (write_config) before this
        for kind in kinds:
            port, metrics_port = 0, 0  # the first incarnation binds and reports them (module docstring)
            address = f"127.0.0.1:{port}"
            s = settings

            s = replace(
                s,
                metrics_host="127.0.0.1",
                learner_address=address if kind == "learner" else s.learner_address,
                discriminator_address=address if kind == "discriminator" else s.discriminator_address,
                learner_metrics_port=metrics_port if kind == "learner" else 0,
                discriminator_metrics_port=metrics_port if kind == "discriminator" else 0,
            )
            command = [
                sys.executable,
                "-m",
                f"services.{kind}",
                "--preset",
                cfg.preset,
                "--config",
                str(config_path),
                "--set",
                f"train.device={cfg.device}",
                "--output",
                str(run_dir),
            ]
            self.services[kind] = SupervisedService(
                kind,
                address,
                metrics_port,
                command,
                service_environment(s.for_role(Role(kind)), kind, num_actors),
                run_dir / "logs" / f"{kind}.log",
                settings.service_max_restarts,
                settings.service_start_timeout_s,
                tls=settings.tls,
            )

    def start(self, in_turn: bool) -> None:
        """Start every service and wait until each answers; `in_turn`: one after the other
        (a resumed discriminator reads the round the resumed learner published)."""
        for svc in self.services.values():
            svc.start()
            if in_turn:
                svc.wait_healthy()
        for svc in self.services.values():
            svc.wait_healthy()

    def poll(self, finished: bool = False) -> None:
        changed = False
        for svc in self.services.values():
            changed |= svc.poll(finished)
        if changed and self.on_change is not None:
            self.on_change()

    def stop(self, grace_s: float = STOP_GRACE_S) -> None:
        """SIGTERM to every service at once, SIGKILL to those still running `grace_s` later
        (one bound for all: a stop never takes longer because there are two services)."""
        services = list(reversed(list(self.services.values())))
        for svc in services:
            try:
                svc.terminate()
            except Exception as exc:
                log.warning("stopping %s: %s", svc.kind, exc)
        deadline = time.monotonic() + grace_s
        for svc in services:
            try:
                svc.wait_or_kill(deadline)
            except Exception as exc:
                log.warning("stopping %s: %s", svc.kind, exc)
