#!/usr/bin/env bash
# Formatter, linter and type checker over the whole tree, as configured in pyproject.toml
# ([tool.ruff], [tool.mypy]); exits non-zero on any finding. .ci/run runs it before the tests.
# To apply what the formatter and the linter can fix themselves:
#   .venv/bin/ruff format . && .venv/bin/ruff check --fix .
set -uo pipefail
cd "$(dirname "$0")/.."
# LINT_BIN: where ruff and mypy are, when not in .venv; mypy reads the packages of .venv either way
bin=${LINT_BIN:-.venv/bin}
for tool in ruff mypy; do
  if [ ! -x "$bin/$tool" ]; then
    echo "lint: $bin/$tool is missing; run bash scripts/setup.sh (it installs the pinned [test] extras)" >&2
    exit 2
  fi
done
rc=0
echo "lint: ruff format --check"
"$bin/ruff" format --check . || rc=1
echo "lint: ruff check"
"$bin/ruff" check . || rc=1
echo "lint: mypy"
"$bin/mypy" --python-executable .venv/bin/python || rc=1
if [ "$rc" -ne 0 ]; then
  echo "lint: findings above (exit 1)" >&2
fi
exit "$rc"
