#!/usr/bin/env bash
# Regenerates deploy/requirements.lock (runtime) and deploy/requirements-test.lock (the
# [test] extras) from the set-up .venv: the versions are the venv's (pip freeze), the split
# is pip's resolution of the runtime dependencies of pyproject.toml (a dry run).
set -euo pipefail
cd "$(dirname "$0")/.."
report="$(mktemp)"
trap 'rm -f "$report"' EXIT
.venv/bin/pip install --quiet --dry-run --ignore-installed --report "$report" . 2>&1 | { grep -v "is ignored: it is neither" || true; } >&2
.venv/bin/python - "$report" <<'PY'
import json, re, subprocess, sys
from pathlib import Path

def norm(name): return re.sub(r"[-_.]+", "-", name).lower()

runtime = {norm(i["metadata"]["name"]) for i in json.load(open(sys.argv[1]))["install"]} - {"teamhoi"}
frozen = subprocess.run([".venv/bin/pip", "freeze", "--all", "--exclude-editable"], check=True,
                        capture_output=True, text=True).stdout.split()
pins = {}
for line in frozen:
    name, _, version = line.partition("==")
    pins[norm(name)] = f"{name}=={version.split('+')[0]}"  # torch 2.13.0+cpu -> ==2.13.0, see the header
missing = runtime - set(pins)
if missing:
    sys.exit(f"make_lock: not installed in .venv: {sorted(missing)} (bash scripts/setup.sh first)")
for path, names in (("deploy/requirements.lock", runtime), ("deploy/requirements-test.lock", set(pins) - runtime - {"pip"})):
    lines = Path(path).read_text().splitlines()
    header = [l for l in lines if l.startswith("#")]
    # Pins with an environment marker (async-timeout for Python < 3.11.3) are not in this
    # venv's freeze when its Python is newer: kept as written.
    marked = {norm(l.split("==")[0].strip()): l for l in lines if ";" in l and not l.startswith("#")}
    rows = [pins[n] for n in names if n not in marked] + list(marked.values())
    Path(path).write_text("\n".join(header + sorted(rows, key=str.lower)) + "\n")
    print(f"make_lock: {path}: {len(names)} pins")
PY
