"""`teamhoi bench ingest --fake-actors 64,256,1024,4096`: what ingesting chunks costs the
learner and discriminator services per agent-step, as the actor count grows (issue 36).

For each count a learner and a discriminator service are started, each in its own process
(as `teamhoi train --local` runs them), around a stub update: the real servicers, codec,
validation, assembler, Status and weight publication (to a private redis-server on
127.0.0.1), but the update only counts the batch and advances the version, and a decoded
chunk is dropped once decoded (the batch of thousands of actors would not fit this
machine; holding it costs memory, not CPU). A third process runs the fake actors: asyncio
gRPC clients on 127.0.0.1 that register as actors do and, round after round, send the
learner chunk and the AMP batch of one real chunk (collected once by a real sampler and
encoded once by the real codec; each send only splices its own id in), each actor at a
random moment within `--spread-s` of the round's start, then wait for the next policy
version as actors do (max_policy_lag 0).

Figures (per count, over the rounds after a warm-up round): the CPU-seconds each service
process used (time.process_time of that process: every gRPC and update thread; not wall
time, so a loaded machine does not spoil them) divided by the agent-steps it received,
and the p99 latency of a Submit as the fake actors saw it (wall time: this one is
sensitive to the machine's load). Bounded: `--rounds` rounds per count and
`--time-limit-s` per count. Last line:
`ingest: 4096 actors X us/agent-step (64 actors Y), p99 submit Z ms` (X and Y: the costlier
stream's figure, per stream as issue 36 states its goal; the table has both and their sum).

Before the counts, the transport's own share: a bare gRPC server (the services' server
options and handler threads, no servicer: it answers every call with an empty reply, its
request never parsed) receives the same two messages `TRANSPORT_SENDS` times each from one
client, and its CPU-seconds per agent-step are printed as the floor that no decode or
servicer work can go below (`transport: ...`).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import multiprocessing as mp
import os
import random
import resource
import time
from types import SimpleNamespace

from teamhoi.commands.argtypes import positive_int
from teamhoi.config import TrainConfig, load_config

LOOPBACK = "127.0.0.1"


def _counts(text: str) -> list[int]:
    try:
        out = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated actor counts, e.g. 64,256") from None
    if not out or any(c < 1 for c in out):
        raise argparse.ArgumentTypeError(f"{text!r}: actor counts must be positive integers")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--fake-actors",
        type=_counts,
        default=[64, 256, 1024, 4096],
        metavar="N,N,...",
        help="actor counts to measure (default 64,256,1024,4096)",
    )
    parser.add_argument(
        "--preset", default="finetune", help="config preset of the chunk and services (default finetune)"
    )
    parser.add_argument("--team-size", type=positive_int, default=8, help="team size of the chunk (default 8)")
    parser.add_argument(
        "--envs",
        type=positive_int,
        default=4,
        help="environments per actor chunk (default 4: 1,024 agent-steps at n = 8, T = 32, about "
        "0.7 s of one actor core)",
    )
    parser.add_argument("--horizon", type=positive_int, default=32, help="steps per chunk (default 32, spec 8)")
    parser.add_argument(
        "--rounds", type=positive_int, default=3, help="measured rounds per count (default 3; one warm-up round more)"
    )
    parser.add_argument(
        "--spread-s",
        type=float,
        default=2.0,
        help="actors send within this many seconds of a round's start (default 2.0)",
    )
    parser.add_argument("--time-limit-s", type=float, default=300.0, help="wall-time bound per count (default 300)")


# ---------------------------------------------------------------------------- service processes


def _stub_services():
    """The two service classes with the update stubbed out (module docstring)."""
    # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
    import torch

    from services.discriminator.server import DiscriminatorService
    from services.learner.server import LearnerService

    class _Stub:
        def update(self, batch):
            self.count_samples(batch)
            return {"service/chunks": float(len(batch.items)), "service/round": float(batch.round)}

        def weights(self):
            return {"w": torch.zeros(4)}

        def modules_to_check(self):
            return {}

        def snapshot(self):
            return None

        def restore(self, snap):
            pass

        def checkpoint(self, updates, force=False):
            return False

    class StubLearner(_Stub, LearnerService):
        def decode(self, request):
            key, _, steps = LearnerService.decode(self, request)
            return key, None, steps

        def update(self, batch):
            stats = _Stub.update(self, batch)
            self.ppo.policy_version = self.version + 1
            return stats

    class StubDiscriminator(_Stub, DiscriminatorService):
        def decode(self, request):
            key, _, steps = DiscriminatorService.decode(self, request)
            return key, None, steps

        def update(self, batch):
            stats = _Stub.update(self, batch)
            self.disc.discriminator_version = self.version + 1
            return stats

    return StubLearner, StubDiscriminator


def _serve(
    kind: str,
    cfg_dict: dict,
    dims: tuple[int, int],
    redis_url: str,
    prefix: str,
    actors: int,
    time_limit_s: float,
    conn,
) -> None:
    """One stub service in this (spawned) process; answers 'cpu' and 'stop' on `conn`."""

    logging.basicConfig(level=logging.WARNING)
    # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
    from services.wire.limits import InputLimits
    from services.wire.settings import ServiceSettings

    cfg = TrainConfig.from_dict(cfg_dict)
    proprio_dim, action_dim = dims
    settings = ServiceSettings(
        redis_url=redis_url,
        key_prefix=prefix,
        metrics_host=LOOPBACK,
        learner_address=f"{LOOPBACK}:0",
        discriminator_address=f"{LOOPBACK}:0",
        checkpoint_every_s=0.0,
        actor_metrics=False,
        # a round may take longer than the default deadline when one
        # process decodes thousands of chunks: measure, do not deregister
        actor_timeout_s=max(120.0, time_limit_s),
    )
    limits = InputLimits(max_actors=max(actors, InputLimits.max_actors))
    StubLearner, StubDiscriminator = _stub_services()
    if kind == "learner":
        ppo = SimpleNamespace(
            net_cfg=SimpleNamespace(proprio_dim=proprio_dim, action_dim=action_dim, log_std=cfg.network.log_std),
            policy_version=0,
        )
        svc = StubLearner(cfg, ppo, settings, expected_actors=actors, limits=limits)
    else:
        svc = StubDiscriminator(
            cfg,
            SimpleNamespace(discriminator_version=0),
            settings,
            expected_actors=actors,
            proprio_dim=proprio_dim,
            action_dim=action_dim,
            limits=limits,
        )
    svc.start()
    conn.send(("ready", svc.port))
    try:
        while True:
            cmd = conn.recv()
            if cmd == "cpu":
                c = svc.counters
                conn.send(
                    (
                        time.process_time(),
                        c.accepted,
                        c.samples,
                        c.updates,
                        c.invalid,
                        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                    )
                )
            elif cmd == "stop":
                break
    finally:
        svc.stop(grace_s=1.0)
        conn.send("stopped")


# ---------------------------------------------------------------------------- fake actors


def _fake_actors(
    count: int, ports: tuple[int, int], payload: dict, rounds: int, spread_s: float, time_limit_s: float, conn
) -> None:
    """`count` asyncio actors (module docstring); reports per-Submit latencies on `conn`."""

    # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
    import grpc

    from services.wire.grpc_util import DISCRIMINATOR_SERVICE, LEARNER_SERVICE, channel_options
    from services.wire.proto import service_pb2, trajectory_pb2

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))  # two sockets per fake actor
    opts = channel_options(payload["max_message_bytes"])
    group, n, E = payload["env_group"], payload["team_size"], payload["num_envs"]

    def id_suffix(cls, actor: str, version: int, learner: bool) -> bytes:
        # Fields serialised after the pre-encoded message override it (protobuf merge): the
        # payload bytes are encoded once, each send adds only its own id.
        m = cls()
        m.id.actor_id, m.id.env_group, m.id.policy_version = actor, group, version
        if learner:
            m.policy_version = version
        return m.SerializeToString()

    async def main():
        rng = random.Random(0)
        chans = []

        def stub(port, service, method, reply):
            ch = grpc.aio.insecure_channel(f"{LOOPBACK}:{port}", options=opts)
            chans.append(ch)
            return ch.unary_unary(
                f"/{service}/{method}", request_serializer=None, response_deserializer=reply.FromString
            )

        names = [f"fake-{i}" for i in range(count)]
        learner = [stub(ports[0], LEARNER_SERVICE, "SubmitChunk", service_pb2.SubmitReply) for _ in names]
        disc = [stub(ports[1], DISCRIMINATOR_SERVICE, "SubmitWindows", service_pb2.SubmitReply) for _ in names]
        reg_l = stub(ports[0], LEARNER_SERVICE, "Register", service_pb2.RegisterReply)
        reg_d = stub(ports[1], DISCRIMINATOR_SERVICE, "Register", service_pb2.RegisterReply)
        status = stub(ports[0], LEARNER_SERVICE, "Status", service_pb2.ServiceStatus)
        status_d = stub(ports[1], DISCRIMINATOR_SERVICE, "Status", service_pb2.ServiceStatus)
        sem = asyncio.Semaphore(256)  # registrations in flight

        async def register(name):
            req = service_pb2.RegisterRequest(actor_id=name)
            req.groups.add(env_group=group, team_size=n, num_envs=E, table=payload["table"])
            async with sem:
                await reg_l(req.SerializeToString(), timeout=120)
                await reg_d(req.SerializeToString(), timeout=120)

        await asyncio.gather(*(register(x) for x in names))
        lat: list[float] = []
        deadline = time.monotonic() + time_limit_s

        errors: list[str] = []
        # Sends in flight at once from this process (each holds its message): the bound keeps
        # the fake actors' memory in check; a latency counts from the moment the actor would
        # have sent, so waiting here is part of it, as waiting in a server queue would be.
        in_flight = asyncio.Semaphore(256)

        async def actor(i, r, out):
            t0 = time.perf_counter() + rng.random() * spread_s
            await asyncio.sleep(max(0.0, t0 - time.perf_counter()))
            try:
                async with in_flight:
                    await learner[i](
                        payload["learner"] + id_suffix(trajectory_pb2.TrajectoryChunk, names[i], r, True), timeout=600
                    )
                t1 = time.perf_counter()
                async with in_flight:
                    await disc[i](
                        payload["amp"] + id_suffix(trajectory_pb2.AmpWindowBatch, names[i], r, False), timeout=600
                    )
                out.extend((t1 - t0, time.perf_counter() - t1))
            except grpc.aio.AioRpcError as exc:
                errors.append(f"{exc.code().name}: {exc.details()}")

        async def wait_version(fn, v):
            while (await fn(service_pb2.StatusRequest(history_from=-1).SerializeToString(), timeout=60)).version < v:
                if time.monotonic() > deadline:
                    raise TimeoutError
                await asyncio.sleep(0.02)

        done = 0
        try:
            for r in range(rounds + 1):
                if r == 1:  # after the warm-up round
                    conn.send("measure")
                    conn.recv()
                out: list[float] = []
                await asyncio.gather(*(actor(i, r, out) for i in range(count)))
                await wait_version(status, r + 1)  # the learner's next version: the actors' next round
                if r >= 1:
                    lat.extend(out)
                    done += 1
                if time.monotonic() > deadline or errors:
                    break
            await wait_version(status_d, rounds + 1)
        except TimeoutError:
            pass
        for ch in chans:
            await ch.close()
        return lat, done, errors

    lat, done, errors = asyncio.run(main())
    conn.send(("done", lat, done, errors))


# ---------------------------------------------------------------------------- transport floor

TRANSPORT_SENDS = 60  # messages of each stream sent to the bare server (after 10 unmeasured)


def _bare_server(max_message_bytes: int, workers: int, conn) -> None:
    """A gRPC server with the services' options that answers SubmitChunk and SubmitWindows
    with an empty reply and reads nothing of the request (`_transport_floor`)."""
    # deferred: grpc, loaded only where this runs
    import grpc

    from services.wire.grpc_util import DISCRIMINATOR_SERVICE, LEARNER_SERVICE, bind, make_server

    def empty(request: bytes, context) -> bytes:
        return b""

    server = make_server(max_message_bytes, workers)
    for service, method in ((LEARNER_SERVICE, "SubmitChunk"), (DISCRIMINATOR_SERVICE, "SubmitWindows")):
        handler = grpc.unary_unary_rpc_method_handler(empty)  # no (de)serialisers: raw bytes both ways
        server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(service, {method: handler}),))
    _, port = bind(server, f"{LOOPBACK}:0")
    server.start()
    conn.send(port)
    try:
        while conn.recv() == "cpu":
            conn.send(time.process_time())
    finally:
        server.stop(0)


def _transport_floor(payload: dict, workers: int) -> dict[str, float]:
    """Server CPU-seconds per agent-step of receiving each stream's message over loopback
    gRPC and nothing else (module docstring), per stream ("learner", "discriminator")."""
    # deferred: grpc, loaded only where this runs
    import grpc

    from services.wire.grpc_util import DISCRIMINATOR_SERVICE, LEARNER_SERVICE, channel_options

    ctx = mp.get_context("spawn")
    a, b = ctx.Pipe()
    proc = ctx.Process(target=_bare_server, args=(payload["max_message_bytes"], workers, b), daemon=True)
    proc.start()
    out = {}
    try:
        if not a.poll(120):
            raise RuntimeError("the bare gRPC server did not start within 120 s")
        port = a.recv()
        with grpc.insecure_channel(f"{LOOPBACK}:{port}", options=channel_options(payload["max_message_bytes"])) as ch:
            for stream, service, method, key in (
                ("learner", LEARNER_SERVICE, "SubmitChunk", "learner"),
                ("discriminator", DISCRIMINATOR_SERVICE, "SubmitWindows", "amp"),
            ):
                call = ch.unary_unary(f"/{service}/{method}")
                for _ in range(10):
                    call(payload[key], timeout=60)
                a.send("cpu")
                before = a.recv()
                for _ in range(TRANSPORT_SENDS):
                    call(payload[key], timeout=60)
                a.send("cpu")
                out[stream] = 1e6 * (a.recv() - before) / (TRANSPORT_SENDS * payload["steps"])
    finally:
        a.send("stop")
        proc.join(timeout=10)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=5)
    return out


# ---------------------------------------------------------------------------- orchestration


def _payload(cfg, team_size: int, num_envs: int, horizon: int) -> tuple[dict, tuple[int, int]]:
    """One real chunk, collected by a sampler and encoded as the actor encodes it."""
    # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
    from services.actor.worker import group_name
    from services.wire.codec import ChunkMeta, amp_to_proto, chunk_to_proto
    from services.wire.limits import InputLimits, message_limit
    from teamhoi.rl.rollout import Sampler

    sampler = Sampler(cfg, team_sizes=[team_size], num_envs=num_envs)
    result = sampler.collect(horizon=horizon)
    chunk = result.chunks[0]
    meta = ChunkMeta(actor_id="x", env_group=group_name(team_size, chunk.table))
    msg = chunk_to_proto(chunk, meta)
    msg.id.actor_id = ""  # each send splices in its own id (_fake_actors)
    msg.rollout_metrics.update({k: float(v) for k, v in result.metrics.items()})
    msg.rollout_metrics["agent_steps"] = float(result.agent_steps)
    amp = amp_to_proto(chunk, meta)
    amp.id.actor_id = ""
    dims = (int(sampler.obs_dims.proprio), int(sampler.action_dim))
    return {
        "learner": msg.SerializeToString(),
        "amp": amp.SerializeToString(),
        "env_group": meta.env_group,
        "team_size": team_size,
        "num_envs": num_envs,
        "table": chunk.table,
        "steps": chunk.num_agent_steps,
        "max_message_bytes": message_limit(cfg, dims[0], dims[1], InputLimits(), 256 << 20),
    }, dims


def measure(
    cfg, payload: dict, dims, redis_url: str, count: int, rounds: int, spread_s: float, time_limit_s: float
) -> dict:
    ctx = mp.get_context("spawn")
    procs, conns = [], {}
    try:
        for kind in ("learner", "discriminator"):
            a, b = ctx.Pipe()
            p = ctx.Process(
                target=_serve,
                args=(kind, cfg.to_dict(), dims, redis_url, f"ingest{count}{kind[0]}", count, time_limit_s, b),
                daemon=True,
            )
            p.start()
            procs.append(p)
            conns[kind] = a
        ports = []
        for kind in ("learner", "discriminator"):
            if not conns[kind].poll(180):
                raise RuntimeError(f"the {kind} service did not start within 180 s")
            ports.append(conns[kind].recv()[1])
        a, b = ctx.Pipe()
        client = ctx.Process(
            target=_fake_actors, args=(count, tuple(ports), payload, rounds, spread_s, time_limit_s, b), daemon=True
        )
        client.start()
        procs.append(client)
        if not a.poll(time_limit_s + 300):
            raise RuntimeError(f"{count} fake actors did not register within {time_limit_s + 300:.0f} s")
        assert a.recv() == "measure"
        before = {}
        for kind, c in conns.items():
            c.send("cpu")
            before[kind] = c.recv()
        a.send("go")
        if not a.poll(time_limit_s + 120):
            raise RuntimeError(f"{count} fake actors did not finish within {time_limit_s + 120:.0f} s")
        _, lat, done, errors = a.recv()
        out = {"count": count, "rounds": done, "errors": errors}
        for kind, c in conns.items():
            c.send("cpu")
            after = c.recv()
            cpu, chunks = after[0] - before[kind][0], max(after[1] - before[kind][1], 1)
            # agent-steps received: accepted chunks x the chunk's agent-steps (the stub's
            # samples count lags by the round still being assembled)
            out[kind] = {
                "cpu_s": cpu,
                "chunks": chunks,
                "us_per_step": 1e6 * cpu / (chunks * payload["steps"]),
                "ms_per_chunk": 1e3 * cpu / chunks,
                "invalid": after[4],
                "maxrss_mb": after[5] / 1024,
            }
        lat.sort()
        out["p50_ms"] = 1e3 * lat[len(lat) // 2] if lat else float("nan")
        out["p99_ms"] = 1e3 * lat[min(len(lat) - 1, int(0.99 * len(lat)))] if lat else float("nan")
        return out
    finally:
        for c in conns.values():
            try:
                c.send("stop")
                c.poll(15) and c.recv()
            except (OSError, EOFError):
                pass
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
                p.join(timeout=5)


def run(args: argparse.Namespace) -> int:

    # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
    from services.weights.redis_server import RedisServer
    from services.wire.settings import ServiceSettings

    logging.basicConfig(level=logging.WARNING)
    if args.spread_s < 0 or args.time_limit_s <= 0:
        print("bench ingest: --spread-s must be >= 0 and --time-limit-s > 0")
        return 2
    cfg = load_config(args.preset, overrides=["train.torch_threads=1", f"ppo.horizon={max(args.horizon, 1)}"])
    if args.team_size not in cfg.envs.team_sizes:
        print(
            f"bench ingest: team size {args.team_size} is not one of preset {args.preset}'s {list(cfg.envs.team_sizes)}"
        )
        return 2
    payload, dims = _payload(cfg, args.team_size, args.envs, args.horizon)
    print(
        f"chunk: n={args.team_size}, E={args.envs}, T={args.horizon} ({payload['steps']} agent-steps); learner "
        f"{len(payload['learner'])} B, discriminator {len(payload['amp'])} B; {os.cpu_count()} CPUs"
    )
    floor = _transport_floor(payload, ServiceSettings().server_workers)
    print(
        f"transport: a bare gRPC server receiving the same messages (no decode, no servicer): learner "
        f"{floor['learner']:.2f} us/agent-step, discriminator {floor['discriminator']:.2f}",
        flush=True,
    )
    print(
        f"{'actors':>7} {'rounds':>6} {'learner us/step':>16} {'ms/chunk':>9} {'discr. us/step':>15} "
        f"{'ms/chunk':>9} {'total us/step':>14} {'p50 ms':>8} {'p99 ms':>8} {'RSS MB l/d':>11}"
    )
    rows = []
    with RedisServer() as redis:
        for count in args.fake_actors:
            r = measure(cfg, payload, dims, redis.url, count, args.rounds, args.spread_s, args.time_limit_s)
            total = r["learner"]["us_per_step"] + r["discriminator"]["us_per_step"]
            rows.append((count, max(r["learner"]["us_per_step"], r["discriminator"]["us_per_step"]), r["p99_ms"]))
            print(
                f"{count:>7} {r['rounds']:>6} {r['learner']['us_per_step']:>16.2f} "
                f"{r['learner']['ms_per_chunk']:>9.2f} {r['discriminator']['us_per_step']:>15.2f} "
                f"{r['discriminator']['ms_per_chunk']:>9.2f} {total:>14.2f} {r['p50_ms']:>8.1f} {r['p99_ms']:>8.1f} "
                f"{r['learner']['maxrss_mb']:>5.0f}/{r['discriminator']['maxrss_mb']:<5.0f}",
                flush=True,
            )
            if r["learner"]["invalid"] or r["discriminator"]["invalid"] or r["errors"]:
                print(
                    f"bench ingest: {r['learner']['invalid']} + {r['discriminator']['invalid']} chunks refused, "
                    f"{len(r['errors'])} failed Submits (first: {r['errors'][:1]})"
                )
                return 1
    last, first = rows[-1], rows[0]
    print(
        f"ingest: {last[0]} actors {last[1]:.2f} us/agent-step ({first[0]} actors {first[1]:.2f}), "
        f"p99 submit {last[2]:.0f} ms"
    )
    return 0
