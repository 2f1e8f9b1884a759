#!/usr/bin/env bash
# docker-compose.yml for real, on this Docker host: the images, the compose cluster, a short
# training to the launcher's exit 0, every Grafana panel query against the compose
# Prometheus, then everything removed again.
#
#   bash deploy/compose-check.sh [--chaos] [--chaos-every K] [--chaos-minutes M]
#
# What it needs it installs and starts when absent (deploy/engine.sh): Debian's docker.io,
# docker-compose and debootstrap (root + apt-get), a private dockerd with its data root under
# $TEAMHOI_DOCKER_SCRATCH (default /var/tmp); the images (deploy/images.sh, base stand-ins
# where no registry is reachable); the secrets (deploy/make-certs.sh into a scratch folder,
# owned by the containers' user TEAMHOI_UID:TEAMHOI_GID, 1000:1000 when run as root) and the
# run folder. Compose: `docker compose` (v2) when the client has it, else docker-compose 1.29
# with --compatibility (deploy.replicas); TEAMHOI_COMPOSE_V1=1 picks the latter.
# Grafana is behind its profile (no image can exist here); its dashboards' queries are asked
# of the compose Prometheus instead (deploy/compose_check.py).
#
# TEAMHOI_COMPOSE_LOGS=DIR keeps every container's whole log in DIR (written before the
# teardown; the launcher's includes its stall reports: what a round waits for, per actor).
#
# Teardown on success, failure and Ctrl-C (trap): `compose down -v` (containers, networks,
# volumes), then the dockerd it started and its whole data root, and the scratch folder.
# A daemon that was already running is kept, with its images.
#
# Last line: compose: containers=C iterations=I panels with data=P/Q image MB=S
#   (--chaos adds: kills=K redone updates=R)
# Exit 0 only when the run ended at the requested iterations and P = Q, and each
# learner-replica (TEAMHOI_LEARNER_FOLLOWERS, 1 unless set; 0: none) served its chunk ingress
# with the learner's certificate and took chunks from the actors itself; exit 3 (one line
# saying why) when no engine can be had here.
#
# --chaos: a run of at least M minutes (default 10: TEAMHOI_ITERATIONS sized for it unless
# set) with a `docker kill` of a random container among ray-worker, learner, discriminator,
# redis and the learner-group follower every K s (default 90: a learner restart with its
# group's re-forming takes 1-2 min on 2 loaded cores, and kills
# faster than that starve the run; the launcher then waits up to TEAMHOI_SERVICE_DOWN_TIMEOUT_S,
# 900 s here, for progress).
set -euo pipefail
cd "$(dirname "$0")/.."

CHAOS=""; EVERY=90; MINUTES=10
while [ $# -gt 0 ]; do
  case "$1" in
    --chaos) CHAOS=1 ;;
    --chaos-every) EVERY="$2"; shift ;;
    --chaos-minutes) MINUTES="$2"; shift ;;
    *) echo "usage: bash deploy/compose-check.sh [--chaos] [--chaos-every K] [--chaos-minutes M]" >&2; exit 2 ;;
  esac
  shift
done
PY="${PYTHON:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}"
"$PY" -c "import yaml" 2>/dev/null || { echo "compose-check: $PY lacks PyYAML (bash scripts/setup.sh)" >&2; exit 2; }
. deploy/engine.sh

mkdir -p "${TEAMHOI_DOCKER_SCRATCH:-/var/tmp}"
SCRATCH="$(mktemp -d "${TEAMHOI_DOCKER_SCRATCH:-/var/tmp}/thc.XXXXXX")"
PROJECT="teamhoi-check-$$"
COMPOSE=()
STATUS=1
cleanup() {
  # A second INT / TERM must not cut the teardown short: one that came while `down` ran left
  # the started dockerd and its data root behind (seen: TERM to the check's python, then to
  # its shell). The teardown is bounded (down -t 10, engine_stop's wait), so it is ignored.
  trap '' INT TERM
  if [ ${#COMPOSE[@]} -gt 0 ]; then
    "${COMPOSE[@]}" -p "$PROJECT" -f docker-compose.yml down -v --remove-orphans -t 10 >/dev/null 2>&1 || true
    left="$(docker ps -aq --filter "label=com.docker.compose.project=$PROJECT" 2>/dev/null | wc -l)"
    [ "$left" = "0" ] || echo "compose-check: $left containers of $PROJECT left after down" >&2
  fi
  engine_stop
  rm -rf "$SCRATCH"
  [ -n "$ENGINE_DIR" ] && [ -e "$ENGINE_DIR" ] && echo "compose-check: data root $ENGINE_DIR left behind" >&2
  echo "compose-check: torn down (project $PROJECT$( [ -n "${STARTED_ENGINE:-}" ] && echo ", the dockerd it started and its data root"))" >&2
  [ -s "$SCRATCH.line" ] && cat "$SCRATCH.line"
  rm -f "$SCRATCH.line"
}
trap cleanup EXIT
trap 'echo "compose-check: interrupted" >&2; exit 130' INT TERM

engine_ensure compose-check
[ -n "$ENGINE_PID" ] && STARTED_ENGINE=1
echo "compose-check: compose $COMPOSE_KIND (${COMPOSE[*]}: $("${COMPOSE[@]}" version --short 2>/dev/null || true))" >&2

bash deploy/images.sh --keep-engine
set -a; . deploy/images.env; set +a

# The containers' user: 1000:1000 when root runs this (a least-privilege uid, as the image's
# own), else the caller (then its files need no chown).
if [ "$(id -u)" = "0" ]; then
  export TEAMHOI_UID="${TEAMHOI_UID:-1000}" TEAMHOI_GID="${TEAMHOI_GID:-1000}"
else
  export TEAMHOI_UID="${TEAMHOI_UID:-$(id -u)}" TEAMHOI_GID="${TEAMHOI_GID:-$(id -g)}"
fi
export TEAMHOI_SECRETS="$SCRATCH/secrets" TEAMHOI_RUNS="$SCRATCH/runs"
bash deploy/make-certs.sh "$TEAMHOI_SECRETS" >&2
mkdir -p "$TEAMHOI_RUNS"
if [ "$(id -u)" = "0" ]; then chown -R "$TEAMHOI_UID:$TEAMHOI_GID" "$TEAMHOI_SECRETS" "$TEAMHOI_RUNS"; fi

# The run's figures (compose variables), small unless set. 60 smoke iterations: Prometheus
# scrapes each actor during training (file_sd refresh 10 s + a 5 s scrape), so the
# histograms' quantiles have data.
export TEAMHOI_PRESET="${TEAMHOI_PRESET:-smoke}"
export TEAMHOI_WORKER_CPUS="${TEAMHOI_WORKER_CPUS:-1}"
export TEAMHOI_TORCH_THREADS="${TEAMHOI_TORCH_THREADS:-1}"
export TEAMHOI_CLUSTER_SETTLE_S="${TEAMHOI_CLUSTER_SETTLE_S:-5}"
export TEAMHOI_FINAL_SCRAPE_S="${TEAMHOI_FINAL_SCRAPE_S:-20}"
# One learner-group follower (a learner-replica container): the group across containers and
# its chunk ingress, which compose_check.py requires to take chunks over TLS; 0: none.
export TEAMHOI_LEARNER_FOLLOWERS="${TEAMHOI_LEARNER_FOLLOWERS:-1}"
CHECK_ARGS=()
if [ -n "$CHAOS" ]; then
  export TEAMHOI_SERVICE_DOWN_TIMEOUT_S="${TEAMHOI_SERVICE_DOWN_TIMEOUT_S:-900}"
  # A smoke iteration takes ~1-3 s in these containers on 2 shared cores: enough for M minutes.
  export TEAMHOI_ITERATIONS="${TEAMHOI_ITERATIONS:-$(( MINUTES * 60 / 2 ))}"
  CHECK_ARGS=(--chaos --chaos-every "$EVERY" --timeout "$(( MINUTES * 60 * 4 + 1200 ))")
else
  export TEAMHOI_ITERATIONS="${TEAMHOI_ITERATIONS:-60}"
fi
# Prometheus on a free loopback port (another Prometheus may hold 9090 here).
TEAMHOI_PROMETHEUS_PORT="${TEAMHOI_PROMETHEUS_PORT:-$("$PY" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}"
export TEAMHOI_PROMETHEUS_PORT TEAMHOI_PUBLISH_HOST=127.0.0.1

"$PY" deploy/compose_check.py --compose "${COMPOSE[*]}" --project "$PROJECT" --line-file "$SCRATCH.line" \
  "${CHECK_ARGS[@]}"
STATUS=0
