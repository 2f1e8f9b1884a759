"""Writes deploy/grafana/dashboards/teamhoi-training.json from the panel table below.

The dashboard is generated so that its queries live in one readable list; the metric names
it uses are the contract of docs/metrics.md (services/wire/metrics.py), checked by
tests/unit/test_deploy_compose.py. Run: python deploy/grafana/make_dashboards.py
"""

from __future__ import annotations

import json
import re
from pathlib import Path

DATASOURCE = {"type": "prometheus", "uid": "teamhoi-prometheus"}

# (row title, [(panel title, unit, [(PromQL, legend)])])
ROWS: list[tuple[str, list[tuple[str, str, list[tuple[str, str]]]]]] = [
    # What a user looks at first: is it learning, per team size (spec 10 episode statistics,
    # means over the episodes that ended in the last update's rollouts).
    (
        "Training progress",
        [
            (
                "Success rate by team size",
                "percentunit",
                [
                    ('teamhoi_learner_update_stat{stat=~"success/n[0-9]+"}', "{{stat}}"),
                    ('teamhoi_learner_update_stat{stat="success_rate"}', "all team sizes"),
                ],
            ),
            (
                "Fall rate by team size",
                "percentunit",
                [('teamhoi_learner_update_stat{stat=~"fall_rate/n[0-9]+"}', "{{stat}}")],
            ),
            (
                "Episodes ended per update by team size",
                "short",
                [('teamhoi_learner_update_stat{stat=~"episodes/n[0-9]+"}', "{{stat}}")],
            ),
        ],
    ),
    (
        "Episodes",
        [
            (
                "Episode return by team size",
                "short",
                [('teamhoi_learner_update_stat{stat=~"return/n[0-9]+"}', "{{stat}}")],
            ),
            (
                "Episode length by team size",
                "short",
                [('teamhoi_learner_update_stat{stat=~"episode_length/n[0-9]+"}', "{{stat}}")],
            ),
        ],
    ),
    (
        "Actors",
        [
            (
                "Actors alive",
                "short",
                [
                    # one scrape target per node (services/wire/node_metrics.py)
                    ('sum(up{job="teamhoi-actor"})', "nodes scraped and up"),
                    ("sum(teamhoi_actor_processes)", "actor processes on those nodes"),
                    ("max(teamhoi_learner_registered_actors)", "registered at the learner"),
                ],
            ),
            (
                "Agent samples/s by node",
                "ops",
                [("sum by (instance) (rate(teamhoi_actor_agent_steps_total[1m]))", "{{instance}}")],
            ),
            (
                "Update time split (mean per update)",
                "s",
                [
                    (
                        "sum(rate(teamhoi_learner_batch_wait_seconds_sum[5m])) / sum(rate(teamhoi_learner_batch_wait_seconds_count[5m]))",
                        "waiting for data",
                    ),
                    (
                        "sum(rate(teamhoi_learner_update_seconds_sum[5m])) / sum(rate(teamhoi_learner_update_seconds_count[5m]))",
                        "learning (PPO)",
                    ),
                    (
                        "sum(rate(teamhoi_learner_publish_seconds_sum[5m])) / sum(rate(teamhoi_learner_publish_seconds_count[5m]))",
                        "publishing weights",
                    ),
                ],
            ),
        ],
    ),
    (
        "Throughput",
        [
            ("Learner samples/s", "ops", [("sum(rate(teamhoi_learner_samples_total[1m]))", "samples/s")]),
            (
                "Samples/s by team size",
                "ops",
                [("sum by (team_size) (rate(teamhoi_learner_team_size_samples_total[1m]))", "n={{team_size}}")],
            ),
            (
                "Ingest bandwidth",
                "Bps",
                [
                    ("sum(rate(teamhoi_learner_received_bytes_total[1m]))", "learner"),
                    ("sum(rate(teamhoi_discriminator_received_bytes_total[1m]))", "discriminator"),
                ],
            ),
        ],
    ),
    (
        "Versions and synchronisation",
        [
            (
                "Weight versions",
                "short",
                [
                    ("max(teamhoi_learner_version)", "policy"),
                    ("max(teamhoi_discriminator_version)", "discriminator"),
                    # The two series carry different job/instance labels: aggregate before subtracting.
                    ("max(teamhoi_learner_version) - max(teamhoi_discriminator_version)", "discriminator lag (rounds)"),
                ],
            ),
            (
                "Update time p50 / p95",
                "s",
                [
                    (
                        "histogram_quantile(0.5, sum by (le) (rate(teamhoi_learner_update_seconds_bucket[5m])))",
                        "PPO p50",
                    ),
                    (
                        "histogram_quantile(0.95, sum by (le) (rate(teamhoi_learner_update_seconds_bucket[5m])))",
                        "PPO p95",
                    ),
                    (
                        "histogram_quantile(0.5, sum by (le) (rate(teamhoi_discriminator_update_seconds_bucket[5m])))",
                        "discriminator p50",
                    ),
                    (
                        "histogram_quantile(0.95, sum by (le) (rate(teamhoi_discriminator_update_seconds_bucket[5m])))",
                        "discriminator p95",
                    ),
                ],
            ),
            (
                "Actor wait for weights p95 by node",
                "s",
                [
                    (
                        "histogram_quantile(0.95, sum by (le, instance) (rate(teamhoi_actor_weight_wait_seconds_bucket[5m])))",
                        "{{instance}}",
                    ),
                ],
            ),
            (
                "Batch wait (stragglers) p95",
                "s",
                [
                    (
                        "histogram_quantile(0.95, sum by (le) (rate(teamhoi_learner_batch_wait_seconds_bucket[5m])))",
                        "learner",
                    ),
                ],
            ),
            (
                "Registered actors",
                "short",
                [
                    ("max(teamhoi_learner_registered_actors)", "learner"),
                    ("max(teamhoi_discriminator_registered_actors)", "discriminator"),
                ],
            ),
        ],
    ),
    (
        "Chunk intake",
        [
            (
                "Chunks/s by outcome",
                "ops",
                [("sum by (outcome) (rate(teamhoi_learner_chunks_total[1m]))", "{{outcome}}")],
            ),
            (
                "Refused chunks by field",
                "short",
                [("sum by (field) (increase(teamhoi_learner_invalid_chunks_total[5m]))", "{{field}}")],
            ),
            (
                "Dropped fraction",
                "percentunit",
                [
                    (
                        'sum(rate(teamhoi_learner_chunks_total{outcome!="accepted"}[5m])) / sum(rate(teamhoi_learner_chunks_total[5m]))',
                        "not accepted",
                    )
                ],
            ),
            ("Actor timeouts", "short", [("sum(increase(teamhoi_learner_actor_timeouts_total[15m]))", "deregistered")]),
        ],
    ),
    (
        "Learning",
        [
            # reward/r_<term> only (method section 5's terms); the totals have their own panel
            (
                "Task reward terms (reward/r_<term>)",
                "short",
                [('teamhoi_learner_update_stat{stat=~"reward/r_.*"}', "{{stat}}")],
            ),
            (
                "Rewards: task, style, combined",
                "short",
                [('teamhoi_learner_update_stat{stat=~"reward/(task|style|combined)"}', "{{stat}}")],
            ),
            (
                "PPO losses",
                "short",
                [
                    (
                        'teamhoi_learner_update_stat{stat=~"ppo/(policy_loss|value_loss|bounds_loss|approx_kl)"}',
                        "{{stat}}",
                    )
                ],
            ),
            (
                "Advantage std per team size (after normalisation)",
                "short",
                [('teamhoi_learner_update_stat{stat=~"ppo/advantage_std_after/.*"}', "{{stat}}")],
            ),
            (
                "Discriminator accuracies",
                "percentunit",
                [('teamhoi_discriminator_update_stat{stat=~"disc/.*accuracy.*"}', "{{stat}}")],
            ),
        ],
    ),
]


# Dashboard variables (a multi-value pick, "All" = every value): `run` (the run folder's name,
# a target label: services/run/launcher.py PrometheusTargets, deploy/prometheus), `job`
# (teamhoi-learner / -discriminator / -actor) and `instance` (host:port of one service, or of
# one node's actors).
VARIABLES = (
    ("run", 'label_values(up{job=~"teamhoi-.*"}, run)'),
    ("job", 'label_values(up{job=~"teamhoi-.*", run=~"$run"}, job)'),
    ("instance", 'label_values(up{job=~"teamhoi-.*", run=~"$run", job=~"$job"}, instance)'),
)
SELECTOR = ", ".join(f'{name}=~"${name}"' for name, _ in VARIABLES)
# every metric selector of a query: a TeamHOI metric or `up`, with its label matchers if any
_METRIC = re.compile(r"\b(teamhoi_[a-z_]+|up)\b(\{[^}]*\})?")


def with_variables(expr: str) -> str:
    """`expr` with the variables' matchers added to every metric selector, e.g.
    `teamhoi_learner_version` -> `teamhoi_learner_version{run=~"$run", job=~"$job", instance=~"$instance"}`."""

    def add(m: re.Match) -> str:
        inner = (m.group(2) or "{}")[1:-1].strip()
        return m.group(1) + "{" + (inner + ", " if inner else "") + SELECTOR + "}"

    return _METRIC.sub(add, expr)


def _variable(name: str, query: str) -> dict:
    return {
        "name": name,
        "label": name,
        "type": "query",
        "datasource": DATASOURCE,
        "definition": query,
        "query": {"query": query, "refId": f"{name}-values"},
        "refresh": 2,
        "includeAll": True,
        "multi": True,
        "allValue": ".*",
        "current": {"text": ["All"], "value": ["$__all"]},
        "sort": 1,
    }


def build() -> dict:
    panels, y, pid = [], 0, 1
    for row_title, row_panels in ROWS:
        panels.append(
            {
                "type": "row",
                "title": row_title,
                "id": pid,
                "collapsed": False,
                "gridPos": {"h": 1, "w": 24, "x": 0, "y": y},
            }
        )
        pid, y = pid + 1, y + 1
        width = 24 // len(row_panels)
        for i, (title, unit, queries) in enumerate(row_panels):
            defaults = {"unit": unit}
            if unit == "percentunit":  # rates and accuracies: the axis spans 0-100 %, whatever the data
                defaults |= {"min": 0, "max": 1}
            panels.append(
                {
                    "type": "timeseries",
                    "title": title,
                    "id": pid,
                    "datasource": DATASOURCE,
                    "gridPos": {"h": 8, "w": width, "x": i * width, "y": y},
                    "fieldConfig": {"defaults": defaults, "overrides": []},
                    "targets": [
                        {
                            "refId": chr(65 + k),
                            "datasource": DATASOURCE,
                            "expr": with_variables(expr),
                            "legendFormat": legend,
                        }
                        for k, (expr, legend) in enumerate(queries)
                    ],
                }
            )
            pid += 1
        y += 8
    return {
        "uid": "teamhoi-training",
        "title": "TeamHOI / Training",
        "schemaVersion": 39,
        "version": 1,
        "refresh": "10s",
        "time": {"from": "now-1h", "to": "now"},
        "tags": ["teamhoi"],
        "templating": {"list": [_variable(name, q) for name, q in VARIABLES]},
        "panels": panels,
    }


def main() -> None:
    out = Path(__file__).parent / "dashboards" / "teamhoi-training.json"
    out.write_text(json.dumps(build(), indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
