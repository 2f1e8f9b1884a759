"""Run one service on its own (a container of the compose deployment):

    python -m services.learner --preset stage1 [--config Y] [--set K=V ...] [--output DIR]
    python -m services.discriminator --preset stage1 ...
    python -m services.learner --follow HOST:PORT      # a learner group follower replica

Addresses and ports come from the environment (`ServiceSettings.from_env`, cluster
defaults: learner 0.0.0.0:50051 / metrics 9101, discriminator 0.0.0.0:50052 / metrics 9102);
`TEAMHOI_REDIS_URL` is required. The run figures every process must share come from the
same environment as the launcher's (`settings.RUN_ENV`: TEAMHOI_ITERATIONS,
TEAMHOI_NUM_ACTORS, TEAMHOI_DEVICE; `--set` still wins). The device defaults to `auto`
(CUDA when the container sees a GPU, docker-compose.gpu.yml).

Both processes build the run's learners with the trainer core (`build_run_learners`,
`teamhoi.train.core.build_learners`), so they start from the same v0 as every other mode. The launcher
runs with `TEAMHOI_EXTERNAL_SERVICES=1 teamhoi train --cluster ...` and only starts actors.
The run ends by itself: after the last iteration's update (and its final checkpoint) the
service waits for the launcher's "done" (services.run.run_state) and exits 0; SIGTERM /
SIGINT stop it earlier (exit 0 too: an operator's stop is not a failure).

Restarts (docs/reliability.md): when the run folder holds a checkpoint of the service's kind
(`<output>/policy/` for the learner, `<output>/discriminator/`) the service resumes
from the newest one (weights, optimiser, RNG, counters), so a process restarted after a crash
(the local supervisor, compose `restart: on-failure`) continues where its last checkpoint
left off instead of at v0; it publishes that version with rewind (versions above it, left by
the dead process, are deleted in the same transaction, so nothing it serves is pruned) and
actors follow it back. A resumed discriminator takes the windows of the round the actors
are collecting (the learner's newest version in Redis) or its checkpoint's round, whichever
is newer: the windows sent to the dead process are gone with it.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading
import time
from pathlib import Path

import torch

from services.discriminator.server import DiscriminatorService
from services.learner.server import LearnerService
from services.run.run_state import RunState
from services.run.supervisor import report_ports
from services.update.assembler import UNKNOWN_ACTORS
from services.update.chunk_service import trained_to_the_end
from services.update.learner_group import LearnerGroupError, follow, group_secret, lead_groups
from services.update.learners import build_run_learners
from services.weights.weight_store import WeightPermissionDenied, WeightStore
from services.wire.limits import InputLimits
from services.wire.settings import ServiceSettings, num_actors_from_env, run_overrides_from_env, scrub_credentials
from teamhoi.config import load_config
from teamhoi.train.checkpoint import load_newest
from teamhoi.train.core import DiscriminatorLearning, PolicyLearning
from teamhoi.train.init_from import init_learners, load_init_source, record_init

log = logging.getLogger(__name__)
# After its last update a service keeps answering Status until the launcher has read the
# final statistics and marked the run done; past this it leaves anyway (launcher gone).
LINGER_AFTER_LAST_UPDATE_S = 300.0
DONE_GRACE_S = 5.0

CLUSTER_DEFAULTS = ServiceSettings(
    learner_address="0.0.0.0:50051",
    discriminator_address="0.0.0.0:50052",
    metrics_host="0.0.0.0",
    learner_metrics_port=9101,
    discriminator_metrics_port=9102,
)


def main(kind: str, argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=f"python -m services.{kind}", description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="smoke")
    parser.add_argument("--config", default=None)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--output", default=None, help="run folder for this service's checkpoints")
    parser.add_argument(
        "--follow",
        default=None,
        metavar="HOST:PORT",
        help="run as a follower replica of the learner group whose leader (this service run with "
        "learner.group_address / amp.group_address = HOST:PORT) listens there; the run's config "
        "comes from the leader (--preset, --config, --set are ignored)",
    )
    args = parser.parse_args(argv)
    if args.follow is not None:
        return follow_main(kind, args.follow)

    # Precedence: the service's default device (auto) < the run figures of the environment <
    # --output / --set on the command line.
    overrides = (
        ["train.device=auto"]
        + run_overrides_from_env()
        + list(args.overrides)
        + ([f"train.output_dir={args.output}"] if args.output else [])
    )
    cfg = load_config(args.preset, args.config, overrides)
    settings = ServiceSettings.from_env(CLUSTER_DEFAULTS)

    scrub_credentials()  # read once: the local followers it spawns (lead_groups) inherit no secret
    logging.basicConfig(level=settings.log_level, format=f"%(levelname)s {kind} %(name)s: %(message)s")
    if not settings.redis_url:
        raise SystemExit(f"services.{kind}: set $TEAMHOI_REDIS_URL (e.g. redis://redis:6379/0)")
    if not settings.caller_tokens():
        raise SystemExit(
            f"services.{kind}: set the callers' tokens, $TEAMHOI_ACTOR_TOKEN_FILE, "
            "$TEAMHOI_LAUNCHER_TOKEN_FILE, $TEAMHOI_OPERATOR_TOKEN_FILE (or one $TEAMHOI_AUTH_TOKEN for "
            "every caller): every call to a service must carry one (docs/reliability.md)"
        )
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)

    state = RunState(settings.redis_url, settings.key_prefix)
    fixed_actors = num_actors_from_env()
    # caps, $TEAMHOI_MAX_ACTORS etc. (docs/reliability.md); the actor cap sized from the run's
    # count when it is known here ($TEAMHOI_NUM_ACTORS, else train.num_actors)
    limits = InputLimits.from_env(actors=fixed_actors if fixed_actors is not None else int(cfg.num_actors))
    if kind not in ("learner", "discriminator"):
        raise ValueError(f"kind must be 'learner' or 'discriminator', got {kind!r}")
    built = build_run_learners(cfg)
    run_dir = Path(cfg.output_dir)
    resumed = resume_learner(kind, built, run_dir)
    redone = _redone_updates(kind, settings, built) if resumed is not None else None
    if kind == "learner" and resumed is None:  # one of the two clears: the discriminator may start later
        state.reset()  # and must not erase a count the launcher already published; a restart keeps it
    if cfg.init_from and resumed is None:  # --set init_from=RUN: every mode starts a stage the same way (spec 9)
        record_init(run_dir, init_learners(built.ppo, built.disc, load_init_source(cfg.init_from), cfg))

    # learner.replicas / amp.replicas > 1: follower processes on this node, or joining the
    # group address from other nodes (docs/services.md "Learner group")
    groups = lead_groups(
        built,
        cfg,
        ("ppo",) if kind == "learner" else ("disc",),
        join_timeout_s=settings.group_join_timeout_s,
        secret=group_secret(settings),
        ingress_settings=settings,
    )
    # Until the launcher publishes the count (TEAMHOI_NUM_ACTORS empty) no first update can start.
    expected = fixed_actors if fixed_actors is not None else UNKNOWN_ACTORS
    if kind == "learner":
        svc = LearnerService(
            cfg,
            built.ppo,
            settings,
            expected_actors=expected,
            run_dir=run_dir,
            limits=limits,
            callbacks=built.callbacks,
        )
    else:
        if built.disc is None:
            raise SystemExit(
                "services.discriminator: this config trains no discriminators (amp.enabled false or the mover body)"
            )
        start_round = 0
        if resumed is not None:
            policy = WeightStore(settings.redis_url, "policy", prefix=settings.key_prefix)
            try:
                live = policy.latest_version()
            finally:
                policy.close()
            # The round the actors collect (the learner's newest version), but never past the
            # run's last round: a discriminator restarted after the learner's final update must
            # still train on that round, whose windows the actors send it again (they stay until
            # the launcher stops them, services.actor.worker `_await_the_end`; issue 38).
            resumed_round = int(resumed.get("round", 0))
            start_round = max(resumed_round, min(int(live or 0), cfg.iterations - 1))
            if start_round > resumed_round:  # their windows died with the process; the learner trained them once
                log.info(
                    "discriminator: resumed at round %d, the actors collect round %d: %d round(s) skipped",
                    resumed_round,
                    start_round,
                    start_round - resumed_round,
                )
        svc = DiscriminatorService(
            cfg,
            built.disc,
            settings,
            expected_actors=expected,
            proprio_dim=built.proprio_dim,
            action_dim=built.action_dim,
            run_dir=run_dir,
            limits=limits,
            start_round=start_round,
        )
    if resumed is not None:
        svc.restore_counters(resumed.get("counters", {}))
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())

    try:
        svc.start()
    except WeightPermissionDenied as exc:  # its Redis user's rights: a configuration error, one line
        raise SystemExit(f"services.{kind}: {exc}") from None

    report_ports(svc.port, svc.metrics_server.port)  # to a local supervisor: the ports this process bound
    resumed_at = f" (resumed at update {svc.counters.updates})" if resumed is not None else ""
    if redone is not None:
        resumed_at += f", {redone} updates redone"
    print(
        f"{kind} serving on {svc.address}, metrics :{svc.metrics_server.port}, version {svc.version}{resumed_at}, "
        f"device {cfg.resolved_device()}, iterations {cfg.iterations}, actors "
        f"{fixed_actors if fixed_actors is not None else 'from the launcher'}",
        flush=True,
    )
    finished = False
    try:
        code = _serve_until_done(kind, svc, cfg, state, stop, fixed_actors is None)
        finished = code == 0
        return code
    finally:
        svc.stop()
        for group in groups:
            group.close(stop_followers=finished)  # a failing leader leaves its followers to be restarted
        state.close()


def follow_main(kind: str, address: str) -> int:
    """`python -m services.<kind> --follow HOST:PORT`: one follower replica of the service's
    learner group (services.update.learner_group.follow). Needs no Redis: it talks to its
    leader only, with the group secret derived from the run's auth token. Exit 0 when the leader stops the group, 1 when the
    leader or another replica is lost (compose `restart: on-failure` then joins it again)."""
    settings = ServiceSettings.from_env(CLUSTER_DEFAULTS)
    logging.basicConfig(level=settings.log_level, format=f"%(levelname)s {kind}-replica %(name)s: %(message)s")
    group = {"learner": "ppo", "discriminator": "disc"}[kind]
    print(f"{kind} replica: following the {kind} group at {address}", flush=True)
    try:
        return follow(
            group,
            address,
            join_timeout_s=settings.group_join_timeout_s,
            secret=group_secret(settings),
            settings=settings,
        )
    except LearnerGroupError as exc:
        print(f"{kind} replica: {exc}", flush=True)
        return 1


def _redone_updates(kind: str, settings, built) -> int | None:
    """Updates a resumed service makes a second time: its weight set's newest version in
    Redis (what the killed process had published, one version per update) minus the
    checkpoint's. None when Redis holds none (it was restarted too: empty) or cannot be read."""
    from services.weights.weight_store import WeightStore

    version = int(built.ppo.policy_version) if kind == "learner" else int(built.disc.discriminator_version)
    store = None
    try:
        store = WeightStore(
            settings.redis_url, "policy" if kind == "learner" else "discriminator", prefix=settings.key_prefix
        )
        live = store.latest_version()
    except Exception as exc:  # noqa: BLE001 - a figure for the log only; the service starts anyway
        log.warning("%s: could not read the published version from Redis: %s", kind, type(exc).__name__)
        return None
    finally:
        if store is not None:
            store.close()
    return None if live is None else max(0, int(live) - version)


# The checkpoint kind each service writes and resumes from (teamhoi.train.checkpoint_index).
CHECKPOINT_KIND = {"learner": "policy", "discriminator": "discriminator"}


def resume_learner(kind: str, built, run_dir: Path) -> dict | None:
    """Load the newest checkpoint of the service's kind in the run folder (`<run>/policy/`
    for the learner, `<run>/discriminator/`; an earlier layout's too) that loads into the
    built learner (weights_only load, teamhoi.train.checkpoint.load_newest). Returns the
    checkpoint (counters, round), or None when the run holds none (a fresh start at v0)."""
    # The newest that loads: a truncated newest file beside a good older one falls back (said in one line).
    found = load_newest(run_dir, CHECKPOINT_KIND[kind], announce=lambda line: log.warning("%s: %s", kind, line))
    if found is None:
        return None
    path, state = found[0].path, found[1]
    if kind == "learner":
        # the learner component's state: the policy and the callbacks' (the snapshot
        # selection's window and best so far)
        PolicyLearning(built.ppo, built.callbacks).load_state_dict(state)
        version = int(built.ppo.policy_version)
    else:
        if built.disc is None:
            raise SystemExit(
                f"services.discriminator: {path} is a discriminator checkpoint but this config trains no discriminators"
            )
        DiscriminatorLearning(built.disc).load_state_dict(state)
        version = int(built.disc.discriminator_version)
    counters = state.get("counters", {})
    log.warning(
        "%s: resuming from %s: version %d, %d updates, %d samples",
        kind,
        path,
        version,
        int(counters.get("updates", 0)),
        int(counters.get("samples", 0)),
    )
    return state


def _serve_until_done(kind: str, svc, cfg, state, stop: threading.Event, actors_from_launcher: bool) -> int:
    """Serve until the run is over (0), the update loop fails (1) or a signal arrives (0)."""
    last_update_at = None
    supervisor = os.environ.get("TEAMHOI_SUPERVISOR_PID", "").strip()
    while not stop.wait(1.0):
        if supervisor and os.getppid() != int(supervisor):  # the local launcher died: nothing to serve
            print(f"{kind}: supervisor (pid {supervisor}) gone; exiting", flush=True)
            return 0
        if svc.failed is not None:
            log.error("%s update loop failed: %r", kind, svc.failed)
            return 1
        if actors_from_launcher and svc.assembler.expected_actors == UNKNOWN_ACTORS:
            n = state.num_actors()
            if n is not None:
                svc.assembler.expected_actors = n
                print(f"{kind}: {n} actors (from the launcher)", flush=True)
        if trained_to_the_end(svc.counters.updates, svc.last_stats, cfg.iterations):
            if last_update_at is None:
                last_update_at = time.monotonic()
                print(
                    f"{kind}: last update {svc.counters.updates}/{cfg.iterations} done, the run's last round "
                    f"(final checkpoint in {cfg.output_dir}); waiting for the launcher",
                    flush=True,
                )
            if state.done():
                # a moment for the launcher to exit first: `docker compose up
                # --exit-code-from launcher` must see the launcher's exit, not this one
                stop.wait(DONE_GRACE_S)
                print(f"{kind}: run done, exiting", flush=True)
                return 0
            if time.monotonic() - last_update_at > LINGER_AFTER_LAST_UPDATE_S:
                log.warning(
                    "%s: no 'done' from the launcher %.0f s after the last update; exiting",
                    kind,
                    LINGER_AFTER_LAST_UPDATE_S,
                )
                return 0
    print(f"{kind}: stopped by signal at update {svc.counters.updates}/{cfg.iterations}", flush=True)
    return 0
