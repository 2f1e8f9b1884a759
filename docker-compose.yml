# TeamHOI cluster on one Docker host: Redis (weights), a Ray head and K Ray workers (rollout
# actors), the learner and discriminator gRPC services, the launcher that joins the Ray
# cluster as a CPU-less node, places the actors and follows training, Prometheus and Grafana
# with the provisioned dashboards (README "Cluster").
#
#   mkdir -p runs
#   export TEAMHOI_AUTH_TOKEN=$(openssl rand -hex 32) TEAMHOI_REDIS_PASSWORD=$(openssl rand -hex 32) \
#          TEAMHOI_RAY_AUTH_TOKEN=$(openssl rand -hex 32) GRAFANA_ADMIN_PASSWORD=...
#   TEAMHOI_UID=$(id -u) TEAMHOI_GID=$(id -g) docker compose up --build --scale ray-worker=2 \
#       --exit-code-from launcher
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up ...   # learner/discriminator on a GPU
#   open http://localhost:3000 (Grafana, admin / $GRAFANA_ADMIN_PASSWORD) -> TeamHOI / Training
#
# Secrets (docs/reliability.md): every gRPC call carries TEAMHOI_AUTH_TOKEN, Redis requires
# TEAMHOI_REDIS_PASSWORD, Ray runs with token auth; only Grafana and Prometheus are published,
# on loopback unless TEAMHOI_PUBLISH_HOST says otherwise; Grafana has no anonymous access.
#
# The run figures are set once, here, for every process (services/common/settings.py
# RUN_ENV): TEAMHOI_PRESET, TEAMHOI_ITERATIONS (empty = the preset's), TEAMHOI_NUM_ACTORS
# (empty = the workers' CPUs / TEAMHOI_ACTOR_NUM_CPUS), TEAMHOI_WORKER_CPUS (CPUs each Ray
# worker advertises). The run folder is ./runs/cluster (TEAMHOI_RUNS), written as
# TEAMHOI_UID:TEAMHOI_GID. Every service ends by itself after the last iteration: the
# launcher exits 0, the learner and discriminator write their final checkpoint and exit 0.
#
# deploy/cluster-in-a-box.sh runs the commands below as written (read from this file, with
# ${VAR:-default} expanded as compose does) in one Linux network namespace per service;
# tests/integration/test_cluster_in_a_box.py runs it in CI.

x-teamhoi: &teamhoi
  build:
    context: .
    dockerfile: deploy/Dockerfile
  image: teamhoi:latest
  user: "${TEAMHOI_UID:-1000}:${TEAMHOI_GID:-1000}"
  environment: &teamhoi-env
    TEAMHOI_REDIS_URL: redis://:${TEAMHOI_REDIS_PASSWORD:?set TEAMHOI_REDIS_PASSWORD}@redis:6379/0
    TEAMHOI_AUTH_TOKEN: ${TEAMHOI_AUTH_TOKEN:?set TEAMHOI_AUTH_TOKEN}
    RAY_AUTH_MODE: token
    RAY_AUTH_TOKEN: ${TEAMHOI_RAY_AUTH_TOKEN:?set TEAMHOI_RAY_AUTH_TOKEN}
    TEAMHOI_LEARNER_ADDRESS: learner:50051
    TEAMHOI_DISCRIMINATOR_ADDRESS: discriminator:50052
    TEAMHOI_METRICS_HOST: 0.0.0.0
    TEAMHOI_LEARNER_METRICS_PORT: "9101"
    TEAMHOI_DISCRIMINATOR_METRICS_PORT: "9102"
    TEAMHOI_LOG_LEVEL: ${TEAMHOI_LOG_LEVEL:-WARNING}
    TEAMHOI_ITERATIONS: ${TEAMHOI_ITERATIONS:-}
    TEAMHOI_NUM_ACTORS: ${TEAMHOI_NUM_ACTORS:-}
    TEAMHOI_ACTOR_NUM_CPUS: ${TEAMHOI_ACTOR_NUM_CPUS:-1}
    TEAMHOI_DEVICE: ${TEAMHOI_DEVICE:-auto}
    TEAMHOI_TORCH_THREADS: ${TEAMHOI_TORCH_THREADS:-}
    TEAMHOI_ACTOR_TIMEOUT_S: ${TEAMHOI_ACTOR_TIMEOUT_S:-120}
    TEAMHOI_CLUSTER_SETTLE_S: ${TEAMHOI_CLUSTER_SETTLE_S:-10}
    TEAMHOI_FINAL_SCRAPE_S: ${TEAMHOI_FINAL_SCRAPE_S:-30}
    # Learner groups across containers (docs/services.md "Learner group"): N followers make
    # the group N + 1 replicas; the same variables size learner-replica / discriminator-replica.
    # An empty group address (set to "") keeps a group of learner.replicas inside the container.
    TEAMHOI_LEARNER_FOLLOWERS: ${TEAMHOI_LEARNER_FOLLOWERS:-0}
    TEAMHOI_DISCRIMINATOR_FOLLOWERS: ${TEAMHOI_DISCRIMINATOR_FOLLOWERS:-0}
    TEAMHOI_LEARNER_GROUP_ADDRESS: ${TEAMHOI_LEARNER_GROUP_ADDRESS-learner:29500}
    TEAMHOI_DISCRIMINATOR_GROUP_ADDRESS: ${TEAMHOI_DISCRIMINATOR_GROUP_ADDRESS-discriminator:29501}
    RAY_USAGE_STATS_ENABLED: "0"
  volumes:
    - ${TEAMHOI_RUNS:-./runs}:/runs
  restart: on-failure
  depends_on:
    redis:
      condition: service_healthy

services:
  redis:
    image: redis:7
    command: ["redis-server", "--save", "", "--appendonly", "no", "--requirepass",
              "${TEAMHOI_REDIS_PASSWORD:?set TEAMHOI_REDIS_PASSWORD}"]
    environment:
      REDISCLI_AUTH: ${TEAMHOI_REDIS_PASSWORD:?set TEAMHOI_REDIS_PASSWORD}
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 2s
      timeout: 2s
      retries: 30

  # A learner group of K = N + 1 replicas (docs/services.md "Learner group"): the learner is
  # rank 0 (it serves gRPC) and listens on TEAMHOI_LEARNER_GROUP_ADDRESS for N followers, the
  # learner-replica containers (TEAMHOI_LEARNER_FOLLOWERS=N); likewise the discriminator.
  learner:
    <<: *teamhoi
    command: ["python", "-m", "services.learner", "--preset", "${TEAMHOI_PRESET:-stage1}", "--output", "/runs/cluster"]
    healthcheck:
      test: ["CMD", "python", "-m", "services.common.healthcheck", "learner"]
      interval: 5s
      timeout: 5s
      start_period: 120s
      retries: 5

  discriminator:
    <<: *teamhoi
    command: ["python", "-m", "services.discriminator", "--preset", "${TEAMHOI_PRESET:-stage1}", "--output", "/runs/cluster"]
    healthcheck:
      test: ["CMD", "python", "-m", "services.common.healthcheck", "discriminator"]
      interval: 5s
      timeout: 5s
      start_period: 120s
      retries: 5

  # Follower replicas of the learner group: each joins the learner's group rendezvous (with
  # the run's token, from which the group secret derives), takes a rank slot and the run's
  # config from the learner (no preset of its own), then updates on its shard of every
  # batch. 0 by default; they need no Redis.
  learner-replica:
    <<: *teamhoi
    command: ["python", "-m", "services.learner", "--follow", "${TEAMHOI_LEARNER_GROUP_ADDRESS-learner:29500}"]
    deploy:
      replicas: ${TEAMHOI_LEARNER_FOLLOWERS:-0}
    depends_on:
      learner:  # started, not healthy: the learner answers its health check once they joined
        condition: service_started

  discriminator-replica:
    <<: *teamhoi
    command: ["python", "-m", "services.discriminator", "--follow",
              "${TEAMHOI_DISCRIMINATOR_GROUP_ADDRESS-discriminator:29501}"]
    deploy:
      replicas: ${TEAMHOI_DISCRIMINATOR_FOLLOWERS:-0}
    depends_on:
      discriminator:
        condition: service_started

  ray-head:
    <<: *teamhoi
    command: ["ray", "start", "--head", "--port=6379", "--num-cpus=0", "--include-dashboard=false",
              "--disable-usage-stats", "--block"]
    shm_size: 2gb
    healthcheck:
      test: ["CMD", "ray", "health-check", "--address", "127.0.0.1:6379"]
      interval: 5s
      timeout: 10s
      start_period: 60s
      retries: 10

  ray-worker:
    <<: *teamhoi
    command: ["ray", "start", "--address=ray-head:6379", "--num-cpus=${TEAMHOI_WORKER_CPUS:-2}",
              "--disable-usage-stats", "--block"]
    shm_size: 2gb
    healthcheck:
      test: ["CMD", "python", "-m", "services.common.healthcheck", "ray-node", "ray-head:6379"]
      interval: 5s
      timeout: 10s
      start_period: 60s
      retries: 10
    depends_on:
      ray-head:
        condition: service_healthy

  launcher:
    <<: *teamhoi
    environment:
      <<: *teamhoi-env
      TEAMHOI_EXTERNAL_SERVICES: "1"
      TEAMHOI_RAY_ADDRESS: auto
    # A Ray 2.60 driver needs a raylet on its own host: join as a node without CPUs (no
    # actor lands here), then drive the cluster through it (TEAMHOI_RAY_ADDRESS=auto).
    command: ["sh", "-c", "ray start --address=ray-head:6379 --num-cpus=0 --disable-usage-stats && exec teamhoi train --cluster --preset ${TEAMHOI_PRESET:-stage1} --output /runs/cluster"]
    depends_on:
      learner:
        condition: service_healthy
      discriminator:
        condition: service_healthy
      ray-worker:  # every replica has joined the Ray cluster: the actor count is read from it
        condition: service_healthy

  prometheus:
    image: prom/prometheus:v2.53.0
    entrypoint: ["/bin/prometheus"]
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus",
              "--web.listen-address=0.0.0.0:9090"]
    volumes:
      - ./deploy/prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ${TEAMHOI_RUNS:-./runs}:/runs:ro
    ports: ["${TEAMHOI_PUBLISH_HOST:-127.0.0.1}:9090:9090"]

  grafana:
    image: grafana/grafana:11.1.0
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD}
      GF_AUTH_ANONYMOUS_ENABLED: "false"
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports: ["${TEAMHOI_PUBLISH_HOST:-127.0.0.1}:3000:3000"]
    depends_on: [prometheus]
