"""docker-compose.yml and the Grafana dashboards as compose and Grafana read them.

Used by deploy/compose_check.py (the panel queries it asks the compose Prometheus) and by the
tests that check the compose file against the code (tests/unit/test_deploy_compose.py):
compose interpolation (${VAR:-default} and the rest of the Compose Specification's forms),
YAML merge keys, the image's ENV, and every PromQL expression of every provisioned dashboard
with its template variables at "All".
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]

_VAR = re.compile(
    r"\$(?:(?P<esc>\$)|\{(?P<name>[A-Za-z_]\w*)(?:(?P<op>:?[-?+])(?P<arg>(?:[^{}]|\{[^{}]*\})*))?\}"
    r"|(?P<bare>[A-Za-z_]\w*))"
)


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
                return src / path[len(dst) :].lstrip("/")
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
                            out.append(
                                (
                                    dash.get("title", dash_file.stem),
                                    panel.get("title", ""),
                                    with_all_values(target["expr"], dash),
                                )
                            )
    return out


def with_all_values(expr: str, dashboard: dict) -> str:
    """`expr` as Grafana sends it with every template variable at "All": `$name` / `${name}`
    replaced by the variable's allValue (the dashboard's default selection)."""
    for var in dashboard.get("templating", {}).get("list", []):
        value = var.get("allValue") or ".*"
        expr = expr.replace("${" + var["name"] + "}", value).replace("$" + var["name"], value)
    return expr
