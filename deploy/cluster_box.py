"""The engine of deploy/cluster-in-a-box.sh: docker-compose.yml run as separate hosts, no Docker.

One Linux network namespace per compose service (two for the scaled `ray-worker`), joined
by veth pairs to a bridge on a private subnet that exists only inside this run: the host has
no address on the bridge and the bridge has no uplink, so nothing leaves the machine. Each
namespace runs the command line of its compose service, read from docker-compose.yml with
${VAR:-default} expanded as compose expands it, in the environment compose would give the
container (the image's ENV from deploy/Dockerfile, then the service's `environment:`), with
the compose host names in its own /etc/hosts (`ip netns exec` bind-mounts
/etc/netns/<ns>/hosts over /etc/hosts). What a container has and a namespace lacks is
emulated, and only that:

- volumes: a container path of a volume (/runs, /etc/prometheus/prometheus.yml,
  /prometheus) is replaced by a host path in the command line and in the one mounted
  config file (deploy/prometheus/prometheus.yml, where only the run path changes);
- secrets: /run/secrets/<name> of each secret a service lists is replaced by the host file
  compose would mount there (drawn per run by deploy/make-certs.sh into the box's work dir,
  $TEAMHOI_SECRETS); a service that does not list a secret gets no path to it;
- a private /tmp (the host's folder h/<name>/tmp bind-mounted over /tmp in the mount
  namespace `ip netns exec` creates) and, for `shm_size`, a private /dev/shm of that size:
  a Ray worker node puts its session under the head's temp dir path (/tmp/ray), which is
  its own in a container and would be the head's on a shared filesystem;
- the image's programs: python/ray/teamhoi come from the repo's .venv (PATH), redis-server
  and prometheus from the Debian packages (scripts/setup.sh);
- depends_on: services start in dependency order, `service_healthy` waits for the
  service's own healthcheck command run in its namespace;
- `restart: on-failure`: a process that exits non-zero is started again (at most
  MAX_RESTARTS times), except the launcher, whose exit status is the run's verdict, and a
  host killed on purpose (--kill-worker).

Then it waits for the launcher to exit, for the learner and discriminator to exit after
their final checkpoint, and asks the namespace's Prometheus (the Debian package) for every
PromQL expression of every panel of every provisioned Grafana dashboard (its template
variables at "All") over the run's time
range (as Grafana's panels do), and prints the per-node figures and the last line
`cluster: nodes=N actors=A iterations=I panels with data=P/Q`.

Subcommands (the .sh calls them): `run [--kill-worker]`, `cleanup PREFIX`, `promql`
(runs inside the Prometheus namespace).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
SUBNET = "10.213.0"  # /24 on the box's own bridge; the host has no address on it
# (namespace name, compose service): the topology of the box, ray-worker scaled to 2.
# Start order follows depends_on (checked by Box.start_all); Prometheus depends on nothing.
HOSTS = [("redis", "redis"), ("prometheus", "prometheus"), ("ray-head", "ray-head"), ("ray-worker-1", "ray-worker"),
         ("ray-worker-2", "ray-worker"), ("learner", "learner"), ("discriminator", "discriminator"),
         ("launcher", "launcher")]
# Services scaled by their compose `deploy.replicas` (the learner groups' followers, 0 by
# default: TEAMHOI_LEARNER_FOLLOWERS / TEAMHOI_DISCRIMINATOR_FOLLOWERS), one host each,
# started after their leader and before the launcher (which waits for the leader's health).
SCALED = ("learner-replica", "discriminator-replica")


def topology(compose: dict) -> list[tuple[str, str]]:
    """HOSTS plus one `<service>-<i>` host per replica of each SCALED service."""
    extra = []
    for service in SCALED:
        svc = compose["services"].get(service)
        if svc is None:
            continue
        count = int((svc.get("deploy") or {}).get("replicas", 1))
        extra += [(f"{service}-{i}", service) for i in range(1, count + 1)]
    at = [name for name, _ in HOSTS].index("launcher")
    return HOSTS[:at] + extra + HOSTS[at:]


# Programs the compose images provide, taken from this machine (image -> entrypoint prefix).
MAX_RESTARTS = 3
IMAGE_PROGRAMS = {"redis-server": shutil.which("redis-server") or "redis-server",
                  "/bin/prometheus": shutil.which("prometheus") or "/usr/bin/prometheus"}


# ----------------------------------------------------------------------------- compose
_VAR = re.compile(r"\$(?:(?P<esc>\$)|\{(?P<name>[A-Za-z_]\w*)(?:(?P<op>:?[-?+])(?P<arg>(?:[^{}]|\{[^{}]*\})*))?\}"
                  r"|(?P<bare>[A-Za-z_]\w*))")


def interpolate(text: str, env: dict[str, str]) -> str:
    """Compose interpolation: $VAR, ${VAR}, ${VAR:-default}, ${VAR-default}, ${VAR:?err},
    ${VAR?err}, ${VAR:+alt}, ${VAR+alt}, $$ = a literal $ (the Compose Specification)."""

    def one(m: re.Match) -> str:
        if m.group("esc"):
            return "$"
        name = m.group("name") or m.group("bare")
        op, arg = m.group("op"), m.group("arg") or ""
        value = env.get(name)
        if op is None:
            return value or ""
        unset_or_empty = value is None or (op.startswith(":") and value == "")
        kind = op[-1]
        if kind == "-":
            return interpolate(arg, env) if unset_or_empty else value
        if kind == "+":
            return "" if unset_or_empty else interpolate(arg, env)
        if unset_or_empty:  # "?"
            raise ValueError(f"docker-compose.yml: ${name} must be set: {arg}")
        return value

    return _VAR.sub(one, text)


def _interpolate_tree(node, env):
    if isinstance(node, str):
        return interpolate(node, env)
    if isinstance(node, list):
        return [_interpolate_tree(x, env) for x in node]
    if isinstance(node, dict):
        return {k: _interpolate_tree(v, env) for k, v in node.items()}
    return node


def load_compose(path: Path, env: dict[str, str]) -> dict:
    """docker-compose.yml as compose reads it: YAML merge keys (<<) resolved, every string
    interpolated from `env`."""
    return _interpolate_tree(yaml.safe_load(path.read_text()), env)


def as_argv(value) -> list[str]:
    """A compose command/entrypoint/healthcheck test: list form as is, string form shell-split."""
    if value is None:
        return []
    return list(value) if isinstance(value, list) else shlex.split(value)


def image_env(dockerfile: Path) -> dict[str, str]:
    """The ENV of the final stage of a Dockerfile (`ENV K=V [K=V ...]`, continuation lines)."""
    text = re.sub(r"\\\n", " ", dockerfile.read_text())
    final = text.split("\nFROM ")[-1]
    env: dict[str, str] = {}
    for line in final.splitlines():
        if line.strip().startswith("ENV "):
            for item in shlex.split(line.strip()[4:]):
                if "=" in item:
                    k, v = item.split("=", 1)
                    env[k] = v
    return env


def environment(svc: dict) -> dict[str, str]:
    env = svc.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {k: "" if v is None else str(v) for k, v in env.items()}


def dashboard_queries(compose: dict) -> list[tuple[str, str, str]]:
    """(dashboard title, panel title, PromQL) of every panel target of every dashboard the
    Grafana service provisions (its provisioning folder -> providers' paths -> *.json)."""
    mounts = {}
    for vol in compose["services"]["grafana"].get("volumes", []):
        src, dst = vol.split(":")[:2]
        mounts[dst] = (REPO / src).resolve()

    def host(path: str) -> Path:
        for dst, src in sorted(mounts.items(), key=lambda kv: -len(kv[0])):
            if path == dst or path.startswith(dst + "/"):
                return src / path[len(dst):].lstrip("/")
        raise ValueError(f"grafana path {path} is not in a mounted volume")

    out = []
    for provider_file in sorted(host("/etc/grafana/provisioning/dashboards").glob("*.y*ml")):
        for provider in yaml.safe_load(provider_file.read_text()).get("providers", []):
            for dash_file in sorted(host(provider["options"]["path"]).glob("*.json")):
                dash = json.loads(dash_file.read_text())
                stack = list(dash.get("panels", []))
                while stack:
                    panel = stack.pop(0)
                    stack += panel.get("panels", [])
                    for target in panel.get("targets", []):
                        if target.get("expr"):
                            out.append((dash.get("title", dash_file.stem), panel.get("title", ""),
                                        with_all_values(target["expr"], dash)))
    return out


def with_all_values(expr: str, dashboard: dict) -> str:
    """`expr` as Grafana sends it with every template variable at "All": `$name` / `${name}`
    replaced by the variable's allValue (the dashboard's default selection)."""
    for var in dashboard.get("templating", {}).get("list", []):
        value = var.get("allValue") or ".*"
        expr = expr.replace("${" + var["name"] + "}", value).replace("$" + var["name"], value)
    return expr


# ----------------------------------------------------------------------------- the box
def sh(*argv: str, check: bool = True, ns: str | None = None) -> subprocess.CompletedProcess:
    cmd = (["ip", "netns", "exec", ns] if ns else []) + list(argv)
    return subprocess.run(cmd, check=check, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@dataclass
class Host:
    name: str
    service: str
    ns: str
    ip: str
    veth: str
    dir: Path
    procs: list = field(default_factory=list)
    killed: bool = False  # by kill_host: not restarted


class Box:
    def __init__(self, prefix: str, workdir: Path, env: dict[str, str], log=print):
        self.prefix, self.workdir, self.log, self.env = prefix, workdir, log, env
        self.compose = load_compose(REPO / "docker-compose.yml", env)
        self.bridge = f"{prefix}br"
        self.topology = topology(self.compose)
        self.hosts = {name: Host(name, svc, f"{prefix}-{name}", f"{SUBNET}.{10 + i}", f"{prefix}h{i}",
                                 workdir / "h" / name) for i, (name, svc) in enumerate(self.topology)}
        self.runs = workdir / "runs"  # the compose `runs` volume
        self.t0 = time.time()

    # -- network --------------------------------------------------------------------------
    def up_network(self) -> None:
        sh("ip", "link", "add", self.bridge, "type", "bridge")
        sh("ip", "link", "set", self.bridge, "up")
        names: dict[str, str] = {}
        for h in self.hosts.values():
            names.setdefault(h.service, h.ip)  # a scaled service's name -> its first replica
            names[h.name] = h.ip
        hosts_text = "127.0.0.1 localhost\n" + "".join(f"{ip} {name}\n" for name, ip in names.items())
        for h in self.hosts.values():
            sh("ip", "netns", "add", h.ns)
            etc = Path("/etc/netns") / h.ns
            etc.mkdir(parents=True, exist_ok=True)
            (etc / "hosts").write_text(hosts_text + f"{h.ip} {h.name}-{self.prefix}\n")
            (etc / "hostname").write_text(h.name + "\n")
            # Docker points a container's resolver at its embedded DNS (127.0.0.11); here no
            # server answers there, so a lookup fails at once and /etc/hosts decides. Without
            # it gRPC's c-ares resolver (Ray's raylet) waits on the host's unreachable DNS.
            (etc / "resolv.conf").write_text("nameserver 127.0.0.11\noptions timeout:1 attempts:1\n")
            sh("ip", "link", "add", h.veth, "type", "veth", "peer", "name", "eth0", "netns", h.ns)
            sh("ip", "link", "set", h.veth, "master", self.bridge, "up")
            sh("ip", "link", "set", "lo", "up", ns=h.ns)
            sh("ip", "addr", "add", f"{h.ip}/24", "dev", "eth0", ns=h.ns)
            sh("ip", "link", "set", "eth0", "up", ns=h.ns)
            # On-link default route, as a container has one: Ray finds its node IP by the
            # route to a public address (no packet is sent; none could leave the bridge).
            sh("ip", "route", "add", "default", "dev", "eth0", ns=h.ns)
            (h.dir / "tmp").mkdir(parents=True, exist_ok=True)
        self.runs.mkdir(parents=True, exist_ok=True)

    # -- processes -------------------------------------------------------------------------
    def _mounts(self, h: Host) -> dict[str, str]:
        """container path -> host path of the service's volumes (+ the image's /prometheus)."""
        out = {}
        for vol in self.compose["services"][h.service].get("volumes", []):
            src, dst = vol.split(":")[:2]
            if dst == "/runs":
                out[dst] = str(self.runs)
            elif dst == "/etc/prometheus/prometheus.yml":
                # the same file with only the run path substituted
                text = (REPO / src).read_text().replace("/runs/", f"{self.runs}/")
                copy = h.dir / "prometheus.yml"
                copy.write_text(text)
                out[dst] = str(copy)
            else:
                raise ValueError(f"{h.service}: no box mapping for volume {vol}")
        for name in self.compose["services"][h.service].get("secrets", []):
            out[f"/run/secrets/{name}"] = str((REPO / self.compose["secrets"][name]["file"]).resolve())
        if h.service == "prometheus":
            out["/prometheus"] = str(h.dir / "data")
        return out

    def _substitute(self, arg: str, mounts: dict[str, str]) -> str:
        for dst, src in sorted(mounts.items(), key=lambda kv: -len(kv[0])):
            arg = re.sub(rf"(?<![\w./-]){re.escape(dst)}(?=/|\b|$)", src, arg)
        return arg

    def argv_env(self, h: Host, argv: list[str]) -> tuple[list[str], dict[str, str]]:
        svc = self.compose["services"][h.service]
        mounts = self._mounts(h)
        argv = [self._substitute(a, mounts) for a in argv]
        if argv and argv[0] in IMAGE_PROGRAMS:
            argv[0] = IMAGE_PROGRAMS[argv[0]]
        env = {"HOME": "/tmp", "LANG": "C.UTF-8"}
        if "build" in svc:
            env.update(image_env(REPO / svc["build"]["context"] / svc["build"]["dockerfile"]))
        env["PATH"] = f"{REPO / '.venv' / 'bin'}:/usr/local/bin:/usr/bin:/bin:/usr/sbin:/sbin"  # the image's programs
        env["PYTHONPATH"] = str(REPO)  # the image's code is this checkout's (a worktree's venv may point elsewhere)
        env.update({k: self._substitute(v, mounts) for k, v in environment(svc).items()})
        return argv, env

    def start(self, h: Host) -> subprocess.Popen:
        svc = self.compose["services"][h.service]
        argv, env = self.argv_env(h, as_argv(svc.get("entrypoint")) + as_argv(svc.get("command")))
        logf = open(h.dir / "log.txt", "ab")
        shown = shlex.join(as_argv(svc.get('entrypoint')) + as_argv(svc.get('command')))
        self.log(f"box: {h.name:<13} {h.ip:<12} $ {shown}")
        private = f'mount --bind "$0" /tmp'
        shm = svc.get("shm_size")
        if shm:
            private += f" && mount -t tmpfs -o size={str(shm).rstrip('bB')} tmpfs /dev/shm"
        p = subprocess.Popen(["ip", "netns", "exec", h.ns, "sh", "-c", private + ' && shift && exec "$@"',
                              str(h.dir / "tmp"), "--", *argv], cwd=REPO, env=env, stdout=logf,
                             stderr=subprocess.STDOUT, start_new_session=True)
        h.procs.append(p)
        return p

    def supervise(self) -> None:
        """Emulate `restart: on-failure` (see the module docstring)."""
        for h in self.hosts.values():
            if not h.procs or h.killed or h.service == "launcher":
                continue
            code = h.procs[-1].poll()
            if code is None or code == 0 or self.compose["services"][h.service].get("restart") != "on-failure":
                continue
            if len(h.procs) > MAX_RESTARTS:
                raise RuntimeError(f"{h.name} exited with {code} after {MAX_RESTARTS} restarts:\n{self.tail(h)}")
            self.log(f"box: {h.name} exited with {code}; restarting it (restart: on-failure)\n{self.tail(h, 6)}")
            self.start(h)

    def wait_healthy(self, h: Host, deadline_s: float = 300.0) -> None:
        hc = self.compose["services"][h.service].get("healthcheck")
        if not hc:
            raise ValueError(f"docker-compose.yml: {h.service} is waited for as service_healthy but has no healthcheck")
        test = as_argv(hc["test"])
        if test[0] == "CMD-SHELL":
            test = ["sh", "-c", " ".join(test[1:])]
        elif test[0] == "CMD":
            test = test[1:]
        argv, env = self.argv_env(h, test)
        interval = _seconds(hc.get("interval", "5s"))
        t_end = time.monotonic() + deadline_s
        while True:
            try:
                r = subprocess.run(["ip", "netns", "exec", h.ns, *argv], cwd=REPO, env=env, stdout=subprocess.PIPE,
                                   stderr=subprocess.STDOUT, text=True, timeout=_seconds(hc.get("timeout", "30s")) + 30)
            except subprocess.TimeoutExpired as exc:
                r = subprocess.CompletedProcess(exc.cmd, 124, stdout=f"timed out after {exc.timeout:.0f} s")
            if r.returncode == 0:
                self.log(f"box: {h.name} healthy ({shlex.join(test)})")
                return
            self.supervise()
            if h.procs[-1].poll() is not None:
                raise RuntimeError(f"{h.name} exited with {h.procs[-1].returncode} before it was healthy; "
                                   f"log:\n{self.tail(h)}")
            if time.monotonic() > t_end:
                raise RuntimeError(f"{h.name} not healthy after {deadline_s:.0f} s: {r.stdout[-500:]}\n{self.tail(h)}")
            time.sleep(min(interval, 2.0))

    def tail(self, h: Host, n: int = 40) -> str:
        try:
            lines = (h.dir / "log.txt").read_text(errors="replace").splitlines()
        except FileNotFoundError:
            return ""
        return "\n".join(f"  {h.name}| {line}" for line in lines[-n:])

    def start_all(self) -> None:
        """Start in depends_on order; service_healthy waits for the dependency's healthcheck."""
        started: set[str] = set()
        healthy: set[str] = set()
        for name, service in self.topology:
            deps = self.compose["services"][service].get("depends_on") or {}
            if isinstance(deps, list):
                deps = {d: {"condition": "service_started"} for d in deps}
            for dep, cond in deps.items():
                reps = [h for h in self.hosts.values() if h.service == dep]
                if not reps or any(r.name not in started for r in reps):
                    raise RuntimeError(f"box order: {service} depends on {dep}, not started before it")
                if cond.get("condition") == "service_healthy":
                    for r in reps:
                        if r.name not in healthy:
                            self.wait_healthy(r)
                            healthy.add(r.name)
            self.start(self.hosts[name])
            started.add(name)

    def kill_host(self, name: str) -> int:
        """SIGKILL every process of one namespace (the host going down)."""
        h = self.hosts[name]
        h.killed = True
        pids = [int(p) for p in sh("ip", "netns", "pids", h.ns, check=False).stdout.split()]
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        return len(pids)

    def promql_range(self, exprs: list[str], start: float, end: float, step: float = 5.0) -> list[list]:
        h = self.hosts["prometheus"]
        port = re.search(r"--web.listen-address=.*:(\d+)", " ".join(self.compose["services"]["prometheus"]["command"]))
        url = f"http://127.0.0.1:{port.group(1) if port else 9090}"
        payload = json.dumps({"url": url, "exprs": exprs, "start": start, "end": end, "step": step})
        r = subprocess.run(["ip", "netns", "exec", h.ns, sys.executable, __file__, "promql"], input=payload,
                           capture_output=True, text=True, timeout=300)
        if r.returncode != 0:
            raise RuntimeError(f"promql in {h.ns}: {r.stderr[-2000:]}")
        return json.loads(r.stdout)

    def cleanup(self) -> None:
        cleanup(self.prefix)


def _seconds(text) -> float:
    m = re.fullmatch(r"(\d+(?:\.\d+)?)(ms|s|m)?", str(text))
    if not m:
        raise ValueError(f"docker-compose.yml: duration {text!r}")
    return float(m.group(1)) * {"ms": 1e-3, "s": 1.0, "m": 60.0, None: 1.0}[m.group(2)]


def cleanup(prefix: str) -> list[str]:
    """Every process, namespace, veth and bridge of the box `prefix`; safe to call twice."""
    done = []
    namespaces = [line.split()[0] for line in sh("ip", "netns", "list", check=False).stdout.splitlines()
                  if line.startswith(prefix + "-")]

    def pids() -> list[int]:
        return [int(p) for ns in namespaces for p in sh("ip", "netns", "pids", ns, check=False).stdout.split()]

    for sig in (signal.SIGTERM, signal.SIGKILL):  # every host at once: TERM, 5 s, then KILL
        left = pids()
        for pid in left:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        t_end = time.monotonic() + 5
        while left and time.monotonic() < t_end:
            time.sleep(0.2)
            left = pids()
    for ns in namespaces:
        sh("ip", "netns", "del", ns, check=False)
        shutil.rmtree(Path("/etc/netns") / ns, ignore_errors=True)
        done.append(ns)
    links = sh("ip", "-o", "link", "show", check=False).stdout
    for name in re.findall(rf"^\d+: ({re.escape(prefix)}(?:h\d+|br))[@:]", links, flags=re.M):
        sh("ip", "link", "del", name, check=False)
        done.append(name)
    return done


# ----------------------------------------------------------------------------- the run
def _promql_main() -> int:
    """Inside the Prometheus namespace: range queries, JSON in on stdin, JSON out."""
    job = json.loads(sys.stdin.read())
    out = []
    for expr in job["exprs"]:
        q = urllib.parse.urlencode({"query": expr, "start": job["start"], "end": job["end"], "step": job["step"]})
        try:
            with urllib.request.urlopen(f"{job['url']}/api/v1/query_range?{q}", timeout=60) as resp:
                body = json.loads(resp.read())
        except urllib.error.HTTPError as exc:  # a bad query: Prometheus says why in the body
            raise RuntimeError(f"{expr}: HTTP {exc.code}: {exc.read().decode(errors='replace')[:500]}") from None
        if body.get("status") != "success":
            raise RuntimeError(f"{expr}: {body}")
        out.append(body["data"]["result"])
    print(json.dumps(out))
    return 0


def _wait_file_lines(box: Box, path: Path, n: int, procs: list, timeout_s: float) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        box.supervise()
        if path.exists() and path.read_text().count("\n") >= n:
            return
        if any(p.poll() is not None for p in procs):
            raise RuntimeError(f"the launcher exited before {n} iterations were logged")
        time.sleep(0.5)
    raise TimeoutError(f"{path}: fewer than {n} lines after {timeout_s:.0f} s")


def _wait_launcher(box: Box, timeout_s: float, victim: str | None) -> int:
    """The launcher's exit code; fails early when a service that must outlive it exits."""
    launcher = box.hosts["launcher"].procs[0]
    t_end = time.monotonic() + timeout_s
    while True:
        try:
            return launcher.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            pass
        box.supervise()  # restarts what compose would restart, fails past MAX_RESTARTS
        for h in box.hosts.values():
            if h.name in ("launcher", victim) or not h.procs:
                continue
            code = h.procs[-1].poll()
            if code == 0 and h.service not in ("learner", "discriminator"):
                raise RuntimeError(f"{h.name} exited during the run:\n{box.tail(h)}")
        if time.monotonic() > t_end:
            raise TimeoutError(f"the launcher still runs after {timeout_s:.0f} s")


def draw_secrets(directory: Path) -> list[str]:
    """The secrets and certificates of the deployment, as a user makes them before `docker
    compose up` (deploy/make-certs.sh); returns the secret values (never to be printed)."""
    r = subprocess.run(["bash", str(REPO / "deploy" / "make-certs.sh"), str(directory)], cwd=REPO,
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"deploy/make-certs.sh failed: {r.stdout[-2000:]}")
    return [p.read_text().strip() for p in sorted(directory.iterdir())
            if p.is_file() and not p.name.endswith((".crt", ".acl"))]


def secrets_in_logs(box: "Box", values: list[str], console: str) -> list[str]:
    """Where a secret's value appears: a host's log or the box's own output."""
    found = []
    for h in box.hosts.values():
        text = (h.dir / "log.txt").read_text(errors="replace") if (h.dir / "log.txt").exists() else ""
        found += [h.name for v in values if v in text]
    return found + ["console" for v in values if v in console]


def run(args: argparse.Namespace) -> tuple[int, str]:
    env = dict(os.environ)
    env["TEAMHOI_SECRETS"] = str(Path(args.workdir) / "secrets")
    secret_values = draw_secrets(Path(env["TEAMHOI_SECRETS"]))
    box = Box(args.prefix, Path(args.workdir), env)
    iterations = int(box.compose["services"]["learner"]["environment"]["TEAMHOI_ITERATIONS"] or 0)
    print(f"box: {len(box.topology)} hosts on {SUBNET}.0/24 (bridge {box.bridge}), work dir {box.workdir}", flush=True)
    box.up_network()
    box.start_all()
    launcher = box.hosts["launcher"]
    run_dir = box.runs / "cluster"
    killed = None
    _wait_file_lines(box, run_dir / "metrics.jsonl", args.kill_after, launcher.procs, timeout_s=900)
    # A user's view of the running run, from the launcher's host: `teamhoi status`.
    argv, env = box.argv_env(launcher, ["teamhoi", "status", "--learner", "learner:50051",
                                        "--discriminator", "discriminator:50052", "--stats", "6"])
    st = subprocess.run(["ip", "netns", "exec", launcher.ns, *argv], cwd=REPO, env=env, capture_output=True,
                        text=True, timeout=120)
    print("\n".join(f"box: status| {line}" for line in st.stdout.splitlines()), flush=True)
    if st.returncode != 0:
        raise RuntimeError(f"teamhoi status exited {st.returncode}: {st.stdout}{st.stderr}")
    if args.kill_worker:
        # ... and until Prometheus has scraped the victim's actor: its samples must show.
        victim_ip = box.hosts["ray-worker-1"].ip
        t_end = time.monotonic() + 120
        while not box.promql_range([f'teamhoi_actor_agent_steps_total{{instance=~"{victim_ip}:.*"}} > 0'],
                                   box.t0, time.time())[0]:
            if time.monotonic() > t_end:
                raise RuntimeError(f"Prometheus has no actor samples from ray-worker-1 ({victim_ip}) to kill")
            box.supervise()
            time.sleep(2.0)
        n = box.kill_host("ray-worker-1")
        killed = box.hosts["ray-worker-1"].ip
        done_its = (run_dir / "metrics.jsonl").read_text().count("\n")
        print(f"box: --kill-worker: killed {n} processes of ray-worker-1 ({killed}) after iteration {done_its} "
              f"(once Prometheus had scraped its actor)", flush=True)
    rc = _wait_launcher(box, args.timeout, "ray-worker-1" if args.kill_worker else None)
    print(box.tail(launcher, 12), flush=True)
    if rc != 0:
        raise RuntimeError(f"launcher exited with {rc}")
    done = re.findall(r"done: iterations=(\d+) samples=(\d+) policy_version=(\d+) discriminator_version=(\d+)",
                      (launcher.dir / "log.txt").read_text())
    if not done:
        raise RuntimeError("the launcher printed no 'done:' line")
    its, samples = int(done[-1][0]), int(done[-1][1])
    if iterations and its != iterations:
        raise RuntimeError(f"the launcher ended at {its} iterations, TEAMHOI_ITERATIONS={iterations}")
    for name in ("learner", "discriminator"):
        h = box.hosts[name]
        try:
            code = h.procs[-1].wait(timeout=120)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"{name} still running 120 s after the launcher's end:\n{box.tail(h)}") from None
        ckpts = sorted((run_dir / name).glob("ckpt_*.pt"))
        print(f"box: {name} exited {code}; final checkpoint {ckpts[-1].name if ckpts else 'MISSING'}", flush=True)
        if code != 0 or not ckpts:
            raise RuntimeError(f"{name}: exit {code}, checkpoints {ckpts}:\n{box.tail(h)}")
    for h in box.hosts.values():  # learner group followers: stopped by their leader as it exits
        if h.service in SCALED:
            try:
                code = h.procs[-1].wait(timeout=60)
            except subprocess.TimeoutExpired:
                raise RuntimeError(f"{h.name} still running 60 s after its leader's end:\n{box.tail(h)}") from None
            joined = re.findall(r"follower rank (\d+) of (\d+) joined (\S+) from (\S+)", (h.dir / "log.txt").read_text())
            print(f"box: {h.name} exited {code}; joined as {joined[-1] if joined else 'NEVER'}", flush=True)
            if code != 0 or not joined:
                raise RuntimeError(f"{h.name}: exit {code}:\n{box.tail(h)}")
    time.sleep(1.0)
    end = time.time()
    # Actors: where each ran (the node part of its scrape target), samples per node.
    series = box.promql_range(["teamhoi_actor_agent_steps_total"], box.t0, end)[0]
    per_node: dict[str, float] = {}
    placements: dict[str, list[str]] = {}
    for s in series:
        node = s["metric"]["instance"].rsplit(":", 1)[0]
        steps = max(float(v) for _, v in s["values"])
        per_node[node] = per_node.get(node, 0.0) + steps
        placements.setdefault(s["metric"]["actor"], []).append(node)
    ip_name = {h.ip: h.name for h in box.hosts.values()}
    for node, steps in sorted(per_node.items()):
        print(f"box: node {ip_name.get(node, node)} ({node}): agent steps {int(steps)}", flush=True)
    for actor, nodes in sorted(placements.items()):
        moved = " -> ".join(ip_name.get(n, n) for n in dict.fromkeys(nodes))
        print(f"box: {actor} ran on {moved}", flush=True)
    restarts = len(re.findall(r"crashed \(\w+\); Ray restarts it", (launcher.dir / "log.txt").read_text()))
    print(f"box: launcher: iterations={its} samples={samples} actor restarts={restarts}", flush=True)
    if killed is not None:
        survivors = {a for a, nodes in placements.items() if killed in nodes and nodes[-1] != killed}
        if not survivors:
            raise RuntimeError(f"--kill-worker: no actor of {killed} was restarted on another node: {placements}")
        print(f"box: --kill-worker: {len(survivors)} actor(s) restarted on the other worker: {sorted(survivors)}")
    # Every panel query of every provisioned dashboard over the run.
    queries = dashboard_queries(box.compose)
    results = box.promql_range([q[2] for q in queries], box.t0, end)
    with_data = 0
    for (_dash, panel, expr), res in zip(queries, results):
        ok = any(any(v not in ("NaN", "+Inf", "-Inf") for _, v in s["values"]) for s in res)
        with_data += ok
        print(f"box: panel {'ok  ' if ok else 'NONE'} {panel}: {expr}", flush=True)
    nodes = sum(1 for steps in per_node.values() if steps > 0)
    leaks = secrets_in_logs(box, secret_values, st.stdout + st.stderr)
    print(f"box: secrets found in the hosts' logs and the console: {len(leaks)} {sorted(set(leaks))}", flush=True)
    if leaks:
        print("box: FAILED: a secret reached a log", flush=True)
    if nodes < 2:
        print(f"box: FAILED: actors ran on {nodes} node(s); the cluster has two workers", flush=True)
    if with_data < len(queries):
        print(f"box: FAILED: {len(queries) - with_data} panel queries returned no series", flush=True)
    line = f"cluster: nodes={nodes} actors={len(placements)} iterations={its} panels with data={with_data}/{len(queries)}"
    return (0 if with_data == len(queries) and nodes >= 2 and not leaks else 1), line


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="deploy/cluster_box.py")
    sub = parser.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--prefix", required=True)
    r.add_argument("--workdir", required=True)
    r.add_argument("--kill-worker", action="store_true")
    r.add_argument("--kill-after", type=int, default=2, help="kill ray-worker-1 after this many iterations")
    r.add_argument("--timeout", type=float, default=1200.0)
    c = sub.add_parser("cleanup")
    c.add_argument("prefix")
    sub.add_parser("promql")
    args = parser.parse_args(argv)
    if args.cmd == "promql":
        return _promql_main()
    if args.cmd == "cleanup":
        removed = cleanup(args.prefix)
        print(f"box: cleanup removed {len(removed)} namespaces/links of {args.prefix}", flush=True)
        return 0

    def _interrupt(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, _interrupt)
    box_prefix = args.prefix
    line = None
    try:
        code, line = run(args)
        return code
    except KeyboardInterrupt:
        print("box: interrupted", flush=True)
        return 130
    except Exception as exc:
        print(f"box: FAILED: {exc}", flush=True)
        for name in sorted(p.name for p in (Path(args.workdir) / "h").glob("*")):
            log = Path(args.workdir) / "h" / name / "log.txt"
            if log.exists():
                print(f"--- {name} (last lines)\n" + "\n".join(log.read_text(errors="replace").splitlines()[-15:]))
        return 1
    finally:
        removed = cleanup(box_prefix)
        print(f"box: cleanup removed {len(removed)} namespaces/links", flush=True)
        if line is not None:  # the last line, after the cleanup's
            print(line, flush=True)


if __name__ == "__main__":
    sys.exit(main())
