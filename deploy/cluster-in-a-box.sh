#!/usr/bin/env bash
# The compose cluster as separate hosts on this machine, no Docker needed (root, Linux):
#   bash deploy/cluster-in-a-box.sh [--kill-worker]
# One network namespace per docker-compose.yml service (redis, ray-head, 2 x ray-worker,
# learner, discriminator, launcher, prometheus) on a private bridge that this script
# creates and deletes; each runs its compose command line (deploy/cluster_box.py reads
# docker-compose.yml). A short training runs to its end, then a real Prometheus is asked for
# every panel query of the provisioned Grafana dashboards. Last line:
#   cluster: nodes=N actors=A iterations=I panels with data=P/Q
# Exit 0 only when every step worked, nodes >= 2 and P = Q. Everything it started is removed
# on exit, failure and Ctrl-C.
#
# --kill-worker: SIGKILL every process of ray-worker-1 after iteration 2; the run must
# still end, its actor restarted by Ray on ray-worker-2.
#
# TEAMHOI_LEARNER_FOLLOWERS=N / TEAMHOI_DISCRIMINATOR_FOLLOWERS=N: N learner-replica /
# discriminator-replica hosts more, the followers of the learner groups (docs/services.md).
#
# Figures: the compose variables, small by default here (set them to change the run).
set -euo pipefail
cd "$(dirname "$0")/.."

KILL=""
for a in "$@"; do
  case "$a" in
    --kill-worker) KILL="--kill-worker" ;;
    *) echo "usage: bash deploy/cluster-in-a-box.sh [--kill-worker]" >&2; exit 2 ;;
  esac
done
if [ "$(id -u)" != "0" ]; then echo "cluster-in-a-box: needs root (ip netns)" >&2; exit 2; fi
for tool in ip redis-server prometheus; do
  command -v "$tool" >/dev/null || { echo "cluster-in-a-box: $tool missing (bash scripts/setup.sh)" >&2; exit 2; }
done
[ -x .venv/bin/python ] || { echo "cluster-in-a-box: no .venv (bash scripts/setup.sh)" >&2; exit 2; }

export TEAMHOI_PRESET="${TEAMHOI_PRESET:-smoke}"
export TEAMHOI_TORCH_THREADS="${TEAMHOI_TORCH_THREADS:-1}"
export TEAMHOI_ACTOR_TIMEOUT_S="${TEAMHOI_ACTOR_TIMEOUT_S:-60}"
export TEAMHOI_CLUSTER_SETTLE_S="${TEAMHOI_CLUSTER_SETTLE_S:-5}"
export TEAMHOI_LOG_LEVEL="${TEAMHOI_LOG_LEVEL:-WARNING}"
if [ -n "$KILL" ]; then
  # Each worker offers room for a second actor, so the killed worker's actor has a place to go.
  # 120 iterations: the kill waits until Prometheus has scraped the victim's actor (file_sd
  # refresh + a 5 s scrape), and a smoke iteration takes ~0.3 s on a quiet 2-core machine.
  export TEAMHOI_ITERATIONS="${TEAMHOI_ITERATIONS:-120}"
  export TEAMHOI_WORKER_CPUS="${TEAMHOI_WORKER_CPUS:-2}"
  export TEAMHOI_NUM_ACTORS="${TEAMHOI_NUM_ACTORS:-2}"
else
  # Actor count from the cluster: 2 workers x 1 CPU = 2 actors. 60 iterations (~20 s on a quiet
  # machine): Prometheus must scrape each actor at least once DURING training (file_sd refresh
  # 10 s + a 5 s scrape), or its histograms have no increase and their quantiles are NaN.
  export TEAMHOI_ITERATIONS="${TEAMHOI_ITERATIONS:-60}"
  export TEAMHOI_WORKER_CPUS="${TEAMHOI_WORKER_CPUS:-1}"
fi

PREFIX="thb$(( $$ % 100000 ))"
WORK="$(mktemp -d /var/tmp/teamhoi-box.XXXXXX)"  # not under /tmp: each host gets its own /tmp
STATUS=1
cleanup() {
  .venv/bin/python deploy/cluster_box.py cleanup "$PREFIX" >/dev/null 2>&1 || true
  if [ "$STATUS" = "0" ] || [ -n "${TEAMHOI_BOX_DISCARD:-}" ]; then
    rm -rf "$WORK"
  else
    echo "cluster-in-a-box: logs of every host kept in $WORK/h/*/log.txt (Ray's in $WORK/h/*/ray)" >&2
  fi
}
trap cleanup EXIT
trap 'exit 130' INT TERM

.venv/bin/python deploy/cluster_box.py run --prefix "$PREFIX" --workdir "$WORK" $KILL
STATUS=0
