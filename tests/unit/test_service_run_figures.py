"""The run figures a cluster's processes share come from one environment (settings.RUN_ENV),
and `teamhoi status` prints a service's state from its Status answers."""

from __future__ import annotations

import json

import pytest

from services.wire.proto import service_pb2
from services.wire.settings import ServiceSettings, num_actors_from_env, run_overrides_from_env


def test_run_overrides_from_env_skip_empty_values():
    env = {"TEAMHOI_ITERATIONS": "12", "TEAMHOI_NUM_ACTORS": "", "TEAMHOI_DEVICE": "auto"}
    assert run_overrides_from_env(env) == ["train.iterations=12", "train.device=auto"]
    from teamhoi.config import load_config

    cfg = load_config("smoke", None, run_overrides_from_env(env))
    assert cfg.iterations == 12 and cfg.device == "auto"


def test_num_actors_from_env():
    assert num_actors_from_env({}) is None and num_actors_from_env({"TEAMHOI_NUM_ACTORS": " "}) is None
    assert num_actors_from_env({"TEAMHOI_NUM_ACTORS": "4"}) == 4
    with pytest.raises(ValueError, match="TEAMHOI_NUM_ACTORS"):
        num_actors_from_env({"TEAMHOI_NUM_ACTORS": "two"})


def test_actor_cpus_and_settle_time_from_env():
    s = ServiceSettings.from_env(environ={"TEAMHOI_ACTOR_NUM_CPUS": "0.5", "TEAMHOI_CLUSTER_SETTLE_S": "3"})
    assert s.actor_num_cpus == 0.5 and s.cluster_settle_s == 3.0
    with pytest.raises(ValueError, match="actor_num_cpus"):
        ServiceSettings.from_env(environ={"TEAMHOI_ACTOR_NUM_CPUS": "0"})


def test_status_lines_from_two_answers():
    from teamhoi.commands.status import describe

    first = service_pb2.ServiceStatus(service="learner", version=3, updates=3, samples=300, healthy=True)
    second = service_pb2.ServiceStatus(
        service="learner",
        version=5,
        updates=5,
        samples=700,
        registered_actors=2,
        healthy=True,
        metrics_port=9101,
        registered_groups=["actor-0/n1/square", "actor-0/n2/square", "actor-1/n1/square"],
        stats_json=json.dumps({"ppo/policy_loss": 0.125, "success_rate": 0.5}),
    )
    lines = describe("learner", "learner:50051", first, second, dt=2.0, max_stats=5)
    assert lines[0].startswith(
        "learner learner:50051: healthy, version 5, updates 5 (60.0/min), samples 700 (200.0/s over 2.0 s)"
    )
    assert "actors registered 2" in lines[1]
    assert lines[2] == "  groups: actor-0: n1/square, n2/square; actor-1: n1/square"
    assert lines[3] == "  last update: ppo/policy_loss 0.125 | success_rate 0.5"
    failed = service_pb2.ServiceStatus(healthy=False, error="RuntimeError('boom')")
    assert "FAILED: RuntimeError('boom')" in describe("learner", "x:1", first, failed, 1.0, 0)[0]
