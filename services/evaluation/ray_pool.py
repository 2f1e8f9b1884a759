"""Evaluation shards (teamhoi.evaluation.shards) on a pool of Ray workers.

Each worker is a Ray actor, i.e. its own process, that builds the run's policies once from
their PolicySpec and then runs shards one at a time, each in its own fresh environments. The
driver keeps every worker busy with the next planned shard and hands each result to
`on_result` as it arrives (progress, export files); the caller merges the results with
`teamhoi.evaluation.shards.merge`, which proves that every shard came back exactly once.

A worker that dies (node lost, out of memory) is replaced and its shard given again, up to
`max_retries` times per shard: a shard is deterministic, so a rerun gives the same episodes,
and a shard counts only once it has come back. Local Ray (`address` None) starts a private
instance with one CPU per worker; `address` joins a running cluster ("auto", or host:port),
whose nodes must be able to read the checkpoint paths.
"""

from __future__ import annotations

import logging
import os
import socket
from collections import deque
from collections.abc import Callable
from pathlib import Path

import ray
import torch
from ray.exceptions import RayActorError

from teamhoi.evaluation.policy import PolicySpec
from teamhoi.evaluation.shards import EnvChoice, Shard, ShardResult, run_shard

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parents[2]


class EvalWorker:
    """One evaluation process: the run's policies, built once, and `run(shard)`."""

    def __init__(self, name: str, specs: list[PolicySpec], envs: list[EnvChoice], torch_threads: int = 1):
        torch.set_num_threads(int(torch_threads))
        self.name = name
        self.envs = envs
        self.policies = [s.build() for s in specs]

    def run(self, shard: Shard) -> ShardResult:
        return run_shard(self.policies[shard.policy], shard, self.envs[shard.policy], worker=self.name)

    def node(self) -> str:
        return f"{self.name}@{socket.gethostname()}:{os.getpid()}"


def run_on_ray(
    plan: list[Shard],
    specs: list[PolicySpec],
    envs: list[EnvChoice],
    workers: int,
    address: str | None = None,
    torch_threads: int = 1,
    max_retries: int = 2,
    on_result: Callable[[ShardResult], None] | None = None,
) -> list[ShardResult]:
    """Run every shard of `plan` on `workers` Ray workers; results in arrival order."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    started = False
    if not ray.is_initialized():
        # local workers inherit this environment: make the repo importable in them
        paths = [str(REPO_ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
        os.environ["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(paths))
        kwargs = dict(include_dashboard=False, logging_level=logging.WARNING)
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=workers, **kwargs)
        started = True
    env_vars = {"OMP_NUM_THREADS": str(torch_threads), "MKL_NUM_THREADS": str(torch_threads)}
    cls = ray.remote(num_cpus=1, max_restarts=0, runtime_env={"env_vars": env_vars})(EvalWorker)
    serial = [0]

    actors: list = []

    def new_worker():
        serial[0] += 1
        actors.append(cls.remote(f"worker-{serial[0]}", specs, envs, torch_threads))
        return actors[-1]

    for _ in range(max(1, min(workers, len(plan)))):
        new_worker()
    queue: deque[Shard] = deque(plan)
    tries: dict[tuple, int] = {}
    pending: dict = {}  # ObjectRef -> (actor, shard)
    results: list[ShardResult] = []

    def submit(actor) -> None:
        if queue:
            shard = queue.popleft()
            pending[actor.run.remote(shard)] = (actor, shard)

    ok = False
    try:
        for a in list(actors):
            submit(a)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            ref = ready[0]
            actor, shard = pending.pop(ref)
            try:
                result = ray.get(ref)
            except RayActorError as e:
                n = tries[shard.key] = tries.get(shard.key, 0) + 1
                if n > max_retries:
                    raise RuntimeError(f"evaluation shard {shard.key} failed {n} times on dying workers: {e}") from e
                log.warning(
                    "evaluation worker died running shard %s (%s); starting a new worker and running the "
                    "shard again (try %d of %d)",
                    shard.key,
                    type(e).__name__,
                    n + 1,
                    max_retries + 1,
                )
                ray.kill(actor, no_restart=True)
                actor = new_worker()
                queue.appendleft(shard)
                submit(actor)
                continue
            results.append(result)
            if on_result is not None:
                on_result(result)
            submit(actor)
        ok = True
    finally:
        if not ok:  # also ends shards still running after an error
            for a in actors:
                ray.kill(a, no_restart=True)
        actors.clear()  # after a complete run the dropped handles let the workers exit by themselves
        if started:
            ray.shutdown()
    return results
