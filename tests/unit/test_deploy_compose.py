"""The compose cluster, Prometheus config and Grafana dashboard are consistent with the code.

Quick checks without an engine (deploy/compose-check.sh runs the file for real,
tests/integration/test_compose_check.py): its structure, the files it mounts, the commands
and environment variables it passes, and every metric name the dashboard queries against the
metrics the services really export.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
# Every secret is a file (compose `secrets:`, deploy/make-certs.sh): nothing to export.
COMPOSE_SECRETS: dict[str, str] = {}


def _deploy_module(name: str):
    """A module of deploy/, imported as its scripts run it (deploy/ on the path)."""
    sys.path.insert(0, str(REPO / "deploy"))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.pop(0)


def _compose_file():
    """deploy/compose_file.py: the compose file as compose reads it (interpolation, merge keys)."""
    return _deploy_module("compose_file")


def _compose() -> dict:
    """docker-compose.yml as compose reads it with nothing set in the environment."""
    return _compose_file().load_compose(REPO / "docker-compose.yml", COMPOSE_SECRETS)


def test_compose_has_every_role_and_mounted_files_exist():
    compose = _compose()
    services = compose["services"]
    for role in (
        "redis",
        "learner",
        "discriminator",
        "learner-replica",
        "discriminator-replica",
        "ray-head",
        "ray-worker",
        "launcher",
        "prometheus",
        "grafana",
    ):
        assert role in services, f"docker-compose.yml lacks service {role!r}"
    for name, svc in services.items():
        build = svc.get("build")
        if build:
            assert (REPO / build["context"] / build["dockerfile"]).is_file(), f"{name}: Dockerfile missing"
        for vol in svc.get("volumes", []):
            src = vol.split(":")[0]
            if src == "./runs":  # the run folder: made by the user (README "Cluster") or the first run
                assert vol.split(":")[1] == "/runs", vol
            elif src.startswith("./"):
                assert (REPO / src).exists(), f"{name}: mounted path {src} does not exist"
            else:
                assert src in compose.get("volumes", {}), f"{name}: named volume {src!r} not declared"
        for dep in svc.get("depends_on") or {}:
            assert dep in services, f"{name} depends on unknown service {dep!r}"


def test_compose_commands_and_environment_match_the_code():
    from services.wire.settings import FOLLOWER_ENV, RUN_ENV, ServiceSettings

    known_vars = (
        set(ServiceSettings.ENV.values()) | set(RUN_ENV) | set(FOLLOWER_ENV) | set(ServiceSettings.CREDENTIAL_ENV)
    )
    services = _compose()["services"]
    for name, svc in services.items():
        for var in svc.get("environment") or {}:
            if var.startswith("TEAMHOI_"):
                assert var in known_vars, f"{name}: {var} is not read by ServiceSettings.from_env"
        cmd = svc.get("command") or []
        if cmd[:2] == ["python", "-m"]:
            module = cmd[2]
            assert importlib.util.find_spec(f"{module}.__main__") is not None, f"{name}: no module {module}"
    from teamhoi.config import PRESETS

    raw = yaml.safe_load((REPO / "docker-compose.yml").read_text())["services"]
    presets = {
        name: svc["command"][svc["command"].index("--preset") + 1]
        for name, svc in raw.items()
        if "--preset" in (svc.get("command") or [])
    }
    assert presets == {"learner": "${TEAMHOI_PRESET:-stage1}", "discriminator": "${TEAMHOI_PRESET:-stage1}"}
    assert services["learner"]["command"][4] in PRESETS
    launcher = " ".join(services["launcher"]["command"])
    assert "ray start --address=ray-head:6379 --num-cpus=0" in launcher and "teamhoi train --cluster" in launcher
    assert services["launcher"]["environment"]["TEAMHOI_RAY_ADDRESS"] == "auto"
    # One environment for the run figures: the launcher's is the services' plus its own two.
    for var in ("TEAMHOI_ITERATIONS", "TEAMHOI_NUM_ACTORS", "TEAMHOI_DEVICE"):
        assert services["launcher"]["environment"][var] == services["learner"]["environment"][var]


def test_replica_services_follow_their_leaders_group_address_sized_by_one_variable():
    """learner-replica / discriminator-replica dial the address their leader's config listens
    on (TEAMHOI_*_GROUP_ADDRESS -> learner.group_address / amp.group_address), and the count
    of replica containers is the variable that makes the leader's group N + 1 replicas."""
    from services.update.learner_group import split_address
    from services.wire.settings import FOLLOWER_ENV, RUN_ENV, run_overrides_from_env
    from teamhoi.config import load_config

    raw = yaml.safe_load((REPO / "docker-compose.yml").read_text())["services"]
    for leader, replica, var, prefix in (
        ("learner", "learner-replica", "TEAMHOI_LEARNER_FOLLOWERS", "LEARNER"),
        ("discriminator", "discriminator-replica", "TEAMHOI_DISCRIMINATOR_FOLLOWERS", "DISCRIMINATOR"),
    ):
        address_var = f"TEAMHOI_{prefix}_GROUP_ADDRESS"
        assert raw[replica]["deploy"]["replicas"] == f"${{{var}:-0}}", raw[replica]
        assert raw[replica]["depends_on"] == {leader: {"condition": "service_started"}}  # not healthy: a deadlock
        for env in ({}, {address_var: "10.0.0.5:4000", var: "3"}):  # compose's default, and set by the user
            services = _compose_file().load_compose(REPO / "docker-compose.yml", {**COMPOSE_SECRETS, **env})["services"]
            cmd = services[replica]["command"]
            assert cmd[:4] == ["python", "-m", f"services.{leader}", "--follow"], cmd
            leader_env = services[leader]["environment"]
            assert cmd[4] == leader_env[address_var]
            host, _ = split_address(cmd[4])
            assert host in (leader, "10.0.0.5")  # the leader's compose name by default
            assert services[replica]["deploy"]["replicas"] == env.get(var, "0") == leader_env[var]
            cfg = load_config("smoke", None, run_overrides_from_env(leader_env))
            group = cfg.learner if leader == "learner" else cfg.amp
            assert group.group_address == cmd[4]
            assert group.replicas == int(env.get(var, "0")) + 1
            assert FOLLOWER_ENV[var] == ("learner.replicas" if leader == "learner" else "amp.replicas")
            assert RUN_ENV[address_var].endswith(".group_address")


def test_follower_counts_from_the_environment_refuse_what_is_not_a_count():
    from services.wire.settings import run_overrides_from_env

    assert run_overrides_from_env({"TEAMHOI_LEARNER_FOLLOWERS": "0"}) == []  # 0 = the config's replicas
    assert run_overrides_from_env({"TEAMHOI_DISCRIMINATOR_FOLLOWERS": "2"}) == ["amp.replicas=3"]
    for bad in ("-1", "two", "1.5"):
        with pytest.raises(ValueError, match=r"\$TEAMHOI_LEARNER_FOLLOWERS: .* not a non-negative integer"):
            run_overrides_from_env({"TEAMHOI_LEARNER_FOLLOWERS": bad})


def _exported_metric_names() -> set[str]:
    from prometheus_client import CollectorRegistry

    from services.wire.metrics import ActorMetrics, ChunkServiceMetrics
    from services.wire.node_metrics import Family, NodeView, add_counts, node_families, snapshot

    def node_endpoint(reg):
        """What a node's actor endpoint serves (services/wire/node_metrics.py), one actor there."""
        ActorMetrics(reg)
        actor = snapshot(reg)
        counts: dict[str, Family] = {}
        add_counts(counts, actor)
        return node_families(NodeView([actor], counts))

    names: set[str] = set()
    for families in (
        lambda r: ChunkServiceMetrics("learner", r).registry.collect(),
        lambda r: ChunkServiceMetrics("discriminator", r).registry.collect(),
        node_endpoint,
    ):
        for family in families(CollectorRegistry()):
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
            assert not unaggregated_binary_operands(target["expr"]), (panel["title"], target["expr"])
    assert used, "the dashboard queries nothing"
    missing = sorted(n for n in used if n not in exported)
    assert not missing, f"dashboard queries metrics no service exports: {missing}"


def test_prometheus_scrapes_the_service_ports_of_cluster_mode():
    from services.wire.settings import ServiceSettings

    prom = yaml.safe_load((REPO / "deploy/prometheus/prometheus.yml").read_text())
    jobs = {j["job_name"]: j for j in prom["scrape_configs"]}
    assert set(jobs) == {"teamhoi-learner", "teamhoi-discriminator", "teamhoi-actors"}
    env = _compose()["services"]["learner"]["environment"]
    assert jobs["teamhoi-learner"]["static_configs"][0]["targets"] == [f"learner:{env['TEAMHOI_LEARNER_METRICS_PORT']}"]
    assert jobs["teamhoi-discriminator"]["static_configs"][0]["targets"] == [
        f"discriminator:{env['TEAMHOI_DISCRIMINATOR_METRICS_PORT']}"
    ]
    assert "metrics_host" in {f for f in ServiceSettings.__dataclass_fields__}


def _container_mounts(service: dict) -> dict[str, Path]:
    """container path -> host path (repository-relative binds) of a compose service."""
    out = {}
    for v in service.get("volumes", []):
        src, dst = (v["source"], v["target"]) if isinstance(v, dict) else v.split(":")[:2]
        if str(src).startswith("./"):
            out[dst] = REPO / src
    return out


def test_grafana_provisioning_wires_prometheus_and_the_dashboards():
    """What Grafana reads in the compose cluster: the datasource is the compose Prometheus
    (service name and listen port) under the uid every dashboard panel queries, and the
    dashboard provider's folder is the mount that holds the generated dashboards."""
    compose = _compose()["services"]
    grafana_mounts = _container_mounts(compose["grafana"])
    ds = yaml.safe_load((REPO / "deploy/grafana/provisioning/datasources/prometheus.yml").read_text())
    assert ds["apiVersion"] == 1 and len(ds["datasources"]) == 1
    source = ds["datasources"][0]
    listen = next(a for a in compose["prometheus"]["command"] if a.startswith("--web.listen-address="))
    assert source["type"] == "prometheus" and source["url"] == f"http://prometheus:{listen.rsplit(':', 1)[1]}"
    dashboard = json.loads((REPO / "deploy/grafana/dashboards/teamhoi-training.json").read_text())
    uids = {p["datasource"]["uid"] for p in dashboard["panels"] if "datasource" in p}
    assert uids == {source["uid"]}, uids
    prov = yaml.safe_load((REPO / "deploy/grafana/provisioning/dashboards/teamhoi.yml").read_text())
    assert prov["apiVersion"] == 1 and [p["type"] for p in prov["providers"]] == ["file"]
    folder = grafana_mounts[prov["providers"][0]["options"]["path"]]
    assert sorted(p.name for p in folder.glob("*.json")) == ["teamhoi-training.json"]
    assert grafana_mounts["/etc/grafana/provisioning"] == REPO / "deploy/grafana/provisioning"


_AGGREGATIONS = ("sum", "max", "min", "avg", "count", "topk", "bottomk", "quantile", "histogram_quantile")


def unaggregated_binary_operands(expr: str) -> list[str]:
    """Metric names of an expression over two or more metrics that appear outside any
    aggregation: their series keep their job/instance labels, so an arithmetic between them
    matches nothing (the dead `teamhoi_learner_version - teamhoi_discriminator_version`)."""
    names = re.findall(r"teamhoi_[a-z_]+", expr)
    if len(set(names)) < 2 or re.search(r"\b(on|ignoring)\s*\(", expr):
        return []
    bad = []
    for m in re.finditer(r"teamhoi_[a-z_]+", expr):
        depth, enclosing, i = 0, [], m.start() - 1
        while i >= 0:  # walk left to every unclosed "(" and read the function name before it
            c = expr[i]
            if c == ")":
                depth += 1
            elif c == "(":
                if depth == 0:
                    fn = re.search(r"([a-z_]+)\s*(?:by\s*\([^)]*\)\s*)?$", expr[:i])
                    enclosing.append(fn.group(1) if fn else "")
                else:
                    depth -= 1
            i -= 1
        if not any(f in _AGGREGATIONS for f in enclosing):
            bad.append(m.group(0))
    return bad


def test_the_aggregation_check_finds_the_old_dead_query():
    assert unaggregated_binary_operands("teamhoi_learner_version - teamhoi_discriminator_version")
    assert not unaggregated_binary_operands("max(teamhoi_learner_version) - max(teamhoi_discriminator_version)")
    assert not unaggregated_binary_operands("sum(rate(teamhoi_learner_chunks_total[5m])) / sum(rate(x[5m]))")


def test_docs_metrics_formulas_aggregate_before_arithmetic():
    text = (REPO / "docs/metrics.md").read_text()
    formulas = re.findall(r"`([^`]*teamhoi_[^`]*[-/][^`]*)`", text)
    formulas = [f for f in formulas if len(set(re.findall(r"teamhoi_[a-z_]+", f))) >= 2 or " / " in f]
    assert formulas, "docs/metrics.md lists no formulas"
    for f in formulas:
        assert not unaggregated_binary_operands(f), f
        if " / " in f:
            assert f.count("sum(") >= 2, f"a ratio of rates needs sum() on both sides: {f}"


def test_dashboard_has_the_panels_a_user_looks_for_first():
    from teamhoi.rl.rollout import episode_statistics

    panels = {
        p["title"]: [t["expr"] for t in p.get("targets", [])]
        for p in json.loads((REPO / "deploy/grafana/dashboards/teamhoi-training.json").read_text())["panels"]
    }

    # The per-team-size statistics the panels select are the names the rollouts report.
    class Ep:
        team_size, return_mean, length, success, fell = 2, 1.0, 10, True, False

    stats = set(episode_statistics([Ep()]))
    for title, stat in (
        ("Success rate by team size", "success/n2"),
        ("Episode return by team size", "return/n2"),
        ("Episode length by team size", "episode_length/n2"),
        ("Fall rate by team size", "fall_rate/n2"),
        ("Episodes ended per update by team size", "episodes/n2"),
    ):
        pattern = re.search(r'stat=~"([^"]+)"', panels[title][0]).group(1)
        assert re.fullmatch(pattern, stat) and stat in stats, (title, pattern)
    assert any('up{job="teamhoi-actor", ' in e for e in panels["Actors alive"])
    assert "teamhoi_actor_agent_steps_total" in panels["Agent samples/s by node"][0]
    assert any("teamhoi_actor_processes" in e for e in panels["Actors alive"])
    split = panels["Update time split (mean per update)"]
    for metric in ("batch_wait_seconds", "update_seconds", "publish_seconds"):
        assert any(f"teamhoi_learner_{metric}_sum" in e for e in split), metric


def test_compose_interpolation_follows_the_specification():
    box = _compose_file()
    env = {"SET": "x", "EMPTY": ""}
    cases = {
        "${SET}": "x",
        "$SET": "x",
        "${UNSET:-d}": "d",
        "${EMPTY:-d}": "d",
        "${EMPTY-d}": "",
        "${UNSET-d}": "d",
        "${SET:+alt}": "alt",
        "${EMPTY:+alt}": "",
        "${EMPTY+alt}": "alt",
        "$$SET": "$SET",
        "a${UNSET:-${SET}}b": "axb",
        "--n=${UNSET:-2}": "--n=2",
    }
    for text, want in cases.items():
        assert box.interpolate(text, env) == want, text
    with pytest.raises(ValueError, match="UNSET must be set"):
        box.interpolate("${UNSET:?needed}", env)


def _secret_paths(svc: dict) -> set[str]:
    """The /run/secrets/<name> a service's environment, command and health check name."""
    text = json.dumps([svc.get("environment") or {}, svc.get("command") or [], svc.get("healthcheck") or {}])
    return set(re.findall(r"/run/secrets/(\w+)", text))


def test_compose_secrets_are_files_mounted_only_where_used(tmp_path):
    """No secret value in any environment: every token / password variable is a *_FILE or
    *_PATH naming /run/secrets/<name>; each service mounts exactly the secrets it names (the
    learner-group followers only the group secret, only the Ray token and the CA for the Ray nodes; the
    actors' Redis password only in the launcher); deploy/make-certs.sh writes every file the
    compose file mounts (docs/reliability.md "Least privilege")."""
    compose = _compose()
    services = compose["services"]
    for name, svc in services.items():
        for var, value in (svc.get("environment") or {}).items():
            if var.endswith(("_FILE", "_PATH")) or var.startswith("TEAMHOI_TLS_"):  # a path to a mounted secret
                assert value.startswith("/run/secrets/"), (name, var, value)
            else:
                assert not re.search(r"TOKEN|PASSWORD|SECRET", var), f"{name}: {var} holds a secret's value"
        listed = set(svc.get("secrets") or [])
        used = _secret_paths(svc) | ({"ca_crt"} if name == "ray-worker" else set())  # the actors' settings name it
        assert listed == used, f"{name}: mounts {sorted(listed)}, uses {sorted(used)}"
        assert listed <= set(compose["secrets"]), name
    # A learner-group follower serves the actors' SubmitChunk for the env groups it owns
    # (docs/services.md "Sharded ingress"): the actors' token (SubmitChunk is the only method
    # it answers: no launcher or operator token) and the learner's very certificate and key
    # (actors verify a replica as the learner). A discriminator follower serves nothing.
    assert services["learner-replica"]["secrets"] == ["group_secret", "actor_token", "learner_crt", "learner_key"]
    assert services["discriminator-replica"]["secrets"] == ["group_secret"]
    assert [n for n, s in services.items() if "group_secret" in (s.get("secrets") or [])] == [
        "learner",
        "discriminator",
        "learner-replica",
        "discriminator-replica",
    ]
    assert set(services["ray-worker"]["secrets"]) == {"ray_token", "ca_crt"}
    assert set(services["ray-head"]["secrets"]) == {"ray_token"}
    assert [n for n, s in services.items() if "redis_actor_password" in (s.get("secrets") or [])] == ["launcher"]
    assert [n for n, s in services.items() if "actor_token" in (s.get("secrets") or [])] == [
        "learner",
        "discriminator",
        "learner-replica",
        "launcher",
    ]
    for token in ("launcher_token", "operator_token"):  # only the services that answer Status
        assert [n for n, s in services.items() if token in (s.get("secrets") or [])] == [
            "learner",
            "discriminator",
            *(["launcher"] if token == "launcher_token" else []),
        ], token
    # the learner's key: the learner and its followers' chunk ingress only
    assert [n for n, s in services.items() if "learner_key" in (s.get("secrets") or [])] == [
        "learner",
        "learner-replica",
    ]
    for name in ("ray-head", "ray-worker", "learner-replica", "discriminator-replica"):
        assert "TEAMHOI_REDIS_URL" not in services[name]["environment"], name
    # each process's Redis user is its role's
    from services.wire.credentials import Role

    for name in ("learner", "discriminator", "launcher"):
        env = services[name]["environment"]
        assert env["TEAMHOI_REDIS_USER"] == Role(name).value
        assert env["TEAMHOI_REDIS_PASSWORD_FILE"] == f"/run/secrets/redis_{name}_password"
    # the script makes every file the compose file mounts
    if shutil.which("openssl") is None:
        pytest.skip("openssl missing (deploy/make-certs.sh needs it)")
    r = subprocess.run(
        ["bash", "deploy/make-certs.sh", str(tmp_path / "s")], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr
    made = _compose_file().load_compose(REPO / "docker-compose.yml", {"TEAMHOI_SECRETS": str(tmp_path / "s")})
    missing = [n for n, s in made["secrets"].items() if not Path(s["file"]).is_file()]
    assert not missing, missing
    unmounted = {p.name for p in (tmp_path / "s").iterdir()} - {Path(s["file"]).name for s in made["secrets"].values()}
    assert unmounted == {"redis_operator_password"}  # a person's redis-cli, no container's


def test_compose_tls_and_redis_acl_wiring():
    """gRPC and Redis over TLS with the deployment's CA; Redis listens on TLS only, its users
    from the ACL file, no password on its command line."""
    services = _compose()["services"]
    redis_cmd = services["redis"]["command"]
    flag = {redis_cmd[i]: redis_cmd[i + 1] for i in range(1, len(redis_cmd) - 1) if redis_cmd[i].startswith("--")}
    assert (
        flag["--port"] == "0" and flag["--tls-port"] == "6379" and flag["--aclfile"] == "/run/secrets/redis_users_acl"
    )
    assert "--requirepass" not in redis_cmd
    assert flag["--tls-cert-file"] == "/run/secrets/redis_crt" and flag["--tls-ca-cert-file"] == "/run/secrets/ca_crt"
    hc = services["redis"]["healthcheck"]["test"]
    assert "--tls" in hc and hc[hc.index("--cacert") + 1] == "/run/secrets/ca_crt"
    for name in ("learner", "discriminator"):
        env = services[name]["environment"]
        assert (env["TEAMHOI_TLS_CERT"], env["TEAMHOI_TLS_KEY"]) == (
            f"/run/secrets/{name}_crt",
            f"/run/secrets/{name}_key",
        )
    # A learner-group follower's chunk ingress serves the learner's very certificate
    # (learner_group.ingress_tls) on every interface of its container, and publishes the
    # container's address on the route to the learner: "learner" there is another container.
    env = services["learner-replica"]["environment"]
    assert (env["TEAMHOI_TLS_CERT"], env["TEAMHOI_TLS_KEY"]) == ("/run/secrets/learner_crt", "/run/secrets/learner_key")
    assert env["TEAMHOI_LEARNER_ADDRESS"].rpartition(":")[0] == "0.0.0.0"
    assert "TEAMHOI_TLS_CERT" not in services["discriminator-replica"]["environment"]
    for name in ("learner", "discriminator", "launcher"):
        env = services[name]["environment"]
        assert env["TEAMHOI_REDIS_URL"] == "rediss://redis:6379/0?ssl_ca_certs=/run/secrets/ca_crt", name
        assert env["TEAMHOI_TLS_CA"] == "/run/secrets/ca_crt"
        assert "@" not in env["TEAMHOI_REDIS_URL"]
    # the launcher's and the actors' dial addresses are names, not loopback: a token goes only over TLS
    from services.wire.auth import is_loopback

    assert not is_loopback(services["launcher"]["environment"]["TEAMHOI_LEARNER_ADDRESS"])


def test_compose_check_requires_a_learner_replica_to_take_chunks_itself_over_tls():
    """deploy/compose_check.py reads a learner-replica's log: its chunk ingress opened with
    the learner's certificate (services/update/learner_group.py's lines) and took chunks from
    the actors itself, summed over its incarnations; anything else is one line saying why."""
    cc = _deploy_module("compose_check")
    prefix = "WARNING learner-replica services.update.learner_group: learner group ppo rank 1: "
    opened = prefix + "chunk ingress on 172.18.0.7:41231 (TLS, the learner's certificate)\n"
    took = prefix + "chunk ingress took {} chunks ({} bytes) from actors directly\n"
    said = cc.replica_ingress(opened + took.format(3, 2_000_000) + opened + took.format(27, 18_000_000))
    assert said == (
        "chunk ingress on 172.18.0.7:41231 (TLS, the learner's certificate; 2 incarnations), "
        "took 30 chunks (20.0 MB) from actors directly"
    )
    refused = prefix + "no caller tokens ($TEAMHOI_ACTOR_TOKEN_FILE): no chunk ingress; actors send ...\n"
    plaintext = prefix + "chunk ingress on 172.18.0.7:41231 (plaintext)\n"
    for text, why in (
        (refused, r"opened no chunk ingress: .*no caller tokens \(\$TEAMHOI_ACTOR_TOKEN_FILE\)$"),
        ("", "never said 'chunk ingress on"),
        (plaintext + took.format(5, 10), "without the learner's TLS"),
        (opened + took.format(0, 0), "took no chunk from the actors .*every chunk went to rank 0"),
        (opened, r"\(0 of 1 incarnations reported a count\)"),
    ):
        with pytest.raises(RuntimeError, match=why):
            cc.replica_ingress(text)


def test_chaos_kills_every_service_once_per_round_and_a_down_one_later():
    """The chaos run's kill order: every candidate once per round, in a random order (a plain
    random pick per kill missed the learner for 17 kills with seed 0), and a service with no
    running container at its turn is taken at a later kill of the same round."""
    import random

    cc = _deploy_module("compose_check")
    services = list(cc.CHAOS_SERVICES)
    for seed in range(20):
        order = cc.KillOrder(services, random.Random(seed))
        picks = [order.next(lambda s: True) for _ in range(3 * len(services))]
        for r in range(3):
            assert sorted(picks[r * len(services) : (r + 1) * len(services)]) == sorted(services), (seed, picks)
    order = cc.KillOrder(services, random.Random(0))
    down = {"learner"}
    first = [order.next(lambda s: s not in down) for _ in range(len(services) - 1)]
    assert "learner" not in first and len(set(first)) == len(services) - 1
    assert order.next(lambda s: s not in down) is None  # only the down one is left in this round
    down.clear()
    assert order.next(lambda s: s not in down) == "learner"
