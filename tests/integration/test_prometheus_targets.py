"""<run>/prometheus_targets.json follows the actors' node endpoints as they come and go (real
Ray actors): a slowly starting one appears once it answers, a killed one drops out, an actor
that answers port 0 (not its node's leader) is no target."""

from __future__ import annotations

import json
import time
from types import SimpleNamespace

import pytest

from services.run.launcher import PrometheusTargets

pytestmark = pytest.mark.integration


def _targets(path):
    if not path.exists():
        return []
    return [t for g in json.loads(path.read_text()) if g["labels"]["job"] == "teamhoi-actor" for t in g["targets"]]


def _tick_until(keeper, path, want, timeout_s=30.0):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        keeper.tick()
        if _targets(path) == want:
            return
        time.sleep(0.05)
    raise AssertionError(f"targets {_targets(path)} != {want}")


def test_targets_follow_actors_that_start_slowly_and_die(tmp_path):
    import ray

    class FakeActor:  # defined here: Ray ships it by value (the test module is not importable in workers)
        """Stands in for a RolloutWorker's status() only; Ray, the files and the timing are real."""

        def __init__(self, port: int, delay_s: float):
            self.port, self.delay_s = port, delay_s

        def status(self):
            time.sleep(self.delay_s)
            self.delay_s = 0.0
            return {"metrics_host": "10.0.0.1", "metrics_port": self.port}

    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    try:
        cls = ray.remote(num_cpus=0, max_concurrency=2)(FakeActor)
        fast, slow = cls.remote(9001, 0.0), cls.remote(9002, 4.0)
        # an actor that does not serve its node's endpoint (services/wire/node_metrics.py)
        # answers port 0: never a target
        follower = cls.remote(0, 0.0)
        run = SimpleNamespace(
            actors=[fast, slow, follower],
            service_targets=lambda: [{"targets": ["learner:9101"], "labels": {"job": "teamhoi-learner"}}],
        )
        path = tmp_path / "prometheus_targets.json"
        keeper = PrometheusTargets(run, path, period_s=0.2, answer_s=0.5)
        _tick_until(keeper, path, ["10.0.0.1:9001"])  # the slow one has not answered yet
        assert json.loads(path.read_text())[0] == {
            "targets": ["learner:9101"],
            "labels": {"job": "teamhoi-learner", "run": tmp_path.name},
        }
        _tick_until(keeper, path, ["10.0.0.1:9001", "10.0.0.1:9002"])
        # every group names its run (the folder of the file): the dashboard's `run` variable
        assert {g["labels"]["run"] for g in json.loads(path.read_text())} == {tmp_path.name}
        ray.kill(fast, no_restart=True)
        _tick_until(keeper, path, ["10.0.0.1:9002"])
        writes = keeper.writes
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:  # the same answers again: no rewrite
            keeper.tick()
            time.sleep(0.05)
        assert keeper.writes == writes and _targets(path) == ["10.0.0.1:9002"]
    finally:
        ray.shutdown()
