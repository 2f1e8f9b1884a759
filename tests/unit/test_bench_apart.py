"""The benchmarks are experiments about the product, kept apart from it (issue 34): every
`teamhoi bench` subcommand is a module of teamhoi.bench, and nothing of the product (teamhoi
outside teamhoi.bench, services) imports from there, apart from the `bench` command, which
only builds the subcommands and dispatches."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

from teamhoi.bench import BENCHMARKS

REPO = Path(__file__).resolve().parents[2]
DISPATCHER = REPO / "teamhoi" / "commands" / "bench.py"


def _imported_modules(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return names


def test_every_benchmark_is_a_module_of_the_bench_package():
    for name, (module, help_text) in BENCHMARKS.items():
        mod = importlib.import_module(f"teamhoi.bench.{module}")
        assert callable(mod.add_arguments) and callable(mod.run) and help_text, name
    listed = {m for m, _ in BENCHMARKS.values()} | {"flops"}  # flops: the learner benchmark's FLOP counts
    assert {p.stem for p in (REPO / "teamhoi" / "bench").glob("*.py")} - {"__init__"} == listed


def test_the_product_imports_nothing_from_the_benchmarks():
    product = [
        p
        for root in ("teamhoi", "services")
        for p in (REPO / root).rglob("*.py")
        if "bench" not in p.relative_to(REPO).parts[:2] and p != DISPATCHER and "proto_gen" not in p.parts
    ]
    assert len(product) > 50
    offenders = {
        str(p.relative_to(REPO)): sorted(m for m in _imported_modules(p) if m.startswith("teamhoi.bench"))
        for p in product
    }
    assert {k: v for k, v in offenders.items() if v} == {}
    assert any(m.startswith("teamhoi.bench") for m in _imported_modules(DISPATCHER))
