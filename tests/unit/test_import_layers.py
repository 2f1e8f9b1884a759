"""The import layers of `teamhoi` and `services` (docs/INTERFACES.md "Layering").

Every module of the two packages belongs to one layer of `LAYERS` (the longest matching
prefix wins), imports only modules of its own layer or of lower ones, and no modules import
each other in a cycle. An import inside a function counts as much as one at the top: a
deferred import hides a dependency, it does not remove it. The generated protobuf modules
(services/wire/proto_gen) are not ours and are left out.

A module or package that no prefix covers fails the test: a new top-level module or package
is placed in the table when it is added (where it sits is the decision this test records).
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
ROOTS = ("teamhoi", "services")
GENERATED = ("services.wire.proto_gen",)

# Lowest first; a module may import its own layer and the layers before it.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    # leaves: no project imports but each other
    ("base", ("teamhoi", "teamhoi.errors", "teamhoi.rotations", "teamhoi.constants", "teamhoi.schema")),
    ("sim", ("teamhoi.sim",)),
    ("motion", ("teamhoi.motion",)),
    ("task", ("teamhoi.task",)),
    ("nn", ("teamhoi.nn",)),
    # the sections teamhoi.config composes (torch-free schema modules of rl)
    (
        "config sections",
        ("teamhoi.rl.ppo_config", "teamhoi.rl.amp_config", "teamhoi.rl.group_config", "teamhoi.rl.schedule"),
    ),
    ("config", ("teamhoi.config",)),
    ("rl", ("teamhoi.rl",)),
    ("train", ("teamhoi.train",)),
    ("evaluation", ("teamhoi.evaluation",)),
    ("integrations", ("teamhoi.integrations",)),
    # services, by role (docs/INTERFACES.md): nothing below the hosts imports a host
    ("services package", ("services",)),
    ("wire", ("services.wire",)),
    ("weights", ("services.weights",)),
    ("update", ("services.update",)),
    ("hosts", ("services.actor", "services.learner", "services.discriminator", "services.evaluation")),
    ("run", ("services.run",)),
    # `python -m services.learner|discriminator`: the process entry points run services.run.serve
    ("entry points", ("services.learner.__main__", "services.discriminator.__main__")),
    # the command line and, beside it, the benchmarks it dispatches to (experiments about the
    # product: nothing below imports them, tests/unit/test_bench_apart.py)
    ("commands", ("teamhoi.commands", "teamhoi.cli", "teamhoi.bench")),
]
# Hosts are one layer but independent: none imports another.
INDEPENDENT = ("services.actor", "services.learner", "services.discriminator", "services.evaluation")


def _module_files() -> dict[str, Path]:
    out = {}
    for root in ROOTS:
        for path in sorted((REPO / root).rglob("*.py")):
            parts = path.relative_to(REPO).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            if not any(name == g or name.startswith(g + ".") for g in GENERATED):
                out[name] = path
    return out


def _resolve(name: str, modules: set[str]) -> str | None:
    """The project module an imported dotted name lives in (longest known prefix)."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def import_graph() -> dict[str, set[str]]:
    files = _module_files()
    modules = set(files)
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for mod, path in files.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join(anchor + ([base] if base else []))
                # `from pkg import mod` imports pkg.mod; `from mod import name` imports mod
                names = [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            for name in names:
                target = _resolve(name, modules)
                if target is not None and target != mod:
                    graph[mod].add(target)
    return graph


def layer_of(mod: str) -> int | None:
    best, length = None, -1
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (mod == p or mod.startswith(p + ".")) and len(p) > length:
                best, length = i, len(p)
    return best


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    comp.append(m)
                    if m == node:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def _host(mod: str) -> str | None:
    return next((h for h in INDEPENDENT if mod == h or mod.startswith(h + ".")), None)


def check() -> tuple[list[str], list[list[str]], list[str], int]:
    graph = import_graph()
    unplaced = sorted(m for m in graph if layer_of(m) is None)
    upward = []
    for mod in sorted(graph):
        for target in sorted(graph[mod]):
            lm, lt = layer_of(mod), layer_of(target)
            if lm is None or lt is None:
                continue
            if lt > lm:
                upward.append(f"{mod} ({LAYERS[lm][0]}) imports {target} ({LAYERS[lt][0]})")
            elif _host(mod) and _host(target) and _host(mod) != _host(target) and lt == lm:
                upward.append(f"{mod} imports {target}: the hosts do not import each other")
    return unplaced, _cycles(graph), upward, len(graph)


def test_every_module_is_placed_and_imports_only_downward_without_cycles():
    unplaced, cycles, upward, n = check()
    print(f"imports: cycles={len(cycles)} upward={len(upward)} modules={n}")
    assert not unplaced, f"modules in no layer of LAYERS (place them): {unplaced}"
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)
    assert not upward, "imports against the layers:\n" + "\n".join(upward)


def test_the_checker_sees_function_level_relative_and_from_package_imports(tmp_path, monkeypatch):
    """The graph is what the checks stand on: an import inside a function, a relative one and
    `from package import module` are all edges (a checker that missed them would pass)."""
    pkg = tmp_path / "teamhoi"
    (pkg / "sim").mkdir(parents=True)
    (tmp_path / "services").mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "sim" / "__init__.py").write_text("")
    (pkg / "sim" / "a.py").write_text("def f():\n    from teamhoi.cli import main\n")
    (pkg / "sim" / "b.py").write_text("from . import a\n")
    (pkg / "cli.py").write_text("from teamhoi.sim import b\n")
    (tmp_path / "services" / "__init__.py").write_text("")
    monkeypatch.setitem(globals(), "REPO", tmp_path)
    graph = import_graph()
    assert graph["teamhoi.sim.a"] == {"teamhoi.cli"}
    assert graph["teamhoi.sim.b"] == {"teamhoi.sim.a"}
    assert graph["teamhoi.cli"] == {"teamhoi.sim.b"}
    unplaced, cycles, upward, n = check()
    assert cycles == [["teamhoi.cli", "teamhoi.sim.a", "teamhoi.sim.b"]]
    assert upward == ["teamhoi.sim.a (sim) imports teamhoi.cli (commands)"] and not unplaced and n == 6
