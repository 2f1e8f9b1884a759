"""The engine of deploy/compose-check.sh: docker-compose.yml run by a real compose on a real
Docker engine, a short training to the launcher's exit 0, then every dashboard panel query
asked of the compose Prometheus.

The shell script has the engine, the images, the secrets and the run folder ready and the
compose variables exported; it tears everything down afterwards. This part:

1. `compose up -d --no-build --scale ray-worker=2`: compose starts the services in their
   depends_on order, health-gated as the file says, and returns once the launcher started.
2. Follows the launcher to its exit (its exit status is the run's verdict); with --chaos,
   meanwhile, SIGKILLs one random container (its init process, see Chaos) among the ray
   workers, the learner, the discriminator, Redis and a learner-group follower every K
   seconds; compose's restart policy (`restart: on-failure`) brings each back.
3. The learner and discriminator must then exit 0 with a final checkpoint; the launcher's
   `done: iterations=I` must be the requested count.
4. Every PromQL expression of every panel of the provisioned Grafana dashboards (variables at
   "All", as Grafana sends them) is asked over the run's time range through the HTTP API of
   the compose Prometheus (published on 127.0.0.1:$TEAMHOI_PROMETHEUS_PORT).
5. No secret value (tokens, passwords) may appear in any container's log.

Last line: `compose: containers=C iterations=I panels with data=P/Q image MB=S`
(with --chaos: ` kills=K redone updates=R`). Exit 0 only when every step worked and P = Q.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.parse
import urllib.request
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compose_file import REPO, dashboard_queries, load_compose  # noqa: E402

DONE = re.compile(r"done: iterations=(\d+) samples=(\d+) policy_version=(\d+) discriminator_version=(\d+)")
# Kill candidates (compose service names); a follower only when the run has one.
CHAOS_SERVICES = ("ray-worker", "learner", "discriminator", "redis", "learner-replica")
# The run-folder folder each service checkpoints into (teamhoi.train.checkpoint_index's layout,
# services.run.serve.CHECKPOINT_KIND; this script runs outside the image, without teamhoi).
CHECKPOINT_KIND = {"learner": "policy", "discriminator": "discriminator"}


def say(msg: str) -> None:
    print(f"compose: {msg}", flush=True)


class Compose:
    def __init__(self, argv: list[str], project: str):
        self.base = [*argv, "-p", project, "-f", str(REPO / "docker-compose.yml")]
        self.project = project

    def run(self, *args: str, timeout: float = 900, check: bool = True) -> subprocess.CompletedProcess:
        r = subprocess.run([*self.base, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)
        if check and r.returncode != 0:
            raise RuntimeError(
                f"{' '.join(self.base[:2])} {' '.join(args)} exited {r.returncode}:\n{(r.stdout + r.stderr)[-3000:]}"
            )
        return r

    def containers(self, service: str | None = None, all_: bool = True) -> list[str]:
        """Container ids of the project (of one service), by compose's labels."""
        argv = ["docker", "ps", "-q", "--no-trunc", "--filter", f"label=com.docker.compose.project={self.project}"]
        if all_:
            argv.insert(2, "-a")
        if service:
            argv += ["--filter", f"label=com.docker.compose.service={service}"]
        return subprocess.run(argv, capture_output=True, text=True, check=True).stdout.split()


def inspect(cid: str, fmt: str) -> str:
    return subprocess.run(
        ["docker", "inspect", "--format", fmt, cid], capture_output=True, text=True, check=True
    ).stdout.strip()


def logs(cid: str) -> str:
    r = subprocess.run(["docker", "logs", cid], capture_output=True, text=True)
    return r.stdout + r.stderr


def name_of(cid: str) -> str:
    return inspect(cid, "{{.Name}}").lstrip("/")


def wait_exit(cid: str, timeout_s: float) -> int | None:
    """The container's exit code once it has stopped for good (not restarting), None on timeout."""
    t_end = time.monotonic() + timeout_s
    while True:
        state = inspect(cid, "{{.State.Status}} {{.State.ExitCode}} {{.State.Restarting}}").split()
        if state[0] == "exited" and state[2] == "false":
            return int(state[1])
        if time.monotonic() >= t_end:
            return None
        time.sleep(2.0)


def launcher_exit(cid: str, timeout_s: float) -> int | None:
    """wait_exit for the launcher, which no check kills: a restart means it failed, and its
    next incarnation only refuses the run folder the first one left (restart: on-failure;
    `--resume` of a compose run is refused), so the check ends at once with the first
    incarnation's logs instead of waiting out its timeout."""
    t_end = time.monotonic() + timeout_s
    while True:
        if int(inspect(cid, "{{.RestartCount}}") or 0) > 0:
            raise RuntimeError(f"the launcher failed and was restarted by compose:\n{logs(cid)[-6000:]}")
        code = wait_exit(cid, 0)
        if code is not None or time.monotonic() >= t_end:
            return code
        time.sleep(2.0)


def promql_range(port: int, expr: str, start: float, end: float, step: float = 5.0) -> list:
    q = urllib.parse.urlencode({"query": expr, "start": f"{start:.3f}", "end": f"{end:.3f}", "step": step})
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/v1/query_range?{q}", timeout=60) as resp:
        body = json.load(resp)
    if body.get("status") != "success":
        raise RuntimeError(f"Prometheus: {expr}: {body}")
    return body["data"]["result"]


def has_data(series: list) -> bool:
    return any(any(v not in ("NaN", "+Inf", "-Inf") for _, v in s["values"]) for s in series)


def secret_values(directory: Path) -> list[str]:
    """The values that must never be logged: every token and password file (not the certificates)."""
    out = []
    for f in directory.iterdir():
        if f.suffix in (".crt", ".key", ".acl") or not f.is_file():
            continue
        value = f.read_text().strip()
        if len(value) >= 12:
            out.append(value)
    return out


class KillOrder:
    """Which service the chaos kills next: rounds in which every candidate is picked once, in
    a random order. A plain random pick per kill can miss a service for a whole run (seed 0
    never picked the learner in its first 17 kills), so a 10-minute run would not show that
    service coming back. A candidate with no running container at its turn (still
    restarting) keeps its place in the round and is taken at a later kill."""

    def __init__(self, services: list[str], rng: random.Random):
        self.services, self.rng = list(services), rng
        self.pending: list[str] = []

    def next(self, has_running: Callable[[str], bool]) -> str | None:
        if not self.pending:
            self.pending = self.rng.sample(self.services, len(self.services))
        for i, service in enumerate(self.pending):
            if has_running(service):
                return self.pending.pop(i)
        return None  # every remaining one is down at the moment: try again at the next kill


class Chaos(threading.Thread):
    """Every `every_s` seconds, SIGKILL one running container of the next service in the
    KillOrder (a random container of it): the container's init process, from the host. Its PID namespace goes with it
    (the kernel kills every process of the container at once, as a crash would), the engine
    sees exit 137, and the restart policy applies. Not `docker kill`: the engine takes that
    for an operator's stop and the restart policy ignores the container (Docker 20.10, seen
    here: `restart: on-failure`, `docker kill` -> exited, RestartCount 0)."""

    def __init__(self, compose: Compose, every_s: float, services: list[str], seed: int):
        super().__init__(daemon=True)
        self.compose, self.every_s, self.services = compose, every_s, services
        self.rng = random.Random(seed)
        self.order = KillOrder(services, self.rng)
        self.stop = threading.Event()
        self.kills: list[tuple[float, str]] = []

    def run(self) -> None:
        while not self.stop.wait(self.every_s):
            service = self.order.next(lambda s: bool(self.compose.containers(s, all_=False)))
            if service is None:
                continue
            running = self.compose.containers(service, all_=False)
            if not running:
                self.order.pending.insert(0, service)  # went down since the pick: keep its turn
                continue
            cid = self.rng.choice(running)
            name = name_of(cid)
            pid = int(inspect(cid, "{{.State.Pid}}") or 0)
            if pid <= 0:
                continue
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                continue
            self.kills.append((time.time(), service))
            say(f"chaos: SIGKILL {name} (its init, pid {pid} on the host; kill {len(self.kills)})")


def redone_updates(service_logs: str) -> tuple[int, int]:
    """(updates made twice, resumes): a restarted learner or discriminator resumes from its
    newest checkpoint and says how many updates past it the killed process had published
    (`... (resumed at update U), N updates redone`, services/run/serve.py)."""
    found = [int(n) for n in re.findall(r"\(resumed at update \d+\), (\d+) updates redone", service_logs)]
    return sum(found), len(found)


# A learner-group follower's chunk ingress (services/update/learner_group.py: the line when it
# opens, once per incarnation, and its count when it ends).
INGRESS_OPENED = re.compile(r"chunk ingress on (\S+) \(([^)]*)\)")
INGRESS_REFUSED = re.compile(r": ([^\n]*): no chunk ingress;")
INGRESS_TOOK = re.compile(r"chunk ingress took (\d+) chunks \((\d+) bytes\) from actors directly")
INGRESS_TLS = "TLS, the learner's certificate"


def replica_ingress(replica_logs: str) -> str:
    """What a learner-replica's chunk ingress did (docs/services.md "Sharded ingress"): it must
    have opened with TLS (the learner's certificate) in every incarnation and taken chunks
    from the actors itself, not only rank 0's forwards; RuntimeError (one line) otherwise."""
    refused = INGRESS_REFUSED.findall(replica_logs)
    if refused:
        raise RuntimeError(f"a learner-replica opened no chunk ingress: {refused[-1]}")
    opened = INGRESS_OPENED.findall(replica_logs)
    if not opened:
        raise RuntimeError("a learner-replica never said 'chunk ingress on ...' (did it join its group?)")
    plain = [where for where, how in opened if how != INGRESS_TLS]
    if plain:
        raise RuntimeError(f"a learner-replica served its chunk ingress on {plain[-1]} without the learner's TLS")
    took = [(int(c), int(b)) for c, b in INGRESS_TOOK.findall(replica_logs)]
    chunks, size = sum(c for c, _ in took), sum(b for _, b in took)
    if chunks == 0:
        raise RuntimeError(
            f"a learner-replica's chunk ingress ({opened[-1][0]}) took no chunk from the actors "
            f"({len(took)} of {len(opened)} incarnations reported a count): every chunk went to rank 0"
        )
    return (
        f"chunk ingress on {opened[-1][0]} ({INGRESS_TLS}; {len(opened)} incarnations), "
        f"took {chunks} chunks ({size / 1e6:.1f} MB) from actors directly"
    )


def run(args: argparse.Namespace) -> tuple[int, str | None]:
    compose = Compose(args.compose.split(), args.project)
    env = dict(os.environ)
    cfg = load_compose(REPO / "docker-compose.yml", env)
    iterations = int(env.get("TEAMHOI_ITERATIONS") or 0)
    port = int(env.get("TEAMHOI_PROMETHEUS_PORT", "9090"))
    secrets_dir = Path(env["TEAMHOI_SECRETS"])
    run_dir = Path(env["TEAMHOI_RUNS"]) / "cluster"
    t0 = time.time()
    say(f"{args.compose} up -d --no-build --scale ray-worker={args.workers} (project {args.project})")
    up = compose.run("up", "-d", "--no-build", "--scale", f"ray-worker={args.workers}", timeout=1200, check=False)
    if up.returncode != 0:
        raise RuntimeError(f"compose up exited {up.returncode}:\n{(up.stdout + up.stderr)[-3000:]}")
    say(f"up in {time.time() - t0:.0f} s: {len(compose.containers())} containers")
    launchers = compose.containers("launcher")
    if not launchers:
        raise RuntimeError("no launcher container")
    launcher = launchers[0]
    # A user's view of the running run, from inside the compose network: `teamhoi status`
    # in the launcher's container (its token, the deployment's CA), once two iterations are in.
    metrics = run_dir / "metrics.jsonl"
    t_end = time.monotonic() + 900
    while time.monotonic() < t_end and (not metrics.exists() or metrics.read_text().count("\n") < 2):
        if launcher_exit(launcher, 0) is not None:
            break
        time.sleep(2.0)
    if launcher_exit(launcher, 0) is not None:
        raise RuntimeError(
            f"the launcher exited {wait_exit(launcher, 0)} before its second iteration:\n{logs(launcher)[-3000:]}"
        )
    st = subprocess.run(
        [
            "docker",
            "exec",
            launcher,
            "teamhoi",
            "status",
            "--learner",
            "learner:50051",
            "--discriminator",
            "discriminator:50052",
            "--stats",
            "6",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    print("\n".join(f"status| {line}" for line in (st.stdout + st.stderr).splitlines()), flush=True)
    if st.returncode != 0:
        raise RuntimeError(f"teamhoi status in the launcher's container exited {st.returncode}")
    chaos = None
    if args.chaos:
        services = [s for s in CHAOS_SERVICES if compose.containers(s)]
        chaos = Chaos(compose, args.chaos_every, services, args.seed)
        say(f"chaos: a SIGKILL every {args.chaos_every:.0f} s among {services}")
        chaos.start()
    try:
        rc = launcher_exit(launcher, args.timeout)
    finally:
        if chaos:
            chaos.stop.set()
            chaos.join()
    text = logs(launcher)
    print("\n".join("launcher| " + line for line in text.splitlines()[-10:]), flush=True)
    if rc is None:
        raise RuntimeError(f"the launcher did not end in {args.timeout:.0f} s")
    if rc != 0:
        raise RuntimeError(f"the launcher exited {rc}")
    done = DONE.findall(text)
    if not done:
        raise RuntimeError("the launcher printed no 'done:' line")
    its = int(done[-1][0])
    if iterations and its != iterations:
        raise RuntimeError(f"the launcher ended at {its} iterations, TEAMHOI_ITERATIONS={iterations}")
    for service in ("learner", "discriminator"):
        for cid in compose.containers(service):
            code = wait_exit(cid, 180)
            ckpts = sorted((run_dir / CHECKPOINT_KIND[service]).glob("ckpt_*.pt"))
            say(
                f"{name_of(cid)} exited {code}, restarts {inspect(cid, '{{.RestartCount}}')}; "
                f"final checkpoint {ckpts[-1].name if ckpts else 'MISSING'}"
            )
            if code != 0 or not ckpts:
                raise RuntimeError(f"{service}: exit {code}, checkpoints {len(ckpts)}:\n{logs(cid)[-3000:]}")
    for service in ("learner-replica", "discriminator-replica"):
        for cid in compose.containers(service):
            code = wait_exit(cid, 120)
            say(f"{name_of(cid)} exited {code}, restarts {inspect(cid, '{{.RestartCount}}')}")
            if code != 0:
                raise RuntimeError(f"{name_of(cid)}: exit {code}:\n{logs(cid)[-3000:]}")
    for cid in compose.containers("learner-replica"):
        say(f"{name_of(cid)}: {replica_ingress(logs(cid))}")
    end = time.time()
    # Per Ray worker container (one endpoint each, its actors summed): the agent steps there.
    steps = promql_range(port, "sum by (instance) (teamhoi_actor_agent_steps_total)", t0, end)
    for s in steps:
        say(f"actors at {s['metric'].get('instance')}: agent steps {int(max(float(v) for _, v in s['values']))}")
    queries = dashboard_queries(cfg)
    with_data = 0
    for _dash, panel, expr in queries:
        ok = has_data(promql_range(port, expr, t0, end))
        with_data += ok
        say(f"panel {'ok  ' if ok else 'NONE'} {panel}: {expr}")
    all_ids = compose.containers()
    values = secret_values(secrets_dir)
    leaks = sorted({name_of(c) for c in all_ids for v in values if v in logs(c)})
    say(f"secrets found in the containers' logs: {len(leaks)} {leaks}")
    restarts = {name_of(c): int(inspect(c, "{{.RestartCount}}")) for c in all_ids}
    say("restarts: " + " ".join(f"{n}={k}" for n, k in sorted(restarts.items())))
    mb = int(inspect("teamhoi:latest", "{{.Size}}")) // 1_000_000
    line = (
        f"compose: containers={len(all_ids)} iterations={its} panels with data={with_data}/{len(queries)} image MB={mb}"
    )
    if chaos:
        service_logs = "".join(logs(c) for s in ("learner", "discriminator") for c in compose.containers(s))
        redone, resumes = redone_updates(service_logs)
        say(f"chaos: {resumes} resumes of the learner / discriminator from a checkpoint")
        line += f" kills={len(chaos.kills)} redone updates={redone}"
        hits = sum(1 for _, s in chaos.kills if s in ("learner", "discriminator"))
        say(
            "chaos: kills per service: "
            + " ".join(f"{s}={sum(1 for _, k in chaos.kills if k == s)}" for s in CHAOS_SERVICES)
            + f"; learner/discriminator hits {hits}; run {end - t0:.0f} s"
        )
    if with_data < len(queries):
        say(f"FAILED: {len(queries) - with_data} panel queries returned no series")
    if leaks:
        say("FAILED: a secret reached a log")
    return (0 if with_data == len(queries) and not leaks else 1), line


def save_logs(compose: Compose, directory: Path) -> None:
    """Every container's whole log (each incarnation's, as `docker logs` keeps them) into
    `directory`/<container name>.log ($TEAMHOI_COMPOSE_LOGS; no secret is in any, step 5)."""
    directory.mkdir(parents=True, exist_ok=True)
    for cid in compose.containers():
        (directory / f"{name_of(cid)}.log").write_text(logs(cid))
    say(f"container logs in {directory}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="deploy/compose_check.py")
    p.add_argument("--compose", required=True, help="the compose command, e.g. 'docker-compose --compatibility'")
    p.add_argument("--project", required=True)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--timeout", type=float, default=1800.0)
    p.add_argument("--chaos", action="store_true")
    p.add_argument("--chaos-every", type=float, default=90.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--line-file", help="write the last line here (the shell prints it after its teardown)")
    args = p.parse_args(argv)
    line = None
    try:
        code, line = run(args)
    except KeyboardInterrupt:
        say("interrupted")
        return 130
    except (RuntimeError, subprocess.SubprocessError, OSError) as exc:
        say(f"FAILED: {exc}")
        compose = Compose(args.compose.split(), args.project)
        for cid in compose.containers():
            say(f"--- {name_of(cid)} ({inspect(cid, '{{.State.Status}} {{.State.ExitCode}}')}), last lines")
            print("\n".join(logs(cid).splitlines()[-12:]), flush=True)
        return 1
    finally:
        if os.environ.get("TEAMHOI_COMPOSE_LOGS"):  # kept past the teardown, to read a run afterwards
            save_logs(Compose(args.compose.split(), args.project), Path(os.environ["TEAMHOI_COMPOSE_LOGS"]))
    if line and args.line_file:
        Path(args.line_file).write_text(line + "\n")
    elif line:
        print(line, flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
