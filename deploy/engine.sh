# Sourced by deploy/images.sh and deploy/compose-check.sh: a Docker engine and a compose for
# this shell, installed and started when absent, stopped and removed again by engine_stop.
#
#   engine_ensure NAME   # NAME: the script's name for messages
#   engine_stop          # only what engine_ensure started: the daemon, its data root
#
# - A daemon that answers `docker info` (DOCKER_HOST or the default socket) is used as it is
#   and never stopped.
# - Otherwise, as root with apt-get, Debian's packages are installed when dockerd is missing
#   (docker.io: dockerd, containerd, runc; docker-compose: compose 1.29; debootstrap: the base
#   stand-ins of deploy/images.sh), and a private dockerd is started (no systemd needed) with
#   its data root in a fresh folder under $TEAMHOI_DOCKER_SCRATCH (default /var/tmp), its
#   exec root and socket in a fresh /run/thd.* folder; DOCKER_HOST points at it. Its pid and folder are kept for engine_stop.
# - compose: $TEAMHOI_COMPOSE when set (a command, e.g. the docker-compose v2 that PyPI's
#   compose-go installs), else `docker compose` (v2) when the client has the plugin, else
#   `docker-compose` (1.29 on Debian 12, which needs --compatibility for deploy.replicas);
#   $COMPOSE holds the command (an array: "${COMPOSE[@]}"), $COMPOSE_KIND "v2" or "v1".
#
# Exit 3 with one line saying why when no engine can be had (not root, no apt-get): the CI
# test skips on that code.

ENGINE_PID=""
ENGINE_DIR=""
ENGINE_RUN=""

engine_ensure() {
  local name="$1"
  if ! command -v docker >/dev/null 2>&1 || ! docker info >/dev/null 2>&1; then
    if ! command -v dockerd >/dev/null 2>&1 || ! command -v docker >/dev/null 2>&1; then
      if [ "$(id -u)" != "0" ] || ! command -v apt-get >/dev/null 2>&1; then
        echo "$name: no Docker engine here and none can be installed (needs root and apt-get; install Docker and rerun)" >&2
        exit 3
      fi
      echo "$name: installing Debian's docker.io docker-compose debootstrap" >&2
      apt-get update -qq
      DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        docker.io docker-compose debootstrap >/dev/null
    fi
    if [ "$(id -u)" != "0" ]; then
      echo "$name: no Docker daemon answers and starting one needs root" >&2
      exit 3
    fi
    mkdir -p "${TEAMHOI_DOCKER_SCRATCH:-/var/tmp}"
    ENGINE_DIR="$(mktemp -d "${TEAMHOI_DOCKER_SCRATCH:-/var/tmp}/thd.XXXXXX")"
    # The exec root and the socket on a short path of their own: containerd's sockets live
    # under the exec root, and a unix socket path has at most 107 bytes (a deep scratch folder,
    # such as pytest's, would not start containerd).
    ENGINE_RUN="$(mktemp -d /run/thd.XXXXXX)"
    dockerd --data-root "$ENGINE_DIR/data" --exec-root "$ENGINE_RUN/x" --pidfile "$ENGINE_RUN/dockerd.pid" \
      --host "unix://$ENGINE_RUN/docker.sock" >"$ENGINE_DIR/dockerd.log" 2>&1 &
    ENGINE_PID=$!
    export DOCKER_HOST="unix://$ENGINE_RUN/docker.sock"
    local i
    for i in $(seq 1 60); do
      docker info >/dev/null 2>&1 && break
      if ! kill -0 "$ENGINE_PID" 2>/dev/null; then
        echo "$name: dockerd exited at start:" >&2; tail -5 "$ENGINE_DIR/dockerd.log" >&2; exit 1
      fi
      sleep 1
    done
    docker info >/dev/null 2>&1 || { echo "$name: dockerd did not answer in 60 s" >&2; exit 1; }
    echo "$name: started dockerd (pid $ENGINE_PID, data root $ENGINE_DIR/data)" >&2
  fi
  if [ -n "${TEAMHOI_COMPOSE:-}" ]; then  # e.g. the docker-compose of PyPI's compose-go (v2)
    read -r -a COMPOSE <<< "$TEAMHOI_COMPOSE"
    if "${COMPOSE[@]}" version --short 2>/dev/null | grep -q '^v\?1\.'; then
      COMPOSE+=(--compatibility); COMPOSE_KIND=v1
    else
      COMPOSE_KIND=v2
    fi
  elif docker compose version >/dev/null 2>&1 && [ -z "${TEAMHOI_COMPOSE_V1:-}" ]; then
    COMPOSE=(docker compose); COMPOSE_KIND=v2
  elif command -v docker-compose >/dev/null 2>&1; then
    if docker-compose version --short 2>/dev/null | grep -q '^1\.'; then
      COMPOSE=(docker-compose --compatibility); COMPOSE_KIND=v1
    else
      COMPOSE=(docker-compose); COMPOSE_KIND=v2
    fi
  else
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
      DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends docker-compose >/dev/null
      COMPOSE=(docker-compose --compatibility); COMPOSE_KIND=v1
    else
      echo "$name: no compose (docker compose or docker-compose) and none can be installed" >&2
      exit 3
    fi
  fi
}

engine_stop() {
  [ -n "$ENGINE_PID" ] || return 0
  kill -TERM "$ENGINE_PID" 2>/dev/null || true
  local i
  for i in $(seq 1 30); do kill -0 "$ENGINE_PID" 2>/dev/null || break; sleep 1; done
  kill -KILL "$ENGINE_PID" 2>/dev/null || true
  wait "$ENGINE_PID" 2>/dev/null || true
  # Whatever the daemon left mounted under its folder (overlay layers, shm, netns), deepest first.
  local d
  for d in "$ENGINE_RUN" "$ENGINE_DIR"; do
    awk -v d="$d/" 'index($2, d) == 1 {print $2}' /proc/mounts | sort -r | while read -r m; do
      umount -l "$m" 2>/dev/null || true
    done
  done
  rm -rf "$ENGINE_DIR" "$ENGINE_RUN"
  ENGINE_PID=""
}
