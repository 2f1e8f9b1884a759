"""Service-level settings (addresses, ports, limits, deadlines): `ServiceSettings`.

Training figures live in `teamhoi.config.TrainConfig`; these are the deployment knobs of
the distributed mode. Local mode fills them with loopback addresses and free ports;
`--cluster` reads them from the environment (docker-compose / Ray cluster), see
`ServiceSettings.from_env` and docs/services.md.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field, fields, replace

from services.wire.auth import TlsFiles
from services.wire.credentials import (
    GRPC_CALLERS,
    Role,
    RunCredentials,
    credential_variables,
    redis_url_as,
    redis_url_without_secret,
    secret_from_env,
)

log = logging.getLogger(__name__)

MiB = 1 << 20
INFERENCE_DTYPES = ("float32", "bfloat16", "float16")  # ServiceSettings.inference_dtype


@dataclass(frozen=True)
class ServiceSettings:
    redis_url: str | None = field(default=None, repr=False)  # None in local mode: the launcher starts a redis-server
    learner_address: str = "127.0.0.1:0"  # host:port the learner binds (0 = free port) / actors dial
    discriminator_address: str = "127.0.0.1:0"
    metrics_host: str = "127.0.0.1"
    # Host actors dial when a service binds a wildcard address (0.0.0.0 in a container);
    # None = this node's IP as Ray sees it.
    advertise_host: str | None = None
    learner_metrics_port: int = 0  # 0 = free port (reported by Status and logged)
    discriminator_metrics_port: int = 0
    # The actors' metrics, summed per node: one actor process of each node serves them on a
    # free port (services/wire/node_metrics.py; their folder is under weight_cache_root too).
    actor_metrics: bool = True
    # cluster: the services run in their own processes (python -m services.learner /
    # services.discriminator); the launcher only starts actors and watches Status.
    external_services: bool = False
    ray_address: str | None = None  # None: start a local Ray; "auto" or ray://... in cluster mode
    key_prefix: str = "teamhoi"  # Redis key namespace, lets runs share one Redis
    keep_versions: int = 3  # weight versions kept in Redis (older pruned)
    # gRPC limits. A humanoid chunk of T=32, E=64, n=4 is ~16 MB (docs/services.md); the
    # default leaves 16x headroom and anything larger is refused by gRPC before decoding.
    max_message_bytes: int = 256 * MiB
    submit_deadline_s: float = 60.0  # client deadline of SubmitChunk / SubmitWindows
    # Actors send every chunk tensor LZ4-compressed (tensor.proto: byte-shuffled where that
    # saves >= 10 %, else plain LZ4, else raw; lossless); services accept every encoding.
    wire_compression: bool = True
    control_deadline_s: float = 10.0  # Register / Status / health
    server_workers: int = 8  # gRPC handler threads per service
    # Liveness: a batch waits at most this long for an actor that owes a chunk (then the
    # actor is deregistered and the update proceeds; a restarted actor re-registers).
    actor_timeout_s: float = 120.0
    weight_wait_timeout_s: float = 1800.0  # an actor gives up waiting for new weights after this
    weight_poll_s: float = 1.0  # polling fallback period while waiting for an announcement
    # Weights once per node (services/weights/node_weights.py, issue 36): one process per node
    # fetches each version from Redis into a folder under weight_cache_root (None: /dev/shm,
    # else the temporary folder), the node's other actors read it there. False: every actor
    # fetches from Redis itself (egress actors x blob per version).
    node_weight_cache: bool = True
    weight_cache_root: str | None = None
    # The blob actors load: float32, or bfloat16 / float16 weight matrices (half the bytes;
    # weight_store.cast_for_inference, tolerance in tests/unit/test_inference_dtype.py).
    # Checkpoints and the learners keep float32 whatever this says.
    inference_dtype: str = "float32"
    # Time-based checkpoints on top of the iteration ones (checkpoint_interval): a killed
    # service loses at most this much training (docs/reliability.md). 0 disables.
    checkpoint_every_s: float = 60.0
    actor_max_restarts: int = 10  # crashes of one actor within 10 min before it is given up (a crash loop)
    # Supervised services (local mode, services.run.supervisor; docs/reliability.md): a
    # learner / discriminator process that dies is restarted from its newest checkpoint; more
    # than service_max_restarts deaths of one service within 10 min end the run (a crash
    # loop). A (re)start must answer its health check within service_start_timeout_s; the
    # launcher waits at most service_down_timeout_s for a service that does not answer
    # (local or cluster) before it ends the run.
    service_max_restarts: int = 5
    service_start_timeout_s: float = 300.0
    service_down_timeout_s: float = 300.0
    # A service that made no update for this long: the launcher logs what its round waits
    # for (the owed chunks per actor, Status include_round), again every period it stays so.
    stall_report_s: float = 60.0
    # Learner groups: a follower (`python -m services.learner --follow HOST:PORT`) waits this
    # long for its leader's rendezvous to answer (it may start first), and a leader this long
    # for its followers to join (start, fetch the config, build their learners).
    group_join_timeout_s: float = 600.0
    actor_num_cpus: float = 1.0  # Ray CPUs per rollout actor (cluster: actors = cluster CPUs / this)
    # cluster, $TEAMHOI_NUM_ACTORS empty: the actor count is read from the Ray cluster once its
    # CPU total has not changed for this long (workers still joining), at most 10 minutes.
    cluster_settle_s: float = 10.0
    # After the last iteration the launcher keeps the actors (and their metrics endpoints) up
    # this long before stopping them, so Prometheus scrapes their final counters: rate() needs
    # two scrapes and a short run can end before an actor's second (compose: 30 s = the file_sd
    # refresh 10 s + two 5 s scrape intervals + margin). 0 = stop at once (local mode).
    final_scrape_s: float = 0.0
    # Log level of the services and actors. WARNING keeps the console to the one progress
    # display (per-update INFO lines of the services are in the metrics instead).
    log_level: str = "WARNING"
    # Authentication (services/wire/auth.py, docs/reliability.md): the token this process's
    # gRPC calls carry (its role's); a service without `credentials.tokens` accepts this one
    # token with every caller's rights (None: no check). Local mode draws one per role.
    auth_token: str | None = field(default=None, repr=False)
    # Least privilege (services/wire/credentials.py): the other roles' secrets this process
    # needs: a service the tokens it accepts, by caller role; the launcher the actors' token
    # and Redis password, which it hands to the actors it starts (`for_role`).
    credentials: RunCredentials = field(default_factory=RunCredentials, repr=False)
    tls_cert: str | None = None
    tls_key: str | None = None
    tls_ca: str | None = None

    def __repr__(self) -> str:
        # Every field, the secrets masked (SECRETS; issue 32: a repr reaches logs and tracebacks).
        shown = []
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "redis_url" and value:
                value = redis_url_without_secret(value)
            elif f.name in self.SECRETS and value is not None:
                value = "<secret>"
            shown.append(f"{f.name}={value!r}")
        return f"ServiceSettings({', '.join(shown)})"

    @property
    def tls(self):
        return TlsFiles(self.tls_cert, self.tls_key, self.tls_ca)

    def caller_tokens(self) -> dict[Role, str] | None:
        """The tokens a service accepts, by caller role (auth.TokenAuthInterceptor)."""
        if self.credentials.tokens:
            return dict(self.credentials.tokens)
        if self.auth_token:
            return {role: self.auth_token for role in GRPC_CALLERS}  # one token, every caller's rights
        return None

    def for_role(self, role: Role) -> ServiceSettings:
        """The settings of a process of `role` started by this one: its own Redis user and
        token, and of the other roles' secrets only those it uses (actors none, services the
        callers' tokens they check, the learner groups' secret). A secret this process does not hold stays as it is (a
        user's --redis-url, one shared token)."""
        password = self.credentials.redis_passwords.get(role)
        redis_url = (
            redis_url_as(self.redis_url, role.value, password) if password and self.redis_url else self.redis_url
        )
        if role in GRPC_CALLERS:  # a caller: its own token, no other secret
            token = self.credentials.tokens.get(role, self.auth_token)
            keep = RunCredentials()
        else:  # a service: calls nothing, checks every caller's token
            token = None if self.credentials.tokens else self.auth_token
            keep = self.credentials.only(tokens=GRPC_CALLERS, group_secret=True)  # and leads its learner group
        return replace(self, redis_url=redis_url, auth_token=token, credentials=keep)

    def validate(self) -> ServiceSettings:
        for name in ("learner_address", "discriminator_address"):
            v = getattr(self, name)
            host, _, port = v.rpartition(":")
            if not host or not port.isdigit():
                raise ValueError(f"ServiceSettings.{name}: {v!r} is not host:port")
        if self.inference_dtype not in INFERENCE_DTYPES:
            raise ValueError(
                f"ServiceSettings.inference_dtype: {self.inference_dtype!r}; allowed {', '.join(INFERENCE_DTYPES)}"
            )
        if self.log_level not in ("DEBUG", "INFO", "WARNING", "ERROR"):
            raise ValueError(f"ServiceSettings.log_level: {self.log_level!r}; allowed DEBUG, INFO, WARNING, ERROR")
        for name in ("keep_versions", "max_message_bytes", "server_workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"ServiceSettings.{name} must be >= 1, got {getattr(self, name)}")
        for name in (
            "submit_deadline_s",
            "control_deadline_s",
            "actor_timeout_s",
            "weight_wait_timeout_s",
            "weight_poll_s",
            "actor_num_cpus",
            "service_start_timeout_s",
            "service_down_timeout_s",
            "stall_report_s",
            "group_join_timeout_s",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"ServiceSettings.{name} must be > 0, got {getattr(self, name)}")
        for name in ("cluster_settle_s", "final_scrape_s", "service_max_restarts"):
            if getattr(self, name) < 0:
                raise ValueError(f"ServiceSettings.{name} must be >= 0, got {getattr(self, name)}")
        return self

    # Environment variables read by --cluster (and honoured by --local when set).
    ENV = {
        "redis_url": "TEAMHOI_REDIS_URL",
        "learner_address": "TEAMHOI_LEARNER_ADDRESS",
        "discriminator_address": "TEAMHOI_DISCRIMINATOR_ADDRESS",
        "metrics_host": "TEAMHOI_METRICS_HOST",
        "advertise_host": "TEAMHOI_ADVERTISE_HOST",
        "learner_metrics_port": "TEAMHOI_LEARNER_METRICS_PORT",
        "discriminator_metrics_port": "TEAMHOI_DISCRIMINATOR_METRICS_PORT",
        "ray_address": "TEAMHOI_RAY_ADDRESS",
        "external_services": "TEAMHOI_EXTERNAL_SERVICES",
        "key_prefix": "TEAMHOI_KEY_PREFIX",
        "actor_timeout_s": "TEAMHOI_ACTOR_TIMEOUT_S",
        "checkpoint_every_s": "TEAMHOI_CHECKPOINT_EVERY_S",
        "service_max_restarts": "TEAMHOI_SERVICE_MAX_RESTARTS",
        "service_start_timeout_s": "TEAMHOI_SERVICE_START_TIMEOUT_S",
        "service_down_timeout_s": "TEAMHOI_SERVICE_DOWN_TIMEOUT_S",
        "stall_report_s": "TEAMHOI_STALL_REPORT_S",
        "log_level": "TEAMHOI_LOG_LEVEL",
        "group_join_timeout_s": "TEAMHOI_GROUP_JOIN_TIMEOUT_S",
        "actor_num_cpus": "TEAMHOI_ACTOR_NUM_CPUS",
        "cluster_settle_s": "TEAMHOI_CLUSTER_SETTLE_S",
        "final_scrape_s": "TEAMHOI_FINAL_SCRAPE_S",
        "node_weight_cache": "TEAMHOI_NODE_WEIGHT_CACHE",
        "weight_cache_root": "TEAMHOI_WEIGHT_CACHE_ROOT",
        "inference_dtype": "TEAMHOI_INFERENCE_DTYPE",
        "auth_token": "TEAMHOI_AUTH_TOKEN",
        "tls_cert": "TEAMHOI_TLS_CERT",
        "tls_key": "TEAMHOI_TLS_KEY",
        "tls_ca": "TEAMHOI_TLS_CA",
    }
    # Read by from_env besides ENV: this process's token file, Redis user and password, and the
    # other roles' secrets (credentials.RunCredentials.from_env).
    CREDENTIAL_ENV = (
        "TEAMHOI_AUTH_TOKEN_FILE",
        "TEAMHOI_REDIS_USER",
        "TEAMHOI_REDIS_PASSWORD",
        "TEAMHOI_REDIS_PASSWORD_FILE",
    ) + credential_variables()
    SECRETS = ("auth_token",)  # never logged; a redis URL is logged without its password

    @classmethod
    def from_env(cls, base: ServiceSettings | None = None, environ=os.environ) -> ServiceSettings:
        base = base or cls()
        types = {f.name: f.type for f in fields(cls)}
        changes = {}
        for name, var in cls.ENV.items():
            if var in environ:
                raw = environ[var]
                tp = types[name]
                if tp in (bool, "bool"):
                    if raw.lower() not in ("1", "0", "true", "false", "yes", "no"):
                        raise ValueError(f"${var}: {raw!r} is not a boolean; allowed 1, 0, true, false, yes, no")
                    changes[name] = raw.lower() in ("1", "true", "yes")
                else:
                    changes[name] = float(raw) if "float" in str(tp) else int(raw) if tp in (int, "int") else raw
                log.info(
                    "service setting %s = %r (from $%s)",
                    name,
                    "<secret>"
                    if name in cls.SECRETS
                    else redis_url_without_secret(changes[name])
                    if name == "redis_url"
                    else changes[name],
                    var,
                )
        if "auth_token" not in changes and environ.get("TEAMHOI_AUTH_TOKEN_FILE"):
            changes["auth_token"] = secret_from_env("TEAMHOI_AUTH_TOKEN", environ)
            log.info("service setting auth_token = <secret> (from $TEAMHOI_AUTH_TOKEN_FILE)")
        # This process's Redis user: $TEAMHOI_REDIS_USER and $TEAMHOI_REDIS_PASSWORD[_FILE] go
        # into the URL (compose gives the URL without them and the password as a file).
        redis_password = secret_from_env("TEAMHOI_REDIS_PASSWORD", environ)
        if redis_password:
            url = changes.get("redis_url", base.redis_url)
            if not url:
                raise ValueError("$TEAMHOI_REDIS_PASSWORD[_FILE] is set but $TEAMHOI_REDIS_URL is not")
            changes["redis_url"] = redis_url_as(url, environ.get("TEAMHOI_REDIS_USER", "default"), redis_password)
            log.info(
                "service setting redis_url = %s (user and password from the environment)",
                redis_url_without_secret(changes["redis_url"]),
            )
        credentials = RunCredentials.from_env(environ)
        if credentials:
            changes["credentials"] = credentials
            log.info("service setting credentials = %r (from the environment)", credentials)
        return replace(base, **changes).validate()


def scrub_credentials(environ=os.environ) -> list[str]:
    """Remove every credential variable from `environ` (this process's environment by default)
    once ServiceSettings.from_env has read them, so the processes it spawns later (local
    learner-group followers, which need no Redis and no token) inherit none. Returns the
    names removed."""
    names = [v for v in ("TEAMHOI_AUTH_TOKEN", "TEAMHOI_REDIS_URL", *ServiceSettings.CREDENTIAL_ENV) if v in environ]
    for name in names:
        del environ[name]
    return names


# Run figures that every process of a cluster run must agree on (compose passes them to the
# learner, the discriminator and the launcher from one environment, docker-compose.yml
# x-teamhoi). Empty = the preset's value; TEAMHOI_NUM_ACTORS empty = as many actors as the
# Ray cluster's CPUs hold (`teamhoi train --cluster` publishes the count, services.run.run_state).
RUN_ENV = {
    "TEAMHOI_ITERATIONS": "train.iterations",
    "TEAMHOI_NUM_ACTORS": "train.num_actors",
    "TEAMHOI_DEVICE": "train.device",
    "TEAMHOI_TORCH_THREADS": "train.torch_threads",
    # Learner groups on several nodes (docs/services.md "Learner group"): where each
    # service's group rendezvous listens (the followers dial the same HOST:PORT).
    "TEAMHOI_LEARNER_GROUP_ADDRESS": "learner.group_address",
    "TEAMHOI_DISCRIMINATOR_GROUP_ADDRESS": "amp.group_address",
}
# Followers per group (compose sizes `learner-replica` / `discriminator-replica` with the same
# variable): N > 0 makes the group N + 1 replicas, the service being rank 0; 0 or empty = the
# config's learner.replicas / amp.replicas. One variable, so the count of replica containers
# and the group size the leader waits for cannot disagree.
FOLLOWER_ENV = {
    "TEAMHOI_LEARNER_FOLLOWERS": "learner.replicas",
    "TEAMHOI_DISCRIMINATOR_FOLLOWERS": "amp.replicas",
}


def run_overrides_from_env(environ=os.environ) -> list[str]:
    """`KEY=VALUE` config overrides of the run figures set in the environment (RUN_ENV)."""
    out = []
    for var, key in RUN_ENV.items():
        raw = environ.get(var, "").strip()
        if raw:
            out.append(f"{key}={raw}")
            log.info("run figure %s = %s (from $%s)", key, raw, var)
    for var, key in FOLLOWER_ENV.items():
        raw = environ.get(var, "").strip()
        if not raw:
            continue
        if not raw.isdigit():
            raise ValueError(
                f"${var}: {raw!r} is not a non-negative integer (followers of the group; the group "
                f"is {key} = followers + 1; 0 or empty = the config's {key})"
            )
        if int(raw) > 0:
            out.append(f"{key}={int(raw) + 1}")
            log.info("run figure %s = %d (from $%s = %s followers)", key, int(raw) + 1, var, raw)
    return out


def num_actors_from_env(environ=os.environ) -> int | None:
    """$TEAMHOI_NUM_ACTORS as a positive int, or None when unset/empty (= from the cluster's CPUs)."""
    raw = environ.get("TEAMHOI_NUM_ACTORS", "").strip()
    if not raw:
        return None
    if not raw.isdigit() or int(raw) < 1:
        raise ValueError(
            f"$TEAMHOI_NUM_ACTORS: {raw!r} is not a positive integer (empty = one actor per "
            "actor_num_cpus of the Ray cluster's CPUs)"
        )
    return int(raw)
