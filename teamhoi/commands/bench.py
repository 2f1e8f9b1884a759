"""`teamhoi bench NAME`: parses the subcommand and dispatches to its benchmark in
`teamhoi.bench` (the experiments live there, apart from the product; `teamhoi.bench.BENCHMARKS`
is the list).
"""

from __future__ import annotations

import argparse
import importlib

from teamhoi.bench import BENCHMARKS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    for name, (module, help_text) in BENCHMARKS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        mod = importlib.import_module(f"teamhoi.bench.{module}")
        mod.add_arguments(p)
        p.set_defaults(_bench_run=mod.run)


def run(args: argparse.Namespace) -> int:
    return int(args._bench_run(args) or 0)
