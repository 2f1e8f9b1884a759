# TeamHOI cluster on one Docker host: Redis (weights), a Ray head and K Ray workers (rollout
# actors), the learner and discriminator gRPC services, the launcher that joins the Ray
# cluster as a CPU-less node, places the actors and follows training, Prometheus and Grafana
# with the provisioned dashboards (README "Cluster").
#
#   mkdir -p runs
#   bash deploy/make-certs.sh          # once: CA, certificates and secrets into deploy/secrets
#   bash deploy/images.sh              # the images, no registry needed
#   TEAMHOI_UID=$(id -u) TEAMHOI_GID=$(id -g) docker compose --env-file deploy/images.env up \
#       --no-build --scale ray-worker=2 --exit-code-from launcher
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up ...   # learner/discriminator on a GPU
#   --profile grafana: Grafana too (an image from a registry);
#   open http://localhost:3000 (admin / the password in deploy/secrets/grafana_admin_password)
#
# Least privilege (docs/reliability.md): every secret is a file (compose `secrets:`, from
# TEAMHOI_SECRETS, default ./deploy/secrets, made by deploy/make-certs.sh) that only the
# containers which use it mount, named by a *_FILE variable, never a value in the environment.
# gRPC and Redis use TLS (certificates for the compose service names, signed by the
# deployment's own CA). Each caller role has its own gRPC token (actors Register/Submit, the
# launcher and operators Status) and each role its own Redis user (redis_users.acl: hashes;
# actors read the weights, each service writes only its own keys). The actors' token and Redis
# password reach them from the launcher through Ray: the Ray workers hold only the Ray token and
# the CA; the discriminator-group followers hold only the group secret, the learner-group
# followers the group secret and what their chunk ingress serves actors with (the actors'
# token, the learner's certificate and key). Ray runs with token auth; only Grafana and
# Prometheus are published, on loopback unless TEAMHOI_PUBLISH_HOST says otherwise; Grafana
# has no anonymous access.
#
# The run figures are set once, here, for every process (services/wire/settings.py
# RUN_ENV): TEAMHOI_PRESET, TEAMHOI_ITERATIONS (empty = the preset's), TEAMHOI_NUM_ACTORS
# (empty = the workers' CPUs / TEAMHOI_ACTOR_NUM_CPUS), TEAMHOI_WORKER_CPUS (CPUs each Ray
# worker advertises). The run folder is ./runs/cluster (TEAMHOI_RUNS), written as
# TEAMHOI_UID:TEAMHOI_GID. Every service ends by itself after the last iteration: the
# launcher exits 0, the learner and discriminator write their final checkpoint and exit 0.
#
# Where no registry is reachable: `bash deploy/images.sh` builds every image (base stand-ins
# from Debian, the project image from a host wheelhouse) and writes deploy/images.env (the
# image names: `docker compose --env-file deploy/images.env ...`). `bash deploy/compose-check.sh`
# runs this file end to end and removes everything again; CI runs it
# (tests/integration/test_compose_check.py). Compose 1.29 (Debian 12): add --compatibility
# (deploy.replicas of the followers).

x-teamhoi: &teamhoi
  build:
    context: .
    dockerfile: deploy/Dockerfile
    args:
      PYTHON_IMAGE: ${TEAMHOI_PYTHON_IMAGE:-python:3.11-slim-bookworm}
  image: teamhoi:latest
  user: "${TEAMHOI_UID:-1000}:${TEAMHOI_GID:-1000}"
  # No secret here: each service below adds the *_FILE variables of the secrets it mounts.
  environment: &teamhoi-env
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
    # how long the launcher waits for a restarting service to make progress again
    TEAMHOI_SERVICE_DOWN_TIMEOUT_S: ${TEAMHOI_SERVICE_DOWN_TIMEOUT_S:-300}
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

# Redis over TLS; each process adds its user (TEAMHOI_REDIS_USER) and password file.
x-redis-url: &redis-url rediss://redis:6379/0?ssl_ca_certs=/run/secrets/ca_crt
# Ray with token auth, the token from a file.
x-ray-env: &ray-env
  RAY_AUTH_MODE: token
  RAY_AUTH_TOKEN_PATH: /run/secrets/ray_token

services:
  # TLS only; users from the ACL file (SHA-256 hashes): `default` may only PING (the health
  # check), every role's user has its rights (services/wire/credentials.py).
  redis:
    image: ${TEAMHOI_REDIS_IMAGE:-redis:7}
    user: "${TEAMHOI_UID:-1000}:${TEAMHOI_GID:-1000}"  # reads the secrets, owner-only files
    command: ["redis-server", "--port", "0", "--tls-port", "6379", "--tls-cert-file", "/run/secrets/redis_crt",
              "--tls-key-file", "/run/secrets/redis_key", "--tls-ca-cert-file", "/run/secrets/ca_crt",
              "--tls-auth-clients", "no", "--aclfile", "/run/secrets/redis_users_acl", "--protected-mode", "no",
              "--save", "", "--appendonly", "no"]
    secrets: [ca_crt, redis_crt, redis_key, redis_users_acl]
    # Back after a crash, empty (no persistence: the weights are a cache the learner and
    # discriminator publish again, docs/reliability.md); the users come from the ACL file.
    restart: on-failure
    healthcheck:
      test: ["CMD", "redis-cli", "--tls", "--cacert", "/run/secrets/ca_crt", "-h", "localhost", "-p", "6379", "ping"]
      interval: 2s
      timeout: 2s
      retries: 30

  # A learner group of K = N + 1 replicas (docs/services.md "Learner group"): the learner is
  # rank 0 (it serves gRPC) and listens on TEAMHOI_LEARNER_GROUP_ADDRESS for N followers, the
  # learner-replica containers (TEAMHOI_LEARNER_FOLLOWERS=N); likewise the discriminator.
  learner:
    <<: *teamhoi
    command: ["python", "-m", "services.learner", "--preset", "${TEAMHOI_PRESET:-stage1}", "--output", "/runs/cluster"]
    environment:
      <<: *teamhoi-env
      TEAMHOI_REDIS_URL: *redis-url
      TEAMHOI_REDIS_USER: learner
      TEAMHOI_TLS_CA: /run/secrets/ca_crt  # its health check verifies it with the deployment's CA
      TEAMHOI_REDIS_PASSWORD_FILE: /run/secrets/redis_learner_password
      TEAMHOI_TLS_CERT: /run/secrets/learner_crt
      TEAMHOI_TLS_KEY: /run/secrets/learner_key
      # the callers' tokens it accepts, each with its role's methods
      TEAMHOI_ACTOR_TOKEN_FILE: /run/secrets/actor_token
      TEAMHOI_LAUNCHER_TOKEN_FILE: /run/secrets/launcher_token
      TEAMHOI_OPERATOR_TOKEN_FILE: /run/secrets/operator_token
      TEAMHOI_GROUP_SECRET_FILE: /run/secrets/group_secret  # leads its learner group
    secrets: [ca_crt, learner_crt, learner_key, redis_learner_password, actor_token, launcher_token, operator_token,
              group_secret]
    healthcheck:
      test: ["CMD", "python", "-m", "services.wire.healthcheck", "learner"]
      interval: 5s
      timeout: 5s
      start_period: 120s
      retries: 5

  discriminator:
    <<: *teamhoi
    command: ["python", "-m", "services.discriminator", "--preset", "${TEAMHOI_PRESET:-stage1}", "--output", "/runs/cluster"]
    environment:
      <<: *teamhoi-env
      TEAMHOI_REDIS_URL: *redis-url
      TEAMHOI_REDIS_USER: discriminator
      TEAMHOI_TLS_CA: /run/secrets/ca_crt
      TEAMHOI_REDIS_PASSWORD_FILE: /run/secrets/redis_discriminator_password
      TEAMHOI_TLS_CERT: /run/secrets/discriminator_crt
      TEAMHOI_TLS_KEY: /run/secrets/discriminator_key
      TEAMHOI_ACTOR_TOKEN_FILE: /run/secrets/actor_token
      TEAMHOI_LAUNCHER_TOKEN_FILE: /run/secrets/launcher_token
      TEAMHOI_OPERATOR_TOKEN_FILE: /run/secrets/operator_token
      TEAMHOI_GROUP_SECRET_FILE: /run/secrets/group_secret
    secrets: [ca_crt, discriminator_crt, discriminator_key, redis_discriminator_password, actor_token, launcher_token,
              operator_token, group_secret]
    healthcheck:
      test: ["CMD", "python", "-m", "services.wire.healthcheck", "discriminator"]
      interval: 5s
      timeout: 5s
      start_period: 120s
      retries: 5

  # Follower replicas of the learner group: each joins the learner's group rendezvous with the
  # run's group secret (every rendezvous value and message is signed with a key derived from
  # it), takes a rank slot and the run's config from the learner (no preset of its own), then
  # updates on its shard of every batch. 0 by default. Each also serves the actors' SubmitChunk
  # for the env groups it owns (docs/services.md "Sharded ingress"), as the learner does: the
  # actors' token (it answers SubmitChunk only: no launcher or operator token) and the
  # learner's own certificate and key (actors verify a replica as `learner`; its address is
  # picked at start, no certificate could name it). No Redis, no CA (it dials nothing over TLS).
  learner-replica:
    <<: *teamhoi
    command: ["python", "-m", "services.learner", "--follow", "${TEAMHOI_LEARNER_GROUP_ADDRESS-learner:29500}"]
    environment:
      <<: *teamhoi-env
      # its ingress binds every interface on a port the kernel picks and publishes this
      # container's address on the route to the learner (learner_group._open_ingress)
      TEAMHOI_LEARNER_ADDRESS: 0.0.0.0:50051
      TEAMHOI_GROUP_SECRET_FILE: /run/secrets/group_secret
      TEAMHOI_ACTOR_TOKEN_FILE: /run/secrets/actor_token
      TEAMHOI_TLS_CERT: /run/secrets/learner_crt
      TEAMHOI_TLS_KEY: /run/secrets/learner_key
    secrets: [group_secret, actor_token, learner_crt, learner_key]
    deploy:
      replicas: ${TEAMHOI_LEARNER_FOLLOWERS:-0}
    depends_on:
      learner:  # started, not healthy: the learner answers its health check once they joined
        condition: service_started

  discriminator-replica:
    <<: *teamhoi
    command: ["python", "-m", "services.discriminator", "--follow",
              "${TEAMHOI_DISCRIMINATOR_GROUP_ADDRESS-discriminator:29501}"]
    environment:
      <<: *teamhoi-env
      TEAMHOI_GROUP_SECRET_FILE: /run/secrets/group_secret
    secrets: [group_secret]
    deploy:
      replicas: ${TEAMHOI_DISCRIMINATOR_FOLLOWERS:-0}
    depends_on:
      discriminator:
        condition: service_started

  # The Ray nodes hold the Ray token and the CA (the actors verify the services and Redis with
  # it); the actors' own token and Redis password come from the launcher with each actor.
  ray-head:
    <<: *teamhoi
    environment:
      <<: [*teamhoi-env, *ray-env]
    secrets: [ray_token]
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
    environment:
      <<: [*teamhoi-env, *ray-env]
    secrets: [ray_token, ca_crt]
    command: ["ray", "start", "--address=ray-head:6379", "--num-cpus=${TEAMHOI_WORKER_CPUS:-2}",
              "--disable-usage-stats", "--block"]
    shm_size: 2gb
    healthcheck:
      test: ["CMD", "python", "-m", "services.wire.healthcheck", "ray-node", "ray-head:6379"]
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
      <<: [*teamhoi-env, *ray-env]
      TEAMHOI_EXTERNAL_SERVICES: "1"
      TEAMHOI_RAY_ADDRESS: auto
      TEAMHOI_AUTH_TOKEN_FILE: /run/secrets/launcher_token  # its own calls: Status
      TEAMHOI_REDIS_URL: *redis-url
      TEAMHOI_REDIS_USER: launcher
      TEAMHOI_TLS_CA: /run/secrets/ca_crt  # it and the actors it starts verify the services with it
      TEAMHOI_REDIS_PASSWORD_FILE: /run/secrets/redis_launcher_password
      # handed to each actor it starts (ServiceSettings.for_role)
      TEAMHOI_ACTOR_TOKEN_FILE: /run/secrets/actor_token
      TEAMHOI_ACTOR_REDIS_PASSWORD_FILE: /run/secrets/redis_actor_password
    secrets: [ray_token, ca_crt, launcher_token, redis_launcher_password, actor_token, redis_actor_password]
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
    image: ${TEAMHOI_PROMETHEUS_IMAGE:-prom/prometheus:v2.53.0}
    entrypoint: ["/bin/prometheus"]
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus",
              "--web.listen-address=0.0.0.0:9090"]
    volumes:
      - ./deploy/prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ${TEAMHOI_RUNS:-./runs}:/runs:ro
    ports: ["${TEAMHOI_PUBLISH_HOST:-127.0.0.1}:${TEAMHOI_PROMETHEUS_PORT:-9090}:9090"]

  # Behind a profile (`--profile grafana`): Grafana has no Debian, PyPI or npm build, so where
  # no registry is reachable it cannot exist; deploy/compose-check.sh asks the compose
  # Prometheus for every query of its provisioned dashboards instead.
  grafana:
    image: grafana/grafana:11.1.0
    profiles: [grafana]
    environment:
      GF_SECURITY_ADMIN_PASSWORD__FILE: /run/secrets/grafana_admin_password
      GF_AUTH_ANONYMOUS_ENABLED: "false"
    secrets: [grafana_admin_password]
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports: ["${TEAMHOI_PUBLISH_HOST:-127.0.0.1}:3000:3000"]
    depends_on: [prometheus]

# deploy/make-certs.sh writes every one of these files (owner-only); compose mounts each at
# /run/secrets/<name> in the services that list it.
secrets:
  ca_crt: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/ca.crt"}
  learner_crt: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/learner.crt"}
  learner_key: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/learner.key"}
  discriminator_crt: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/discriminator.crt"}
  discriminator_key: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/discriminator.key"}
  redis_crt: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/redis.crt"}
  redis_key: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/redis.key"}
  redis_users_acl: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/redis_users.acl"}
  actor_token: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/actor_token"}
  launcher_token: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/launcher_token"}
  operator_token: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/operator_token"}
  redis_actor_password: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/redis_actor_password"}
  redis_learner_password: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/redis_learner_password"}
  redis_discriminator_password: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/redis_discriminator_password"}
  redis_launcher_password: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/redis_launcher_password"}
  group_secret: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/group_secret"}
  ray_token: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/ray_token"}
  grafana_admin_password: {file: "${TEAMHOI_SECRETS:-./deploy/secrets}/grafana_admin_password"}
