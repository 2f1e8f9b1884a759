"""The Grafana dashboard's queries run on Prometheus' own PromQL engine (`promtool test
rules`, synthetic series) and the services' `update_stat` gauges as Prometheus scrapes them
(issue 37): a stat missing from an update is gone, not a stale flat line; "Task reward terms"
selects the terms and not the totals; fall rate and episodes per team size are plotted; the
run / job / instance variables filter every query; the discriminator has a p95; percent
panels span 0-100 %."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest
import yaml

from services.wire.metrics import ChunkServiceMetrics, serve_metrics

REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent


def _dashboard() -> dict:
    return json.loads((REPO / "deploy/grafana/dashboards/teamhoi-training.json").read_text())


def _panels() -> dict[str, dict]:
    return {p["title"]: p for p in _dashboard()["panels"] if p["type"] != "row"}


def _exprs(title: str) -> list[str]:
    return [t["expr"] for t in _panels()[title]["targets"]]


def _scrape(port: int) -> dict[str, float]:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    return {
        m.group(1): float(m.group(2))
        for m in re.finditer(r'^teamhoi_learner_update_stat\{stat="([^"]+)"\} (\S+)$', text, re.M)
    }


def test_update_stats_missing_from_an_update_are_removed_from_the_scrape():
    metrics = ChunkServiceMetrics("learner")
    server = serve_metrics(metrics.registry)
    try:
        metrics.set_update_stats({"success/n2": 0.5, "success/n3": 0.25, "ppo/policy_loss": 1.0})
        assert _scrape(server.port) == {"success/n2": 0.5, "success/n3": 0.25, "ppo/policy_loss": 1.0}
        # the next update: no 3-agent episode ended, the loss is NaN
        metrics.set_update_stats({"success/n2": 0.75, "ppo/policy_loss": float("nan")})
        assert _scrape(server.port) == {"success/n2": 0.75}
        metrics.set_update_stats({"success/n3": 1.0})
        assert _scrape(server.port) == {"success/n3": 1.0}
    finally:
        server.stop()


def test_every_query_carries_the_run_job_and_instance_variables():
    dash = _dashboard()
    variables = {v["name"]: v for v in dash["templating"]["list"]}
    assert list(variables) == ["run", "job", "instance"]
    for name, v in variables.items():
        assert v["type"] == "query" and v["includeAll"] and v["allValue"] == ".*", name
        assert v["query"]["query"].startswith("label_values(") and v["query"]["query"].endswith(f", {name})")
    assert "$run" in variables["job"]["query"]["query"] and "$job" in variables["instance"]["query"]["query"]
    n = 0
    for p in dash["panels"]:
        for t in p.get("targets", []):
            for sel in re.finditer(r"\b(teamhoi_[a-z_]+|up)\b(\{[^}]*\})?", t["expr"]):
                assert sel.group(2) and all(f'{v}=~"${v}"' in sel.group(2) for v in variables), (p["title"], t["expr"])
                n += 1
    assert n > 30


def test_percent_panels_span_0_to_100_percent():
    percent = {t: p for t, p in _panels().items() if p["fieldConfig"]["defaults"]["unit"] == "percentunit"}
    assert {
        "Success rate by team size",
        "Fall rate by team size",
        "Discriminator accuracies",
        "Dropped fraction",
    } <= set(percent)
    for title, p in percent.items():
        d = p["fieldConfig"]["defaults"]
        assert (d.get("min"), d.get("max")) == (0, 1), title


# ---- the queries on Prometheus' engine ---------------------------------------------------------


def _promtool() -> str:
    path = shutil.which("promtool", path=f"{BIN}:/usr/bin:/bin")
    if path is None:
        pytest.fail("promtool is not installed: bash scripts/setup.sh installs it")
    return path


def _concrete(expr: str, run: str = ".*", job: str = ".*", instance: str = ".*") -> str:
    """The query as Grafana sends it with these variable values."""
    return expr.replace("$run", run).replace("$job", job).replace("$instance", instance)


LEARNER = 'job="teamhoi-learner", instance="learner:9101"'
DISC = 'job="teamhoi-discriminator", instance="discriminator:9102"'


def _series() -> list[dict]:
    """Two runs' learners and one run's discriminator, every 1 m for 10 m."""
    out = []
    for run, scale in (("a", 1.0), ("b", 2.0)):
        lab = f'{LEARNER}, run="{run}"'
        for stat, v in (
            ("success/n2", 0.5),
            ("success/n3", 0.25),
            ("success_rate", 0.4),
            ("fall_rate/n2", 0.2),
            ("fall_rate/n3", 0.6),
            ("episodes/n2", 8),
            ("episodes/n3", 4),
            ("reward/r_form", 0.3),
            ("reward/r_hand", 0.1),
            ("reward/task", 0.9),
            ("reward/style", 0.7),
            ("reward/combined", 0.8),
        ):
            out.append({"series": f'teamhoi_learner_update_stat{{{lab}, stat="{stat}"}}', "values": f"{v * scale}x10"})
    lab = f'{DISC}, run="a"'
    # 10 updates a minute: 9 within 0.1 s, 1 between 1 and 2.5 s -> p50 in the 0.1 bucket, p95 above 1 s
    for le, per_min in (("0.05", 0), ("0.1", 9), ("1", 9), ("2.5", 10), ("+Inf", 10)):
        out.append(
            {"series": f'teamhoi_discriminator_update_seconds_bucket{{{lab}, le="{le}"}}', "values": f"0+{per_min}x10"}
        )
    return out


def _run_promtool(tmp_path: Path, tests: list[dict]) -> subprocess.CompletedProcess:
    doc = {
        "rule_files": [],
        "evaluation_interval": "1m",
        "tests": [{"interval": "1m", "input_series": _series(), "promql_expr_test": tests}],
    }
    path = tmp_path / "dashboard_test.yml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return subprocess.run([_promtool(), "test", "rules", str(path)], capture_output=True, text=True, cwd=tmp_path)


def _samples(run: str, stats: dict[str, float]) -> list[dict]:
    return [
        {"labels": f'teamhoi_learner_update_stat{{{LEARNER}, run="{run}", stat="{s}"}}', "value": v}
        for s, v in stats.items()
    ]


def test_the_panels_select_what_their_titles_say_on_prometheus(tmp_path):
    reward_terms = _exprs("Task reward terms (reward/r_<term>)")
    totals = _exprs("Rewards: task, style, combined")
    tests = [
        {
            "expr": _concrete(_exprs("Fall rate by team size")[0], run="a"),
            "eval_time": "5m",
            "exp_samples": _samples("a", {"fall_rate/n2": 0.2, "fall_rate/n3": 0.6}),
        },
        {
            "expr": _concrete(_exprs("Episodes ended per update by team size")[0], run="b"),
            "eval_time": "5m",
            "exp_samples": _samples("b", {"episodes/n2": 16, "episodes/n3": 8}),
        },
        # the terms, not the totals (reward/task etc. matched "reward/.*" before)
        {
            "expr": _concrete(reward_terms[0], run="a"),
            "eval_time": "5m",
            "exp_samples": _samples("a", {"reward/r_form": 0.3, "reward/r_hand": 0.1}),
        },
        {
            "expr": _concrete(totals[0], run="a"),
            "eval_time": "5m",
            "exp_samples": _samples("a", {"reward/task": 0.9, "reward/style": 0.7, "reward/combined": 0.8}),
        },
        {
            "expr": _concrete(_exprs("Success rate by team size")[0], run="b"),
            "eval_time": "5m",
            "exp_samples": _samples("b", {"success/n2": 1.0, "success/n3": 0.5}),
        },
        # the job variable: a learner query with job = discriminator selects nothing
        {
            "expr": _concrete(_exprs("Success rate by team size")[1], job="teamhoi-discriminator"),
            "eval_time": "5m",
            "exp_samples": [],
        },
        {
            "expr": _concrete(_exprs("Success rate by team size")[1], run=".*", instance="learner:9101"),
            "eval_time": "5m",
            "exp_samples": _samples("a", {"success_rate": 0.4}) + _samples("b", {"success_rate": 0.8}),
        },
    ]
    r = _run_promtool(tmp_path, tests)
    assert r.returncode == 0 and "SUCCESS" in r.stdout + r.stderr, r.stdout + r.stderr


def test_the_discriminator_p95_panel_query_on_prometheus(tmp_path):
    exprs = dict(
        zip([t["legendFormat"] for t in _panels()["Update time p50 / p95"]["targets"]], _exprs("Update time p50 / p95"))
    )
    assert {"PPO p50", "PPO p95", "discriminator p50", "discriminator p95"} <= set(exprs)
    # p95 of 10 updates a minute with one in (1, 2.5] s: linear interpolation in that bucket
    p95 = 1 + (2.5 - 1) * (0.95 * 10 - 9) / (10 - 9)
    p50 = 0.05 + (0.1 - 0.05) * (0.5 * 10 - 0) / 9
    tests = [
        {
            "expr": _concrete(exprs["discriminator p95"]),
            "eval_time": "8m",
            "exp_samples": [{"labels": "{}", "value": p95}],
        },
        {
            "expr": _concrete(exprs["discriminator p50"]),
            "eval_time": "8m",
            "exp_samples": [{"labels": "{}", "value": p50}],
        },
        {"expr": _concrete(exprs["discriminator p95"], run="b"), "eval_time": "8m", "exp_samples": []},
    ]
    r = _run_promtool(tmp_path, tests)
    assert r.returncode == 0 and "SUCCESS" in r.stdout + r.stderr, r.stdout + r.stderr


def test_a_wrong_expectation_fails_promtool(tmp_path):
    """The check above can fail: the old reward-terms query matched the totals too."""
    old = _concrete('teamhoi_learner_update_stat{stat=~"reward/.*", run=~"$run"}', run="a")
    r = _run_promtool(
        tmp_path,
        [{"expr": old, "eval_time": "5m", "exp_samples": _samples("a", {"reward/r_form": 0.3, "reward/r_hand": 0.1})}],
    )
    assert r.returncode != 0 and "reward/task" in r.stdout + r.stderr


def test_compose_check_asks_prometheus_for_every_query_with_the_variables_at_all():
    """deploy/compose_check.py checks every panel against the compose Prometheus: it sends the
    queries as Grafana does with the default selection ("All" = the variables' allValue)."""
    sys.path.insert(0, str(REPO / "deploy"))
    try:
        import compose_file
    finally:
        sys.path.pop(0)
    secrets = {
        n: "x"
        for n in ("TEAMHOI_AUTH_TOKEN", "TEAMHOI_REDIS_PASSWORD", "TEAMHOI_RAY_AUTH_TOKEN", "GRAFANA_ADMIN_PASSWORD")
    }
    queries = compose_file.dashboard_queries(compose_file.load_compose(REPO / "docker-compose.yml", secrets))
    assert len(queries) == sum(len(p.get("targets", [])) for p in _dashboard()["panels"])
    for _, panel, expr in queries:
        assert "$" not in expr and 'run=~".*"' in expr, (panel, expr)
