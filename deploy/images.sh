#!/usr/bin/env bash
# Every image docker-compose.yml runs, built where no image registry can be reached (an
# air-gapped cluster, or a machine like the CI one):
#
#   bash deploy/images.sh            # then: docker compose --env-file deploy/images.env up ...
#
# 1. Base images: the names the project uses (python:3.11-slim-bookworm for deploy/Dockerfile,
#    redis:7 and prom/prometheus:v2.53.0 for compose) when present or pullable; otherwise
#    stand-ins from this host's Debian repository: `debootstrap --variant=minbase bookworm`
#    imported as teamhoi-base/debian:bookworm, then deploy/base/*.Dockerfile on it (Debian's
#    python3 3.11, redis-server 7.0, prometheus 2.42), tagged teamhoi-base/<name>.
#    deploy/images.env names the images compose should use (TEAMHOI_PYTHON_IMAGE,
#    TEAMHOI_REDIS_IMAGE, TEAMHOI_PROMETHEUS_IMAGE); compose reads it with --env-file.
# 2. A wheelhouse on the host, deploy/wheels, filled by the host's pip from
#    deploy/requirements.lock (`pip download --only-binary=:all:`): the same wheels as
#    scripts/setup.sh gets (pip's configuration here points at a CPU build of torch; for the
#    CPU build elsewhere set PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu). Lock
#    lines with an environment marker (async-timeout, for Python < 3.11.3 such as Debian's
#    3.11.2) are fetched too, whatever the host's Python.
# 3. teamhoi:latest from deploy/Dockerfile with PIP_NO_INDEX=1: every pip call of the build
#    reads the wheelhouse only, so the build needs no network for Python packages (apt in the
#    image's stage needs the Debian mirror, or a stand-in base that already has the packages).
#    The dependency layer depends on the lock and the wheelhouse only: a code change rebuilds
#    the last layers in seconds.
#
# The last line: `images: teamhoi:latest MB=S build s=B (bases: ...)`.
# Engine: the running Docker daemon, or one this script installs and starts (deploy/engine.sh)
# and stops again at its end; then the images go with it: use deploy/compose-check.sh, or
# start dockerd yourself, to keep them.
#
# Air-gapped: run this where the wheelhouse can be filled (or copy deploy/wheels in), then
#   for i in teamhoi:latest $(cut -d= -f2 deploy/images.env); do docker save "$i" | gzip > "${i//[:\/]/_}.tar.gz"; done
# and `docker load < FILE` each file on every host (one image per save/load).
set -euo pipefail
cd "$(dirname "$0")/.."
. deploy/engine.sh

KEEP_ENGINE=""
for a in "$@"; do
  case "$a" in
    --keep-engine) KEEP_ENGINE=1 ;;  # compose-check.sh: it stops the engine itself
    *) echo "usage: bash deploy/images.sh" >&2; exit 2 ;;
  esac
done
[ -n "$KEEP_ENGINE" ] || trap engine_stop EXIT
engine_ensure images
export DOCKER_BUILDKIT=0  # the classic builder: Debian's docker.io has no buildx

t_start=$(date +%s)
PY="${PYTHON:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}"
IMAGES_ENV=deploy/images.env
: > "$IMAGES_ENV.tmp"

have() { docker image inspect "$1" >/dev/null 2>&1; }
pull() { timeout "${TEAMHOI_PULL_TIMEOUT_S:-60}" docker pull -q "$1" >/dev/null 2>&1; }

# --- 1. base images -------------------------------------------------------------------
debian_base() {
  have teamhoi-base/debian:bookworm && return 0
  command -v debootstrap >/dev/null || {
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
      DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends debootstrap >/dev/null
    else
      echo "images: no base image can be pulled and debootstrap is missing (apt-get install debootstrap as root)" >&2
      exit 1
    fi
  }
  # The host's own mirror (deb822 sources or sources.list), so the stand-in sees what apt here sees.
  local mirror
  mirror="$(awk '/^URIs:/ {print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)"
  [ -n "$mirror" ] || mirror="$(awk '$1 == "deb" && $3 == "bookworm" {print $2; exit}' /etc/apt/sources.list 2>/dev/null || true)"
  mirror="${TEAMHOI_DEBIAN_MIRROR:-${mirror:-http://deb.debian.org/debian}}"
  local root t0
  root="$(mktemp -d "${TEAMHOI_DOCKER_SCRATCH:-/var/tmp}/rootfs.XXXXXX")"
  t0=$(date +%s)
  echo "images: debootstrap --variant=minbase bookworm from $mirror" >&2
  if ! debootstrap --variant=minbase bookworm "$root" "$mirror" >"$root.log" 2>&1; then
    tail -5 "$root.log" >&2; rm -rf "$root" "$root.log"; echo "images: debootstrap failed" >&2; exit 1
  fi
  # No package cache or lists in the image (the Dockerfiles update before they install).
  rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
  tar -C "$root" --numeric-owner -c . | docker import - teamhoi-base/debian:bookworm >/dev/null
  rm -rf "$root" "$root.log"
  echo "images: teamhoi-base/debian:bookworm in $(( $(date +%s) - t0 )) s" >&2
}

# base NAME VAR STANDIN DOCKERFILE: NAME when it is here or can be pulled, else STANDIN built
# from DOCKERFILE on the Debian stand-in; VAR=<the one to use> goes to deploy/images.env.
base() {
  local name="$1" var="$2" standin="$3" dockerfile="$4" t0
  if have "$name" || { [ -z "${TEAMHOI_STANDINS:-}" ] && pull "$name"; }; then
    echo "$var=$name" >> "$IMAGES_ENV.tmp"; echo "images: base $name" >&2; return 0
  fi
  if ! have "$standin"; then
    debian_base
    t0=$(date +%s)
    nice -n 19 docker build -q -t "$standin" -f "$dockerfile" deploy/base >/dev/null
    echo "images: base $standin (stand-in for $name) in $(( $(date +%s) - t0 )) s" >&2
  else
    echo "images: base $standin (stand-in for $name)" >&2
  fi
  echo "$var=$standin" >> "$IMAGES_ENV.tmp"
}
base python:3.11-slim-bookworm TEAMHOI_PYTHON_IMAGE teamhoi-base/python:3.11-bookworm deploy/base/python.Dockerfile
base redis:7 TEAMHOI_REDIS_IMAGE teamhoi-base/redis:7 deploy/base/redis.Dockerfile
base prom/prometheus:v2.53.0 TEAMHOI_PROMETHEUS_IMAGE teamhoi-base/prometheus:bookworm deploy/base/prometheus.Dockerfile
mv "$IMAGES_ENV.tmp" "$IMAGES_ENV"
PYTHON_IMAGE="$(sed -n 's/^TEAMHOI_PYTHON_IMAGE=//p' "$IMAGES_ENV")"

# --- 2. the wheelhouse ------------------------------------------------------------------
WHEELS=deploy/wheels
stamp="$(sha256sum deploy/requirements.lock | cut -c1-16)"
if [ "$(cat "$WHEELS/.lock-sha" 2>/dev/null)" != "$stamp" ]; then
  t0=$(date +%s)
  find "$WHEELS" -name '*.whl' -delete 2>/dev/null || true
  mkdir -p "$WHEELS"
  # Plain pins with their dependencies (the lock is complete, so nothing new comes in) ...
  grep -v '^#' deploy/requirements.lock | grep -v ';' > "$WHEELS/.plain.txt"
  "$PY" -m pip download -q --only-binary=:all: -d "$WHEELS" -r "$WHEELS/.plain.txt"
  # ... and the marker pins without their markers: the image's Python decides at install time.
  grep -v '^#' deploy/requirements.lock | grep ';' | cut -d';' -f1 | tr -d ' ' > "$WHEELS/.marked.txt"
  if [ -s "$WHEELS/.marked.txt" ]; then
    "$PY" -m pip download -q --only-binary=:all: --no-deps -d "$WHEELS" -r "$WHEELS/.marked.txt"
  fi
  rm -f "$WHEELS/.plain.txt" "$WHEELS/.marked.txt"
  echo "$stamp" > "$WHEELS/.lock-sha"
  echo "images: wheelhouse $WHEELS: $(ls "$WHEELS"/*.whl | wc -l) wheels, $(du -sm "$WHEELS" | cut -f1) MB in $(( $(date +%s) - t0 )) s" >&2
fi
torch_wheel="$(ls "$WHEELS"/torch-*.whl | head -1)"
case "$torch_wheel" in
  *+cpu*) echo "images: torch: $(basename "$torch_wheel") (CPU build)" >&2 ;;
  *) echo "images: torch: $(basename "$torch_wheel"): not a +cpu build (CUDA wheels make the image ~7 GB; see the header)" >&2 ;;
esac

# --- 3. the project image -----------------------------------------------------------------
t0=$(date +%s)
log="$(mktemp)"
if ! nice -n 19 docker build -t teamhoi:latest -f deploy/Dockerfile --build-arg "PYTHON_IMAGE=$PYTHON_IMAGE" \
    --build-arg PIP_NO_INDEX=1 . >"$log" 2>&1; then
  tail -30 "$log" >&2; rm -f "$log"; echo "images: docker build of teamhoi:latest failed" >&2; exit 1
fi
cached="$(grep -c 'Using cache' "$log" || true)"
steps="$(grep -c '^Step ' "$log" || true)"
rm -f "$log"
build_s=$(( $(date +%s) - t0 ))
mb=$(( $(docker image inspect teamhoi:latest --format '{{.Size}}') / 1000000 ))
bases="$(cut -d= -f2 "$IMAGES_ENV" | tr '\n' ' ' | sed 's/ $//')"
echo "images: total $(( $(date +%s) - t_start )) s; deploy/images.env: $(tr '\n' ' ' < "$IMAGES_ENV")" >&2
echo "images: teamhoi:latest MB=$mb build s=$build_s steps cached=$cached/$steps (bases: $bases)"
