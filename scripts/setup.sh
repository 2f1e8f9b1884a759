#!/usr/bin/env bash
# Sets up a fresh machine for TeamHOI: system packages (when run as root with apt-get),
# a virtual environment in .venv with the pinned Python packages, and the generated
# gRPC/protobuf modules. Safe to run again; it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

# prometheus: promtool (tests/unit/test_deploy_tools.py, the dashboard's queries); iproute2: the
# two-namespace learner-group test (tests/integration/test_learner_group_nodes.py)
APT_PACKAGES="redis-server libosmesa6 libgl1 libegl1 ffmpeg prometheus iproute2"
if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = "0" ]; then
  missing=""
  for p in $APT_PACKAGES; do
    dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"
  done
  if [ -n "$missing" ]; then
    echo "setup: apt-get install$missing"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing >/dev/null
  fi
else
  echo "setup: not root or no apt-get; make sure these are installed: $APT_PACKAGES"
fi

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
# Every transitive pin first (the same lock as deploy/Dockerfile), then the project itself.
.venv/bin/python -m pip install -q -r deploy/requirements.lock -r deploy/requirements-test.lock
.venv/bin/python -m pip install -q -e ".[test]"
.venv/bin/python -m services.wire.build_proto
echo "setup: done (.venv ready)"
