"""`teamhoi train --local | --cluster`: the wiring of the distributed mode, in one place.

local:   a redis-server on a free loopback port (or --redis-url), the learner and the
         discriminator gRPC services as their own processes (`python -m services.learner|
         discriminator`, as in the cluster) on 127.0.0.1 (free ports) under a supervisor that
         restarts a dead one from its newest checkpoint (services.run.supervisor), a local
         Ray session and N rollout actors (Ray actors, restarted by Ray when they crash).
cluster: addresses from the environment (`ServiceSettings.from_env`: TEAMHOI_REDIS_URL,
         TEAMHOI_RAY_ADDRESS, TEAMHOI_LEARNER_ADDRESS, ...); the services bind the configured
         addresses (e.g. 0.0.0.0:50051) and actors join the existing Ray cluster; with
         TEAMHOI_EXTERNAL_SERVICES=1 the services run on their own (`python -m
         services.learner` / `services.discriminator`, compose) and are watched via Status.
         This process must run on a Ray node (compose: `ray start --address=ray-head:6379
         --num-cpus=0` first, then TEAMHOI_RAY_ADDRESS=auto): a Ray 2.60 driver cannot join
         a cluster from a host without a raylet. The run figures come from the environment
         shared with the services (settings.RUN_ENV); with TEAMHOI_NUM_ACTORS empty the actor
         count is the cluster's CPUs / actor_num_cpus, published to the services through
         Redis (services.run.run_state), and the actors are spread over the nodes.
--resume: the learner and discriminator continue from their newest checkpoints.

This process then supervises: it restarts a dead service (local mode), waits for a service
that does not answer (at most `service_down_timeout_s`), re-submits the loop of an actor
that Ray restarted or whose calls failed while a service was down, logs
one line per learner update (the single-process trainer's TrainLogger: console progress,
metrics.jsonl/csv, curves), and stops everything at the iteration budget or on Ctrl-C /
SIGTERM, in reverse start order (bounded, services.run.shutdown; then the resume command
and exit 130 / 143). The run folder is chosen, and one that holds a run refused, by
`teamhoi train` before this runs (teamhoi.train.run_folder). The last line of a finished run
is the single-process trainer's `done: iterations=N samples=S policy_version=V
discriminator_version=W`.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import grpc
import ray
import redis
import torch
from ray._raylet import AuthenticationTokenLoader, Config
from ray.exceptions import ActorUnavailableError, RayActorError, RayTaskError

from services.actor.worker import RolloutWorker
from services.discriminator.server import DiscriminatorService
from services.learner.server import LearnerService
from services.run.remote import RemoteService, ServiceView
from services.run.run_state import ActorCountKeeper, RunState
from services.run.serve import CHECKPOINT_KIND
from services.run.shutdown import StopGuard, stop_guard
from services.run.supervisor import INTERRUPT_GRACE_S, ServiceSupervisor
from services.update.chunk_service import trained_last_round
from services.update.learner_group import group_secret, lead_groups
from services.update.learners import build_run_learners
from services.weights.redis_server import RedisServer
from services.wire.credentials import Role, RunCredentials, new_secret, redis_url_without_secret
from services.wire.limits import InputLimits
from services.wire.settings import ServiceSettings, num_actors_from_env, run_overrides_from_env
from teamhoi.config import ConfigError, apply_override
from teamhoi.train.checkpoint import load_newest
from teamhoi.train.checkpoint_index import newest_checkpoint, run_index, update_index
from teamhoi.train.core import DiscriminatorLearning, PolicyLearning, update_metrics
from teamhoi.train.init_from import init_learners, load_init_source, record_init
from teamhoi.train.logging import TrainLogger
from teamhoi.train.loop import write_config
from teamhoi.train.tracking import open_tracker

log = logging.getLogger(__name__)
# Seconds after a counted actor crash during which 'actor unavailable' answers are taken as
# Ray still restarting it (not new crashes). Ray's own max_restarts ends a crash loop with
# ActorDiedError, which always counts.
ACTOR_RESTART_GRACE_S = 60.0
# Crash-loop guard: an actor that crashed more than ServiceSettings.actor_max_restarts times
# within this window is given up (Ray restarts it without limit; a crash now and then over a
# long run is survived, docs/reliability.md).
ACTOR_CRASH_WINDOW_S = 600.0

REPO_ROOT = Path(__file__).resolve().parents[2]


def parse_actor_team_sizes(text: str | None, cfg, num_actors: int | None = None) -> list[list[int]]:
    """Team sizes of each actor's env groups.

    text: "1,2,3;2,4" (one ','-list per actor, ';' between actors) or None = each of
    `num_actors` (default `train.num_actors`) actors holds every configured team size.
    """
    if not text:
        n = cfg.num_actors if num_actors is None else num_actors
        return [list(cfg.envs.team_sizes) for _ in range(n)]
    form = "one comma list of team sizes per actor, ';' between actors, e.g. '1,2;2'"
    try:
        per = [[int(x) for x in part.split(",") if x.strip()] for part in text.split(";")]
    except ValueError:
        raise ConfigError(f"--actor-team-sizes {text!r}: not integers; expected {form}") from None
    if num_actors is not None and len(per) != num_actors:
        raise ConfigError(
            f"--actor-team-sizes {text!r}: {len(per)} lists for --num-actors {num_actors}; expected one list per actor"
        )
    allowed = set(cfg.envs.team_sizes)
    for i, sizes in enumerate(per):
        if not sizes or set(sizes) - allowed or len(set(sizes)) != len(sizes):
            raise ConfigError(
                f"--actor-team-sizes {text!r}: actor {i} team sizes {sizes} must be distinct and a "
                f"non-empty subset of envs.team_sizes {sorted(allowed)}"
            )
    missing = allowed - {n for sizes in per for n in sizes}
    if missing:
        raise ConfigError(
            f"--actor-team-sizes {text!r}: no actor holds team sizes {sorted(missing)} of "
            f"envs.team_sizes {sorted(allowed)}"
        )
    return per


@dataclass
class IterationRecord:
    iteration: int
    metrics: dict[str, Any]


@dataclass
class ServiceRun:
    """One distributed run: start(), run_until(iterations), stop(). Used by the launcher,
    `teamhoi bench pipeline` and the integration tests (which share one Ray session)."""

    cfg: Any
    settings: ServiceSettings
    actor_team_sizes: list[list[int]]
    run_dir: Path | None = None
    manage_ray: bool = True  # init/shutdown Ray here (False: the caller owns the session)
    actor_options: dict = field(default_factory=dict)
    redis: Any = None
    learner: ServiceView | None = None  # LearnerService in this process, else a RemoteService
    disc: ServiceView | None = None  # DiscriminatorService / RemoteService; None without AMP
    actors: list = field(default_factory=list)
    groups: list = field(default_factory=list)  # learner-group leaders (learner.replicas, amp.replicas > 1)
    records: list[IterationRecord] = field(default_factory=list)
    actor_restarts: int = 0
    resume: bool = False  # continue from the newest checkpoints in run_dir/learner, run_dir/discriminator
    # cluster: the actor count comes from the Ray cluster's CPUs (actor_team_sizes is then
    # filled in by start() once the workers have joined)
    actors_from_cluster: bool = False
    start_updates: int = 0  # updates done before this process (resume)
    start_samples: int = 0
    disc_start_updates: int = 0
    # The learner and the discriminator as supervised processes (`teamhoi train --local`);
    # False: in this process (tests and benchmarks that look inside the services).
    supervised: bool = False
    supervisor: Any = None
    _ray_started: bool = False

    # ------------------------------------------------------------------ start
    def start(self) -> ServiceRun:
        if self.cfg.torch_threads:  # the services' learners run in this process
            torch.set_num_threads(self.cfg.torch_threads)
        # Ray first: its processes are forked before this process runs any gRPC threads.
        self._start_ray()
        if self.actors_from_cluster:
            n = self._cluster_actor_count()
            self.actor_team_sizes = parse_actor_team_sizes(None, self.cfg, n)
        if self.settings.external_services:
            self._attach_external_services()
            self._publish_actor_count()
            self._start_actors()
            return self
        if not self.settings.credentials.tokens:
            # Local mode: random secrets per run and per role, known only to this process, which
            # hands each service and actor its own (ServiceSettings.for_role, docs/reliability.md
            # "Least privilege"); the user sets nothing up.
            creds = RunCredentials.generate()
            if self.settings.redis_url is not None:  # the user's Redis: its URL is every role's
                creds = creds.only(tokens=creds.tokens, group_secret=True)
            self.settings = replace(self.settings, credentials=creds, auth_token=creds.tokens[Role.LAUNCHER])
        if self.settings.redis_url is None:
            # loopback only, one ACL user per role; this process keeps the admin's URL
            # kept alive: a SIGKILLed Redis comes back on the same port with the same passwords
            self.redis = (
                RedisServer(credentials=self.settings.credentials, prefix=self.settings.key_prefix).start().keep_alive()
            )
            self.settings = replace(self.settings, redis_url=self.redis.url)
            log.info("started redis-server on %s:%d", self.redis.host, self.redis.port)
        n_actors = len(self.actor_team_sizes)
        if self.supervised:
            self._start_supervised_services()
            self._start_actors()
            return self
        built = build_run_learners(self.cfg)
        learner_counters, disc_counters = self._load_checkpoints(built) if self.resume else ({}, {})
        if self.cfg.init_from and not self.resume:
            record_init(
                self.run_dir or ".",
                init_learners(built.ppo, built.disc, load_init_source(self.cfg.init_from), self.cfg),
            )
        self._reset_redis_state()
        self._start_learner_groups(built)

        # the caps the supervised services read too ($TEAMHOI_MAX_ACTORS ...), sized from the run
        limits = InputLimits.from_env(actors=n_actors)
        self.learner = LearnerService(
            self.cfg,
            built.ppo,
            self.settings.for_role(Role.LEARNER),
            expected_actors=n_actors,
            run_dir=self.run_dir,
            callbacks=built.callbacks,
            limits=limits,
        )
        self.learner.restore_counters(learner_counters)
        self.learner.start()
        if built.disc is not None:
            self.disc = DiscriminatorService(
                self.cfg,
                built.disc,
                self.settings.for_role(Role.DISCRIMINATOR),
                expected_actors=n_actors,
                proprio_dim=built.proprio_dim,
                action_dim=built.action_dim,
                start_round=int(built.ppo.policy_version),
                run_dir=self.run_dir,
                limits=limits,
            )
            self.disc.restore_counters(disc_counters)
            self.disc.start()
        self._start_actors()
        return self

    def _start_learner_groups(self, built) -> None:
        """learner.replicas / amp.replicas > 1: the learners become rank 0 of local groups of
        follower processes (services.update.learner_group; docs/services.md)."""
        self.groups = lead_groups(
            built,
            self.cfg,
            ("ppo", "disc"),
            join_timeout_s=self.settings.group_join_timeout_s,
            secret=group_secret(self.settings),
            ingress_settings=self.settings.for_role(Role.LEARNER),
        )

    def _load_checkpoints(self, built) -> tuple[dict, dict]:
        """--resume: the learners' states from the newest checkpoints of the run folder.

        The policy continues bit-exactly (networks, normalisers, optimiser, shuffling RNG,
        version); the discriminators from their newest checkpoint, which may be a round
        older than the learner's when the run stopped between the two (the discriminator then
        simply continues with the learner's next round). The actors' environments start
        new episodes: unlike --single-process, a resumed service run is not bit-exact."""
        if self.run_dir is None:
            raise ValueError("resume needs a run folder (train.output_dir)")
        found = load_newest(self.run_dir, "policy")
        if found is None:
            raise FileNotFoundError(f"--resume: no policy checkpoint (policy/ckpt_*.pt) in {self.run_dir}")
        state = found[1]
        PolicyLearning(built.ppo, built.callbacks).load_state_dict(state)  # the learner service's component
        learner_counters = dict(state.get("counters", {}))
        disc_counters: dict = {}
        if built.disc is not None:
            dfound = load_newest(self.run_dir, "discriminator")
            if dfound is None:
                raise FileNotFoundError(f"--resume: no discriminator checkpoint in {self.run_dir / 'discriminator'}")
            DiscriminatorLearning(built.disc).load_state_dict(dfound[1])
            disc_counters = dict(dfound[1].get("counters", {}))
        self.start_updates = int(learner_counters.get("updates", 0))
        self.disc_start_updates = int(disc_counters.get("updates", 0))
        self.start_samples = int(learner_counters.get("samples", 0))
        log.info(
            "resuming at policy v%d (%d updates, %d samples)",
            built.ppo.policy_version,
            self.start_updates,
            self.start_samples,
        )
        return learner_counters, disc_counters

    def _start_supervised_services(self) -> None:
        """The learner and the discriminator as their own processes under a supervisor; they
        resume from the run folder's newest checkpoints themselves (--resume, and after a
        restart). A fresh run refuses a folder that already holds service checkpoints."""
        if self.run_dir is None:
            raise ValueError("supervised services need a run folder (train.output_dir)")
        kinds = ["learner"] + (["discriminator"] if self.cfg.uses_amp() else [])  # the services
        index = run_index(self.run_dir)
        if not self.resume:
            old = [str(c.path) for k in kinds if (c := index.newest(CHECKPOINT_KIND[k]))]
            if old:  # `teamhoi train` refuses such a folder before anything starts; this guards other callers
                raise ValueError(
                    f"{self.run_dir} already holds service checkpoints ({', '.join(old)}): pass --resume "
                    "to continue that run, or choose another --output"
                )
        elif index.newest("policy") is None:
            raise FileNotFoundError(f"--resume: no policy checkpoint (policy/ckpt_*.pt) in {self.run_dir}")
        write_config(self.cfg, self.run_dir)  # what the service processes load (--config)
        # For `teamhoi status --run DIR` of this local run: the operator's token, readable by its owner only.
        write_run_token(
            self.run_dir, self.settings.credentials.tokens.get(Role.OPERATOR, self.settings.auth_token) or ""
        )
        self._reset_redis_state()
        self.supervisor = ServiceSupervisor(
            self.cfg, self.settings, self.run_dir, len(self.actor_team_sizes), kinds, on_change=self._services_changed
        )
        s = self.settings
        self.supervisor.start(in_turn=self.resume)  # resumed: the discriminator reads the learner's round
        remotes = {
            kind: RemoteService(
                kind,
                svc.address,
                s.max_message_bytes,
                s.control_deadline_s,
                s.auth_token,
                s.tls,
                down_timeout_s=s.service_down_timeout_s,
            ).wait_ready()
            for kind, svc in self.supervisor.services.items()
        }
        self.learner, self.disc = remotes["learner"], remotes.get("discriminator")
        self.start_updates = int(self.learner.counters.updates)
        self.start_samples = int(self.learner.counters.samples)
        self.disc_start_updates = int(self.disc.counters.updates) if self.disc is not None else 0
        self._services_changed()

    def _services_changed(self) -> None:
        if self.run_dir is not None and self.learner is not None:
            self.write_services_json(self.run_dir / "services.json")

    def _reset_redis_state(self) -> None:
        """Forget weights and actor incarnations a previous run left under this key prefix
        (a reused --redis-url), so actors can only ever fetch this run's weights."""
        r = redis.Redis.from_url(self.settings.redis_url)
        try:
            keys = []
            for pattern in ("policy:*", "discriminator:*", "actor:*"):
                keys += list(r.scan_iter(f"{self.settings.key_prefix}:{pattern}"))
            if keys:
                log.warning("removing %d keys of an earlier run under prefix %r", len(keys), self.settings.key_prefix)
                r.delete(*keys)
        finally:
            r.close()

    def _attach_external_services(self) -> None:
        """Services started by `python -m services.learner|discriminator` (compose): watch them."""
        s = self.settings
        self.learner = RemoteService(
            "learner",
            s.learner_address,
            s.max_message_bytes,
            s.control_deadline_s,
            s.auth_token,
            s.tls,
            down_timeout_s=s.service_down_timeout_s,
        )
        self.learner.wait_ready()
        if self.cfg.uses_amp():
            self.disc = RemoteService(
                "discriminator",
                s.discriminator_address,
                s.max_message_bytes,
                s.control_deadline_s,
                s.auth_token,
                s.tls,
                down_timeout_s=s.service_down_timeout_s,
            ).wait_ready()
        if self.learner.counters.updates:
            raise RuntimeError(
                f"the learner at {s.learner_address} has already made {self.learner.counters.updates} "
                "updates; start fresh services (resuming external services is not implemented)"
            )

    def _cluster_actor_count(self) -> int:
        """Actors the Ray cluster's CPUs hold, read once the CPU total has settled (workers
        join one by one); each worker advertises its CPUs (`ray start --num-cpus`,
        $TEAMHOI_WORKER_CPUS in docker-compose.yml)."""
        settle, per = self.settings.cluster_settle_s, self.settings.actor_num_cpus
        t_end = time.monotonic() + 600.0
        last, since = None, time.monotonic()
        while True:
            cpus = float(ray.cluster_resources().get("CPU", 0.0))
            if cpus != last:
                last, since = cpus, time.monotonic()
            elif cpus >= per and time.monotonic() - since >= settle:
                break
            if time.monotonic() > t_end:
                raise RuntimeError(
                    f"the Ray cluster offers {cpus:g} CPUs after 600 s; an actor needs "
                    f"actor_num_cpus={per:g} (start Ray workers with --num-cpus, $TEAMHOI_WORKER_CPUS)"
                )
            time.sleep(0.5)
        n = int(cpus // per)
        nodes = sum(1 for node in ray.nodes() if node.get("Alive") and node.get("Resources", {}).get("CPU", 0) > 0)
        log.warning(
            "actor count from the Ray cluster: %d CPUs on %d nodes / actor_num_cpus %g = %d actors",
            int(cpus),
            nodes,
            per,
            n,
        )
        return n

    def _publish_actor_count(self) -> None:
        state = RunState(self.settings.redis_url, self.settings.key_prefix)
        try:
            state.publish_num_actors(len(self.actor_team_sizes))
        finally:
            state.close()

    def mark_done(self) -> None:
        """Tell external services that the run is over (they exit 0, services.run.run_state)."""
        if not self.settings.external_services:
            return

        state = RunState(self.settings.redis_url, self.settings.key_prefix)
        try:
            state.mark_done()
        finally:
            state.close()

    def _start_ray(self) -> None:
        if ray.is_initialized():
            return
        if not self.manage_ray:
            raise RuntimeError("ServiceRun(manage_ray=False) needs ray.init() by the caller")
        start_ray(self.settings, len(self.actor_team_sizes))
        self._ray_started = True

    def _actor_class(self):
        # Unlimited Ray restarts; run_until gives an actor up after actor_max_restarts crashes
        # within ACTOR_CRASH_WINDOW_S (a crash loop), not after that many per whole run.
        opts = dict(num_cpus=self.settings.actor_num_cpus, max_restarts=-1, max_task_retries=0, max_concurrency=2)
        if self.settings.ray_address:  # a cluster: one actor per node before two on any (and restarts elsewhere)
            opts["scheduling_strategy"] = "SPREAD"
        opts.update(self.actor_options)
        return ray.remote(**opts)(RolloutWorker)

    def dial_address(self, bound: str) -> str:
        """The address actors dial for a service bound to `bound` (wildcard -> this node)."""
        host, _, port = bound.rpartition(":")
        if host not in ("0.0.0.0", "[::]", "::", ""):
            return bound
        if self.settings.advertise_host:
            return f"{self.settings.advertise_host}:{port}"

        return f"{ray.util.get_node_ip_address()}:{port}"

    def _start_actors(self) -> None:
        cls = self._actor_class()
        cfg_dict = self.cfg.to_dict()
        actor_settings = self.settings.for_role(Role.ACTOR)  # its token and Redis user, no other secret
        learner_addr = self.dial_address(self.learner.address)
        disc_addr = self.dial_address(self.disc.address) if self.disc is not None else None
        for i, sizes in enumerate(self.actor_team_sizes):
            self.actors.append(cls.remote(cfg_dict, i, f"actor-{i}", sizes, actor_settings, learner_addr, disc_addr))

    def service_targets(self) -> list[dict]:
        """file_sd groups of the learner's and the discriminator's metrics endpoints (for
        supervised services: their services.json entries, so both always agree)."""
        if self.supervisor is not None:
            doc = self.services_doc()
            return [
                {
                    "targets": [f"{doc[k]['address'].rpartition(':')[0]}:{doc[k]['metrics_port']}"],
                    "labels": {"job": f"teamhoi-{k}"},
                }
                for k in ("learner", "discriminator")
                if doc.get(k)
            ]
        groups = []
        for svc in (self.learner, self.disc):
            if svc is not None and svc.metrics_server is not None and svc.metrics_server.port:
                if not svc.in_process:  # metrics live on the service's host
                    target = f"{svc.address.rpartition(':')[0]}:{svc.metrics_server.port}"
                else:
                    target = self.dial_address(f"{self.settings.metrics_host}:{svc.metrics_server.port}")
                groups.append({"targets": [target], "labels": {"job": f"teamhoi-{svc.name}"}})
        return groups

    def write_services_json(self, path: Path) -> Path:
        """`<run>/services.json`: where each part of this run lives (tools, Prometheus and tests
        read it; docs/reliability.md), written atomically."""
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.services_doc(), indent=1))
        tmp.replace(path)  # atomic, like the Prometheus targets; rewritten after every service restart
        return path

    def services_doc(self) -> dict:
        """services.json's content: pid is null for a process not on this host; the Redis URL
        is written without its password."""

        def entry(svc):
            if svc is None:
                return None
            child = self.supervisor.services.get(svc.name) if self.supervisor is not None else None
            if child is not None:  # a supervised process of this host
                return {
                    "pid": child.pid,
                    "address": child.address,
                    "metrics_port": child.metrics_port,
                    "incarnation": child.incarnation,
                }
            # not supervised here: the service itself, or a RemoteService of another container / host
            return {
                "pid": os.getpid() if svc.in_process else None,
                "address": self.dial_address(svc.address),
                "metrics_port": svc.metrics_server.port if svc.metrics_server else 0,
                "incarnation": 0,
            }

        doc = {
            "learner": entry(self.learner),
            "discriminator": entry(self.disc),
            "redis": {
                "pid": self.redis.proc.pid if self.redis is not None and self.redis.proc else None,
                "url": redis_url_without_secret(self.settings.redis_url),
                "password_required": bool(urlsplit(self.settings.redis_url or "").password),
            },
        }
        return doc

    # ------------------------------------------------------------------ run
    def run_until(
        self,
        iterations: int,
        on_iteration: Callable[[IterationRecord], None] | None = None,
        timeout_s: float | None = None,
        on_tick: Callable[[ServiceRun], None] | None = None,
    ) -> None:
        """Supervise until the learner has made `iterations` updates (its policy version
        reaches `iterations`)."""
        targets = PrometheusTargets(self, self.run_dir / "prometheus_targets.json") if self.run_dir else None
        stalls = StallReport(self.settings.stall_report_s)
        count_keeper = None
        if self.settings.external_services:  # the services wait for the count (run_state.py)
            run_state = RunState(self.settings.redis_url, self.settings.key_prefix)
            count_keeper = ActorCountKeeper(run_state, len(self.actor_team_sizes))
        try:
            self._supervise(iterations, on_iteration, timeout_s, on_tick, targets, stalls, count_keeper)
        finally:
            if count_keeper is not None:
                count_keeper.state.close()
        self._wait_discriminator(iterations)

    def _supervise(
        self,
        iterations: int,
        on_iteration: Callable[[IterationRecord], None] | None,
        timeout_s: float | None,
        on_tick: Callable[[ServiceRun], None] | None,
        targets: PrometheusTargets | None,
        stalls: StallReport,
        count_keeper: ActorCountKeeper | None,
    ) -> None:
        """`run_until`'s loop: restarts, records, stall reports, the actor count, until the
        learner has made `iterations` updates."""
        crashes: dict[int, list[float]] = {}  # actor -> times of its counted crashes
        # actor -> (time, learner updates) of the first of its loops that failed because a
        # service did not answer, until the learner makes progress again
        outage: dict[int, tuple[float, int]] = {}
        # A killed actor answers ActorUnavailableError until Ray has restarted it; on a loaded
        # machine that is several resubmissions of the same incident, which must count once
        # (measured: four in 5 s exhausted max_restarts 3 while the actor was still coming up).
        last_crash: dict[int, float] = {}
        all_done_at: float | None = None
        runs = {i: a.run.remote(iterations) for i, a in enumerate(self.actors)}
        logged = len(self.records)
        t_last = time.perf_counter()
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            if self.supervisor is not None:
                self.supervisor.poll()  # restarts a dead service (ServiceCrashLoop past the bound)
            for svc in (self.learner, self.disc):
                if svc is not None:
                    svc.refresh()  # a RemoteService tolerates a service that is down (ServiceUnreachable past the bound)
                if svc is not None and svc.failed is not None:
                    raise RuntimeError(f"{svc.name} service failed: {svc.failed!r}") from svc.failed
                if svc is not None:
                    stalls.check(svc, time.monotonic())
            if count_keeper is not None:
                count_keeper.tick(time.monotonic())
            history = self.learner.stats_history
            if logged > len(history):  # the learner came back from an older checkpoint: it redoes these
                log.warning(
                    "learner resumed at update %d: iterations %d..%d are redone",
                    self.start_updates + len(history),
                    self.start_updates + len(history) + 1,
                    self.start_updates + logged,
                )
                del self.records[len(history) :]
                logged = len(history)
            while logged < len(history):
                now = time.perf_counter()
                rec = self._record(logged, history[logged], now - t_last)
                t_last = now
                self.records.append(rec)
                logged += 1
                if on_iteration is not None:
                    on_iteration(rec)
            if self.learner.counters.updates >= iterations:
                break
            if on_tick is not None:
                on_tick(self)
            if targets is not None:
                targets.tick()
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(
                    f"service run: {self.learner.counters.updates}/{iterations} updates after {timeout_s:.0f} s"
                )
            if not runs:
                # Every actor has sent its last round; the learner is finishing its updates
                # (or waiting out the deadline of an actor that died for good).
                if all_done_at is None:
                    all_done_at = time.monotonic()
                if time.monotonic() - all_done_at > self.settings.actor_timeout_s + 60:
                    raise RuntimeError(
                        f"every actor stopped, the learner is at {self.learner.counters.updates}/{iterations} updates"
                    )
                time.sleep(0.05)
                continue
            done, _ = ray.wait(list(runs.values()), num_returns=1, timeout=0.2)
            for ref in done:
                i = next(k for k, v in runs.items() if v == ref)
                try:
                    ray.get(ref)
                    del runs[i]  # reached the budget
                except RayTaskError as exc:
                    if not self._service_outage(i, exc, outage):
                        raise
                    runs[i] = self.actors[i].run.remote(iterations)
                except RayActorError as exc:  # includes ActorDiedError
                    if exc.actor_init_failed:  # a bug or bad config, not a crash: restarting cannot help
                        raise RuntimeError(f"actor-{i} failed to start: {exc}") from exc
                    restarting = (
                        isinstance(exc, ActorUnavailableError)
                        and time.monotonic() - last_crash.get(i, -1e9) < ACTOR_RESTART_GRACE_S
                    )
                    if restarting:  # the same incident: Ray is still bringing the actor back
                        time.sleep(0.5)
                        runs[i] = self.actors[i].run.remote(iterations)
                        continue
                    now = time.monotonic()
                    recent = [t for t in crashes.get(i, []) if now - t < ACTOR_CRASH_WINDOW_S] + [now]
                    crashes[i] = recent
                    last_crash[i] = now
                    if len(recent) > self.settings.actor_max_restarts:
                        log.error(
                            "actor-%d died %d times within %.0f s (actor_max_restarts %d): a crash loop; not "
                            "resubmitting: %s",
                            i,
                            len(recent),
                            ACTOR_CRASH_WINDOW_S,
                            self.settings.actor_max_restarts,
                            exc,
                        )
                        del runs[i]
                        continue
                    self.actor_restarts += 1
                    log.warning("actor-%d crashed (%s); Ray restarts it, resubmitting its loop", i, type(exc).__name__)
                    runs[i] = self.actors[i].run.remote(iterations)

    def _service_outage(self, i: int, exc, outage: dict[int, tuple[float, int]]) -> bool:
        """True when actor i's loop failed only because a service did not answer (its calls
        ran out of retries while the service restarted): the actor is fine, its loop is
        resubmitted. Bounded: service_down_timeout_s without learner progress ends the run."""
        cause = getattr(exc, "cause", None)
        if not (
            isinstance(cause, grpc.RpcError)
            and cause.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
        ):
            return False
        now, updates = time.monotonic(), int(self.learner.counters.updates)
        first = outage.get(i)
        if first is None or updates > first[1]:
            first = outage[i] = (now, updates)
        if now - first[0] > self.settings.service_down_timeout_s:
            log.error("actor-%d: a service has not answered for %.0f s (service_down_timeout_s)", i, now - first[0])
            return False
        log.warning("actor-%d: a service did not answer (%s); resubmitting its loop", i, cause.code().name)
        time.sleep(1.0)
        return True

    def _disc_round_done(self, iterations: int) -> bool:
        """The discriminator trained on the last policy round (after a restart it skips the
        rounds whose windows died with it, so its update count may stay below the learner's)."""
        h = self.disc.stats_history
        return bool(h) and trained_last_round(h[-1], iterations)

    def _wait_discriminator(self, iterations: int, timeout_s: float | None = None) -> None:
        """The discriminator may lag the learner: let it finish the last round's windows.
        Bounded like any wait for a service (service_down_timeout_s): a discriminator that
        restarts now resumes and gets the last round again from the actors, which stay until
        the run stops them (issue 38)."""
        if self.disc is None:
            return
        if timeout_s is None:
            timeout_s = self.settings.service_down_timeout_s
        target = self.disc_start_updates + iterations - self.start_updates
        deadline = time.monotonic() + timeout_s
        while (
            self.disc.counters.updates < target
            and not self._disc_round_done(iterations)
            and time.monotonic() < deadline
        ):
            if self.supervisor is not None:
                self.supervisor.poll()
            self.disc.refresh()
            if self.disc.failed is not None:
                raise RuntimeError(f"discriminator service failed: {self.disc.failed!r}") from self.disc.failed
            time.sleep(0.05)
        if self.disc.counters.updates < target and self._disc_round_done(iterations):
            log.info(
                "discriminator trained the last round in %d of %d updates (a restart skipped the rounds "
                "whose windows died with it)",
                self.disc.counters.updates,
                target,
            )
        elif self.disc.counters.updates < target:
            log.warning(
                "discriminator made %d of %d updates within %.0f s of the learner's last",
                self.disc.counters.updates,
                target,
                timeout_s,
            )

    def _record(self, index: int, stats: dict[str, float], dt: float) -> IterationRecord:
        # The trainers' names (teamhoi.train.core.update_metrics), so both modes log alike.
        m: dict[str, Any] = {}
        rollout = {k: v for k, v in stats.items() if not k.startswith(("ppo/", "service/"))}
        m.update(rollout)
        m.update(update_metrics(ppo={k: v for k, v in stats.items() if k.startswith("ppo/")}))
        if self.disc is not None and self.disc.stats_history.first_kept <= index < len(self.disc.stats_history):
            m.update(
                update_metrics(disc={k: v for k, v in self.disc.stats_history[index].items() if k.startswith("disc/")})
            )
        # Cumulative from the previous record (records are made in update order, and after a
        # redo the list is cut back with the history): O(1) per iteration, not O(iterations).
        prev = self.records[index - 1].metrics["samples"] if 0 < index <= len(self.records) else self.start_samples
        samples = int(prev) + int(stats.get("ppo/samples", 0))
        m.update(
            {
                "iteration": self.start_updates + index + 1,
                "samples": samples,
                "policy_version": int(stats.get("ppo/policy_version", self.start_updates + index + 1)),
                "discriminator_version": self.disc.version if self.disc is not None else 0,
                "samples_per_second": float(stats.get("ppo/samples", 0)) / max(dt, 1e-9),
            }
        )
        return IterationRecord(self.start_updates + index + 1, m)

    # ------------------------------------------------------------------ stop
    def stop(self, service_grace_s: float | None = None) -> None:
        """Stop in reverse start order; every step runs even if an earlier one fails.
        `service_grace_s`: how long the supervised services get after SIGTERM (default
        supervisor.STOP_GRACE_S; after Ctrl-C supervisor.INTERRUPT_GRACE_S)."""
        if self.actors and ray.is_initialized():
            for a in self.actors:
                try:
                    a.stop.remote()
                except Exception:
                    pass
            for a in self.actors:
                try:
                    ray.kill(a, no_restart=True)
                except Exception as exc:
                    log.warning("ray.kill: %s", exc)
            self.actors = []
        for svc in (self.disc, self.learner):
            if svc is not None:
                try:
                    svc.stop()
                except Exception as exc:
                    log.warning("stopping %s: %s", svc.name, exc)
        for group in self.groups:
            try:
                group.close()
            except Exception as exc:
                log.warning("stopping learner group %s: %s", group.kind, exc)
        self.groups = []
        if self.supervisor is not None:
            # SIGTERM: each service checkpoints its last completed update and leaves
            if service_grace_s is None:
                self.supervisor.stop()
            else:
                self.supervisor.stop(service_grace_s)
        if self._ray_started and ray.is_initialized():
            ray.shutdown()
            self._ray_started = False
        if self.settings.node_weight_cache and self.settings.redis_url:
            # this node's copies of the run's weights (Ray kills the actors: none closes its
            # own; a folder another process still uses stays)
            from services.weights.node_weights import remove_node_folder

            remove_node_folder(self.settings.weight_cache_root, self.settings.redis_url, self.settings.key_prefix)
        if self.settings.actor_metrics and self.settings.redis_url:
            # the same for this node's actor metrics (services/wire/node_metrics.py)
            from services.wire.node_folder import remove_folder_if_unused
            from services.wire.node_metrics import metrics_folder

            remove_folder_if_unused(
                metrics_folder(self.settings.weight_cache_root, self.settings.redis_url, self.settings.key_prefix)
            )
        if self.redis is not None:
            # interrupted: Redis holds nothing of record (persistence off), so no long grace
            self.redis.stop(5.0 if service_grace_s is None else 1.0)
            self.redis = None

    # ------------------------------------------------------------------ summary
    @property
    def samples(self) -> int:
        return int(self.learner.counters.samples)

    def done_line(self) -> str:
        return (
            f"done: iterations={self.learner.counters.updates} samples={self.samples} "
            f"policy_version={self.learner.version} "
            f"discriminator_version={self.disc.version if self.disc is not None else 0}"
        )


@dataclass
class StallReport:
    """Logs what a service's round waits for (RoundState.describe: the owed chunks per actor)
    once it made no update for `every_s`, and again every `every_s` while it stays so: a
    stalled run names the actors it waits for (issue 38's chaos stall could not be told
    apart). Asks the service only then (Status stays cheap on the hot path, issue 36)."""

    every_s: float
    _updates: dict[str, int] = field(default_factory=dict)
    _since: dict[str, float] = field(default_factory=dict)
    _reported: dict[str, float] = field(default_factory=dict)
    reports: list[str] = field(default_factory=list)  # the lines logged, newest last (a few kept)

    def check(self, svc: ServiceView, now: float) -> None:
        name, updates = svc.name, svc.counters.updates
        if self._updates.get(name) != updates:
            self._updates[name] = updates
            self._since[name] = self._reported[name] = now
            return
        if now - self._reported[name] < self.every_s or getattr(svc, "is_down", False):
            return  # a service that does not answer has its own warning (RemoteService.refresh)
        self._reported[name] = now
        state = svc.round_state()
        line = (
            f"{name}: no update for {now - self._since[name]:.0f} s (at update {updates}): "
            f"{state.describe() if state is not None else 'its Status does not answer'}"
        )
        log.warning("%s", line)
        self.reports = [*self.reports[-9:], line]


class PrometheusTargets:
    """`<run>/prometheus_targets.json` (file_sd) kept current while the run goes on; every
    group is labelled `run` = the run folder's name (deploy/grafana's `run` variable).

    Every `period_s` each actor is asked for its status (non-blocking: `tick()` is called from
    the supervision loop); the file is rewritten, atomically, whenever the set of answering
    endpoints changes. One actor per node serves the node's metrics (services/wire/node_metrics.py;
    the others answer port 0), so there is one target per node. A node whose serving actor
    starts slowly appears once it answers; when that actor dies, another of the node takes
    over within a round (on the same port where it is free) and the node comes back.
    """

    def __init__(self, run: ServiceRun, path: Path, period_s: float = 2.0, answer_s: float = 1.5):
        self.run, self.path, self.period_s, self.answer_s = run, path, period_s, answer_s
        self._asked: list | None = None
        self._asked_at = -1e9
        self._written: list | None = None
        self.writes = 0

    def tick(self) -> None:
        now = time.monotonic()
        if self._asked is None:
            if now - self._asked_at < self.period_s:
                return
            self._asked = [a.status.remote() for a in self.run.actors]
            self._asked_at = now
            return
        ready, pending = ray.wait(self._asked, num_returns=len(self._asked), timeout=0)
        if pending and now - self._asked_at < self.answer_s:
            return
        targets = []
        for ref in ready:
            try:
                st = ray.get(ref, timeout=0)
            except Exception:  # dead or restarting: not a target now
                continue
            if st.get("metrics_port"):
                targets.append(f"{st['metrics_host']}:{st['metrics_port']}")
        self._asked = None
        groups = self.run.service_targets()
        if targets:
            groups.append({"targets": sorted(targets), "labels": {"job": "teamhoi-actor"}})
        # every series of this run carries run=<run folder name> (the folder that holds this
        # file): the dashboard's `run` variable picks one run among several scraped ones
        groups = [g | {"labels": g["labels"] | {"run": self.path.parent.name}} for g in groups]
        if groups != self._written:
            self.write(groups)

    def write(self, groups: list[dict]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(groups, indent=1))
        tmp.replace(self.path)  # atomic: Prometheus never reads a half-written file
        if self._written is None:
            log.info("prometheus targets: %s", self.path)
        self._written = groups
        self.writes += 1


def settings_for(cfg, args: argparse.Namespace, cluster: bool) -> ServiceSettings:
    base = ServiceSettings()
    if cluster:
        base = replace(
            base,
            ray_address="auto",
            learner_address="0.0.0.0:50051",
            discriminator_address="0.0.0.0:50052",
            metrics_host="0.0.0.0",
            learner_metrics_port=9101,
            discriminator_metrics_port=9102,
        )
    s = ServiceSettings.from_env(base)
    if getattr(args, "redis_url", None):
        s = replace(s, redis_url=args.redis_url)
    if cluster and not s.redis_url:
        raise ValueError("--cluster needs a Redis: pass --redis-url or set $TEAMHOI_REDIS_URL")
    if cluster and not s.auth_token:
        raise ValueError(
            "--cluster needs the launcher's token: set $TEAMHOI_AUTH_TOKEN_FILE (or $TEAMHOI_AUTH_TOKEN; "
            "docs/reliability.md)"
        )
    return s.validate()


def _cluster_run_figures(cfg, args: argparse.Namespace, settings: ServiceSettings):
    """--cluster: the run figures of the environment the services share (settings.RUN_ENV)
    where the command line does not give them. Returns (cfg, actors_from_cluster)."""
    given = {
        key: getattr(args, flag, None)
        for key, flag in (
            ("train.iterations", "iterations"),
            ("train.num_actors", "num_actors"),
            ("train.device", "device"),
        )
    }
    for text in run_overrides_from_env():
        if given.get(text.split("=", 1)[0]) is None:
            apply_override(cfg, text)
    cfg.validate()
    from_cluster = (
        getattr(args, "num_actors", None) is None
        and num_actors_from_env() is None
        and not getattr(args, "actor_team_sizes", None)
        and bool(settings.ray_address)
    )
    return cfg, from_cluster


def write_run_token(run_dir: Path, token: str) -> Path:
    """`<run>/.auth_token` for `teamhoi status --run DIR` of a local run: a new regular file
    of mode 0600 holding the token. An earlier run's file (or a link someone put there) is
    removed, not written through: O_CREAT | O_EXCL | O_NOFOLLOW create the file afresh or
    fail, so the token never lands in a file another user prepared or a link points to."""
    path = Path(run_dir) / ".auth_token"
    path.unlink(missing_ok=True)  # removes a link itself, never its target
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    except FileExistsError:
        raise RuntimeError(
            f"{path} was created by someone else while this run wrote its token; refusing to "
            "write the token (is the run folder writable by other users?)"
        ) from None
    with os.fdopen(fd, "w") as fh:
        os.fchmod(fd, 0o600)  # the mode whatever the umask
        fh.write(token)
    return path


def start_ray(settings: ServiceSettings, num_actors: int) -> None:
    """ray.init for `num_actors` rollout actors (or attach to settings.ray_address). A caller
    that runs several services in turn (`--curriculum`) starts it once: a ServiceRun then
    uses the running session and leaves it up."""
    # Local Ray workers inherit this environment: make the repo importable in them.
    paths = [str(REPO_ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    os.environ["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(paths))
    kwargs: dict[str, Any] = dict(include_dashboard=False, logging_level=logging.WARNING)
    if settings.ray_address:
        ray.init(address=settings.ray_address, **kwargs)
    else:
        use_run_ray_token()
        ray.init(num_cpus=max(1, int(round(num_actors * settings.actor_num_cpus))), **kwargs)
    StopGuard.reinstall()  # ray.init replaced SIGTERM's handler with its own sys.exit


def _report_interrupted(run: ServiceRun, run_dir: Path, signal_name: str, resume_command: str | None) -> None:
    """Mark the run interrupted in its index; print its newest checkpoint and how to resume it."""
    update_index(run_dir, state="interrupted")
    newest = newest_checkpoint(run_dir)
    # The learner's own checkpoint, not the launcher's last view of it: a service finishes
    # the update it is in and checkpoints it when stopped.
    where = (
        f"newest checkpoint {newest.path} (update {newest.iteration}/{run.cfg.iterations})"
        if newest
        else "no checkpoint yet"
    )
    print(f"interrupted ({signal_name}): {where}", flush=True)
    if newest is not None and resume_command:
        print(f"resume with: {resume_command}", flush=True)


def use_run_ray_token() -> None:
    """Token authentication for the local Ray of this run with a token of its own, in this
    process's environment (Ray's processes and workers inherit it): not the user's shared
    ~/.ray/auth_token, which Ray 2.60 otherwise reads, or writes on first use, for every local
    cluster of that user (issue 32 item 5; docs.ray.io "Ray token authentication":
    RAY_AUTH_MODE=token, the token from $RAY_AUTH_TOKEN before $RAY_AUTH_TOKEN_PATH and the
    default file)."""
    os.environ["RAY_AUTH_MODE"] = "token"
    os.environ["RAY_AUTH_TOKEN"] = new_secret()
    os.environ.pop("RAY_AUTH_TOKEN_PATH", None)
    # What Ray itself does when it turns token auth on (ray._private.authentication): this
    # process's cached RayConfig and any token read earlier must see the new environment.
    Config.initialize("")
    AuthenticationTokenLoader.instance().reset_cache()


def launch(cfg, args: argparse.Namespace, cluster: bool) -> int:
    """Entry of `teamhoi train --local/--cluster` (teamhoi/commands/train.py). Exit 0, or
    130 / 143 after SIGINT / SIGTERM (services.run.shutdown: everything stopped within
    HARD_STOP_S, the last completed update checkpointed, the resume command printed)."""
    settings = settings_for(cfg, args, cluster)
    logging.basicConfig(level=settings.log_level, format="%(levelname)s %(name)s: %(message)s")
    actors_from_cluster = False
    if cluster:
        cfg, actors_from_cluster = _cluster_run_figures(cfg, args, settings)
    team_sizes = parse_actor_team_sizes(getattr(args, "actor_team_sizes", None), cfg, getattr(args, "num_actors", None))
    run_dir = Path(cfg.output_dir)
    resume = bool(getattr(args, "resume", False))
    if resume and settings.external_services:
        raise ValueError("--resume with TEAMHOI_EXTERNAL_SERVICES: resume the services themselves (not implemented)")
    write_config(cfg, run_dir)
    update_index(run_dir, mode="cluster" if cluster else "local", iterations=cfg.iterations, state="running")
    run = ServiceRun(
        cfg,
        settings,
        team_sizes,
        run_dir=run_dir,
        resume=resume,
        actors_from_cluster=actors_from_cluster,
        supervised=not cluster,
    )
    finished = False
    logger = None
    with stop_guard() as guard:
        guard.farewell = lambda: _report_interrupted(run, run_dir, guard.name, getattr(args, "resume_command", None))
        try:
            run.start()
            run.write_services_json(run_dir / "services.json")  # supervised: rewritten at every restart
            logger = TrainLogger(
                run_dir,
                cfg.iterations,
                start_iteration=run.start_updates,
                team_sizes=cfg.envs.team_sizes,
                config=cfg.to_dict(),
                tracker=open_tracker(cfg, run_dir, resume),
            )
            if resume:
                logger.print(f"resumed from iteration {run.start_updates} ({run_dir})")
            logger.print(
                f"train: preset={cfg.preset} mode={'cluster' if cluster else 'local'} actors="
                f"{len(run.actor_team_sizes)} team sizes per actor={run.actor_team_sizes} redis={redis_url_without_secret(run.settings.redis_url)} "
                f"learner={run.learner.address} (metrics :{run.learner.metrics_server.port}) discriminator="
                f"{run.disc.address if run.disc else '-'} output={run_dir}"
            )
            logger.print(f"prometheus targets: {run_dir / 'prometheus_targets.json'} (kept current)")
            run.run_until(cfg.iterations, on_iteration=lambda rec: logger.log_iteration(rec.metrics))
            finished = True
            if run.settings.final_scrape_s > 0:
                logger.print(
                    f"keeping the actors up {run.settings.final_scrape_s:g} s for Prometheus' last scrape "
                    "(TEAMHOI_FINAL_SCRAPE_S)"
                )
                time.sleep(run.settings.final_scrape_s)
        except KeyboardInterrupt:
            print(f"interrupted ({guard.name or 'SIGINT'}): stopping actors, services and redis", flush=True)
        finally:
            interrupted = guard.signum is not None
            try:
                if logger is not None:
                    logger.close(plot=not interrupted, interrupted=interrupted)
            finally:
                guard.note_processes()  # Ray's agents are found under its raylet only while that lives
                run.stop(INTERRUPT_GRACE_S if interrupted else None)
    if run.learner is not None:
        print(run.done_line(), flush=True)
    if interrupted and not finished:
        _report_interrupted(run, run_dir, guard.name, getattr(args, "resume_command", None))
        return guard.exit_code
    if finished:  # last: external services leave after this (compose --exit-code-from sees the launcher first)
        update_index(run_dir, state="finished")
        run.mark_done()
    return 0
