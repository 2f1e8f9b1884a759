"""The compose cluster, Prometheus config and Grafana dashboard are consistent with the code.

No Docker engine runs in this workplace, so the compose file is validated rather than run:
its structure, the files it mounts, the commands and environment variables it passes, and
every metric name the dashboard queries against the metrics the services really export.
"""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]


def _compose() -> dict:
    return yaml.safe_load((REPO / "docker-compose.yml").read_text())


def test_compose_has_every_role_and_mounted_files_exist():
    compose = _compose()
    services = compose["services"]
    for role in ("redis", "learner", "discriminator", "ray-head", "ray-worker", "launcher", "prometheus", "grafana"):
        assert role in services, f"docker-compose.yml lacks service {role!r}"
    for name, svc in services.items():
        build = svc.get("build")
        if build:
            assert (REPO / build["context"] / build["dockerfile"]).is_file(), f"{name}: Dockerfile missing"
        for vol in svc.get("volumes", []):
            src = vol.split(":")[0]
            if src.startswith("./"):
                assert (REPO / src).exists(), f"{name}: mounted path {src} does not exist"
            else:
                assert src in compose.get("volumes", {}), f"{name}: named volume {src!r} not declared"
        for dep in (svc.get("depends_on") or {}):
            assert dep in services, f"{name} depends on unknown service {dep!r}"


def test_compose_commands_and_environment_match_the_code():
    from services.common.settings import ServiceSettings

    known_vars = set(ServiceSettings.ENV.values())
    services = _compose()["services"]
    for name, svc in services.items():
        for var in (svc.get("environment") or {}):
            if var.startswith("TEAMHOI_"):
                assert var in known_vars, f"{name}: {var} is not read by ServiceSettings.from_env"
        cmd = svc.get("command") or []
        if cmd[:2] == ["python", "-m"]:
            module = cmd[2]
            assert importlib.util.find_spec(f"{module}.__main__") is not None, f"{name}: no module {module}"
            preset = cmd[cmd.index("--preset") + 1]
            assert re.fullmatch(r"\$\{TEAMHOI_PRESET:-(\w+)\}", preset), preset
    from teamhoi.config import PRESETS

    default_preset = re.search(r":-(\w+)\}", services["learner"]["command"][4]).group(1)
    assert default_preset in PRESETS
    assert "teamhoi train --cluster" in " ".join(services["launcher"]["command"])


def _exported_metric_names() -> set[str]:
    from prometheus_client import CollectorRegistry

    from services.common.metrics import ActorMetrics, ChunkServiceMetrics

    names: set[str] = set()
    for make in (lambda r: ChunkServiceMetrics("learner", r), lambda r: ChunkServiceMetrics("discriminator", r),
                 lambda r: ActorMetrics("actor-0", r)):
        reg = CollectorRegistry()
        make(reg)
        for family in reg.collect():
            names.add(family.name)
            names.update(s.name for s in family.samples)
            # A labelled metric with no children yet has no samples: name its series by type.
            suffixes = {"counter": ("_total",), "histogram": ("_bucket", "_sum", "_count")}.get(family.type, ())
            names.update(family.name + sfx for sfx in suffixes)
    return names


def test_dashboard_is_generated_and_queries_only_exported_metrics():
    sys.path.insert(0, str(REPO / "deploy" / "grafana"))
    try:
        import make_dashboards
    finally:
        sys.path.pop(0)
    committed = json.loads((REPO / "deploy/grafana/dashboards/teamhoi-training.json").read_text())
    assert committed == make_dashboards.build(), "run python deploy/grafana/make_dashboards.py"

    exported = _exported_metric_names()
    used = set()
    for panel in committed["panels"]:
        for target in panel.get("targets", []):
            used.update(re.findall(r"teamhoi_[a-z_]+", target["expr"]))
    assert used, "the dashboard queries nothing"
    missing = sorted(n for n in used if n not in exported)
    assert not missing, f"dashboard queries metrics no service exports: {missing}"


def test_prometheus_scrapes_the_service_ports_of_cluster_mode():
    from services.common.settings import ServiceSettings

    prom = yaml.safe_load((REPO / "deploy/prometheus/prometheus.yml").read_text())
    jobs = {j["job_name"]: j for j in prom["scrape_configs"]}
    assert set(jobs) == {"teamhoi-learner", "teamhoi-discriminator", "teamhoi-actors"}
    env = _compose()["services"]["learner"]["environment"]
    assert jobs["teamhoi-learner"]["static_configs"][0]["targets"] == [f"learner:{env['TEAMHOI_LEARNER_METRICS_PORT']}"]
    assert jobs["teamhoi-discriminator"]["static_configs"][0]["targets"] == [
        f"discriminator:{env['TEAMHOI_DISCRIMINATOR_METRICS_PORT']}"]
    assert "metrics_host" in {f for f in ServiceSettings.__dataclass_fields__}


@pytest.mark.parametrize("path", ["deploy/grafana/provisioning/datasources/prometheus.yml",
                                  "deploy/grafana/provisioning/dashboards/teamhoi.yml"])
def test_grafana_provisioning_parses(path):
    data = yaml.safe_load((REPO / path).read_text())
    assert data["apiVersion"] == 1
