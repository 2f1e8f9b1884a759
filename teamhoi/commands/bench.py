"""`teamhoi bench NAME`: each benchmark lives in its own module `teamhoi.commands.bench_<name>`.

Each benchmark module defines `add_arguments(parser)` and `run(args) -> int`, prints its
figures as a table and ends with one summary line (named in its issue).
"""

from __future__ import annotations

import argparse
import importlib

BENCHMARKS: dict[str, tuple[str, str]] = {
    "env": ("bench_env", "environment step vs raw mj_step, agent-steps/s per team size"),
    "fanout": ("bench_fanout", "Redis egress, peak memory and clients per weight version, N actors on M nodes"),
    "ingest": ("bench_ingest", "learner + discriminator service CPU per agent-step and p99 Submit, fake actors"),
    "learner": ("bench_learner", "PPO + discriminator update samples/s (CPU, and CUDA when present)"),
    "mover-carry": ("bench_mover_carry", "learning test: the curriculum on movers, carry SR on the paper's grid "
                                         "(issue 35)"),
    "mover-formation": ("bench_mover", "learning test: formation reward with mover bodies, n = 2..6 and zero-shot 8"),
    "pipeline": ("bench_pipeline", "local distributed mode vs single-process trainer, agent-steps/s"),
    "rllib": ("bench_rllib", "this project's sampler vs stock RLlib MultiAgentEnvRunners, agent-steps/s"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    for name, (module, help_text) in BENCHMARKS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        mod = importlib.import_module(f"teamhoi.commands.{module}")
        mod.add_arguments(p)
        p.set_defaults(_bench_run=mod.run)


def run(args: argparse.Namespace) -> int:
    return int(args._bench_run(args) or 0)
