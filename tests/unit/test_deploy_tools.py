"""The deployment files checked by the real tools: the Compose Specification's JSON schema
(vendored by check-jsonschema), hadolint for the Dockerfile, promtool for the Prometheus
config; and the lock file is the set-up venv, pin for pin."""

from __future__ import annotations

import importlib.metadata
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
# The secrets the compose file requires (${VAR:?...}); a user exports them before `docker compose up`.
COMPOSE_SECRETS = {
    name: "test-secret"
    for name in ("TEAMHOI_AUTH_TOKEN", "TEAMHOI_REDIS_PASSWORD", "TEAMHOI_RAY_AUTH_TOKEN", "GRAFANA_ADMIN_PASSWORD")
}
BIN = Path(sys.executable).parent


def _tool(name: str) -> str:
    path = shutil.which(name, path=f"{BIN}:/usr/bin:/bin")
    if path is None:
        pytest.fail(f"{name} is not installed: bash scripts/setup.sh installs it")
    return path


def test_compose_files_match_the_compose_specification_schema():
    r = subprocess.run(
        [
            _tool("check-jsonschema"),
            "--builtin-schema",
            "vendor.compose-spec",
            "docker-compose.yml",
            "docker-compose.gpu.yml",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_compose_schema_check_can_fail(tmp_path):
    bad = tmp_path / "compose.yml"
    bad.write_text("services:\n  learner:\n    imagez: teamhoi\n    depends_on: 3\n")
    r = subprocess.run(
        [_tool("check-jsonschema"), "--builtin-schema", "vendor.compose-spec", str(bad)], capture_output=True, text=True
    )
    assert r.returncode != 0


def test_dockerfile_passes_hadolint():
    r = subprocess.run([_tool("hadolint"), "deploy/Dockerfile"], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_prometheus_config_passes_promtool():
    r = subprocess.run(
        [_tool("promtool"), "check", "config", "deploy/prometheus/prometheus.yml"],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0 and "SUCCESS" in r.stdout + r.stderr, r.stdout + r.stderr


def _stages(text: str) -> list[list[str]]:
    """Dockerfile instructions (continuations joined) per stage."""
    lines = re.sub(r"\\\n", " ", text).splitlines()
    stages: list[list[str]] = []
    for line in lines:
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.upper().startswith("FROM "):
            stages.append([])
        if stages:  # an ARG before the first FROM (the base image's name) belongs to no stage
            stages[-1].append(line)
    return stages


def test_dockerfile_layers_dependencies_before_code_and_final_image_is_lean():
    """The dependency layer (build stage) sees only the lock and the wheelhouse; the final
    stage copies the venv before any code, so a code change never reinstalls a dependency;
    no compiler and no wheelhouse in the final image; pip offline when PIP_NO_INDEX=1."""
    build, final = _stages((REPO / "deploy/Dockerfile").read_text())
    lock_install = next(i for i, ins in enumerate(build) if "pip install" in ins and "requirements.lock" in ins)
    copies = [ins for ins in build[:lock_install] if ins.startswith(("COPY", "ADD"))]
    assert copies == ["COPY deploy/requirements.lock deploy/requirements.lock", "COPY deploy/wheels /wheels"], copies
    assert not any(re.match(r"COPY (teamhoi|services|proto|pyproject)", ins) for ins in build)
    venv = next(i for i, ins in enumerate(final) if ins.startswith("COPY --from=build /opt/venv"))
    first_code = min(i for i, ins in enumerate(final) if re.match(r"COPY (teamhoi|services|proto|pyproject)", ins))
    assert venv < first_code, "the venv must be copied before any code"
    assert "PIP_NO_INDEX=${PIP_NO_INDEX}" in "\n".join(build) and "PIP_FIND_LINKS=/wheels" in "\n".join(build)
    final_text = "\n".join(final)
    assert "/wheels" not in final_text
    assert not re.search(r"\b(gcc|g\+\+|build-essential|clang)\b", final_text), "a compiler in the final image"
    user = [ins for ins in final if ins.startswith("USER ")]
    assert user and user[-1].split()[1].split(":")[0] not in ("0", "root")


def _normal(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _lock(path: str) -> dict[str, str]:
    """name -> version of every pin that applies to this Python (a pin with an environment
    marker, e.g. async-timeout for Python < 3.11.3, only where its marker holds)."""
    from packaging.markers import Marker

    pins = {}
    for line in (REPO / path).read_text().splitlines():
        if line and not line.startswith("#"):
            line, _, marker = line.partition(";")
            if marker and not Marker(marker.strip()).evaluate():
                continue
            name, _, version = line.strip().partition("==")
            assert version, f"{path}: {line!r} is not name==version"
            pins[_normal(name)] = version
    return pins


def test_lock_files_pin_exactly_what_the_set_up_venv_holds():
    locked = {**_lock("deploy/requirements.lock"), **_lock("deploy/requirements-test.lock")}
    # the venv's own site-packages only: Ray puts its vendored packages on sys.path once imported
    site = sysconfig.get_paths()["purelib"]
    installed = {
        _normal(d.metadata["Name"]): d.version.split("+")[0] for d in importlib.metadata.distributions(path=[site])
    }
    installed.pop("teamhoi", None)
    installed.pop("pip", None)
    wrong = {n: (v, installed.get(n)) for n, v in locked.items() if installed.get(n) != v}
    assert not wrong, f"lock != venv (locked, installed): {wrong}; run bash deploy/make_lock.sh"
    unlocked = sorted(set(installed) - set(locked))
    assert not unlocked, f"installed but not locked: {unlocked}; run bash deploy/make_lock.sh"


def test_setup_and_dockerfile_install_the_same_lock():
    setup = (REPO / "scripts/setup.sh").read_text()
    assert "-r deploy/requirements.lock" in setup and "-r deploy/requirements-test.lock" in setup
    assert "requirements.lock" in (REPO / "deploy/Dockerfile").read_text()
    apt = re.search(r'APT_PACKAGES="([^"]+)"', setup).group(1).split()
    assert "prometheus" in apt and "iproute2" in apt


def test_every_teamhoi_service_restarts_on_failure_and_services_have_grpc_healthchecks():
    import sys as _sys

    _sys.path.insert(0, str(REPO / "deploy"))
    try:
        import compose_file
    finally:
        _sys.path.pop(0)
    services = compose_file.load_compose(REPO / "docker-compose.yml", COMPOSE_SECRETS)["services"]
    teamhoi = [n for n, s in services.items() if s.get("image") == "teamhoi:latest"]
    assert set(teamhoi) == {
        "learner",
        "discriminator",
        "learner-replica",
        "discriminator-replica",
        "ray-head",
        "ray-worker",
        "launcher",
    }
    for name in teamhoi:
        assert services[name]["restart"] == "on-failure", name
    for name in ("learner", "discriminator"):
        assert services[name]["healthcheck"]["test"] == ["CMD", "python", "-m", "services.wire.healthcheck", name]
        assert services[name]["environment"]["TEAMHOI_DEVICE"] == "auto"
    gpu = yaml.safe_load((REPO / "docker-compose.gpu.yml").read_text())["services"]
    for name in ("learner", "discriminator"):
        devices = gpu[name]["deploy"]["resources"]["reservations"]["devices"]
        assert devices[0]["driver"] == "nvidia" and "gpu" in devices[0]["capabilities"]
