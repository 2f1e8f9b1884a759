"""`teamhoi bench fanout`: what a new weight version costs Redis with N actors on M nodes
(issue 36: "weights once per node").

Per setting (readers x nodes) a private redis-server starts on 127.0.0.1 (a free port, a
random password, persistence off; stopped at the end of the setting), the publisher puts v0
of the policy and discriminator blobs in it (the inference state dicts of `--preset`'s
models, as the learner and discriminator services publish them, `--inference-dtype` cast),
and N reader threads, spread round-robin over M simulated nodes (one node folder each),
do what an actor does (services/actor/worker.py) for every new version: count their
incarnation, wait for the policy version (the wait's stop check reads `latest` too), take
the newest policy, then the newest discriminator weights if newer. Then `--versions` new
versions are published one after another; each is done when every reader holds it.

Figures per setting, from Redis' own counters (`INFO`), not wall time:
- egress per version: the mean `total_net_output_bytes` delta per published version (the
  bench's own INFO replies taken out), against the blob (policy + discriminators);
- peak memory: `used_memory_peak` over the setting (the kept versions included: `data` is
  `used_memory` with every reader gone);
- clients: the most `connected_clients` seen while the readers waited.

Modes: by default readers share their node's copy (services/weights/node_weights.py): one
process per node fetches, the others open the node's file (they stat it rather than
decode it: decoding is node-local CPU, no Redis bytes). `--per-actor` is the behaviour
before issue 36: every reader fetches both blobs from Redis and opens a new subscription
per wait. A setting whose estimated memory (Redis client buffers + reader copies) exceeds
`--memory-budget-mb` is skipped with a line saying so (the machine is shared).
Last line: `fanout: N readers on M nodes, egress E MB per version (blob B MB), peak memory P MB`
for the last setting run.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import threading
import time

from teamhoi.commands.argtypes import positive_int
from teamhoi.config import PRESETS

MB = 1e6


def _counts(text: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        values = []
    if not values or any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"must be comma-separated integers >= 1, got {text!r}")
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--readers",
        type=_counts,
        default=[64, 256, 1024],
        metavar="N,N,...",
        help="actor (reader) counts (default 64,256,1024)",
    )
    parser.add_argument(
        "--nodes",
        type=_counts,
        default=[1, 4, 16],
        metavar="M,M,...",
        help="node counts the readers are spread over (default 1,4,16)",
    )
    parser.add_argument("--versions", type=positive_int, default=3, help="versions published per setting (default 3)")
    parser.add_argument("--preset", default="stage1", help="config preset whose models give the blobs (default stage1)")
    parser.add_argument(
        "--inference-dtype",
        default="float32",
        choices=("float32", "bfloat16", "float16"),
        help="the blob actors load (ServiceSettings.inference_dtype; default float32)",
    )
    parser.add_argument(
        "--per-actor",
        action="store_true",
        help="the behaviour before issue 36: every reader fetches from Redis, a subscription per wait",
    )
    parser.add_argument(
        "--memory-budget-mb",
        type=positive_int,
        default=4096,
        help="skip settings estimated above this much memory (default 4096)",
    )
    parser.add_argument("--timeout-s", type=positive_int, default=600, help="limit per version (default 600)")


def _blobs(preset: str, dtype: str) -> tuple[bytes, bytes]:
    """(policy, discriminator) blobs as the services publish them for this preset's models:
    the actor-critic's and the discriminator pair's inference state dicts (the learners'
    `inference_state_dict` is their model's), with the body's dimensions, no environment built."""
    # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
    from services.weights.weight_store import cast_for_inference, encode_state_dict
    from teamhoi.rl.rollout import build_actor_critic, build_inference_discriminators
    from teamhoi.sim.bodies import body_class

    if preset not in PRESETS:
        raise SystemExit(f"bench fanout: unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    cfg = PRESETS[preset]()
    body = body_class(cfg.envs.body)
    model = build_actor_critic(cfg, body.proprio_dim, body.action_dim)
    policy, _ = encode_state_dict(cast_for_inference(model.inference_state_dict(), dtype))
    discs = b""
    if body.has_amp and cfg.amp.enabled:
        discs, _ = encode_state_dict(
            cast_for_inference(build_inference_discriminators(cfg).inference_state_dict(), dtype)
        )
    return policy, discs


class _Reader(threading.Thread):
    """One actor's weight traffic: RolloutWorker.__init__ (incarnation), _sync_policy and
    _sync_discriminators, with max_policy_lag 0."""

    def __init__(
        self,
        index: int,
        url: str,
        prefix: str,
        node_root: str | None,
        versions: int,
        progress: _Progress,
        timeout_s: float,
        poll_s: float,
    ):
        super().__init__(name=f"reader-{index}", daemon=True)
        self.index, self.url, self.prefix, self.node_root = index, url, prefix, node_root
        self.versions, self.progress, self.timeout_s, self.poll_s = versions, progress, timeout_s, poll_s
        self.error: BaseException | None = None
        self.ready = threading.Event()  # its readers made (the node's leader elected)
        self._closers: list = []

    def run(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # reported by the main thread
            self.error = exc
            self.progress.fail()
        finally:
            for c in self._closers:
                try:
                    c.close()
                except Exception:
                    pass

    def _run(self) -> None:
        # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
        from services.weights.node_weights import NodeWeightCache
        from services.weights.weight_store import WeightStore

        per_wait = self.node_root is None
        policy = WeightStore(self.url, "policy", prefix=self.prefix, subscribe_per_wait=per_wait)
        disc = WeightStore(self.url, "discriminator", prefix=self.prefix, subscribe_per_wait=per_wait)
        self._closers += [policy, disc]
        policy._r.incr(f"{self.prefix}:actor:reader-{self.index}:incarnation")
        pw, dw = policy, disc
        if self.node_root is not None:
            # 0.25 s between looks at the node's copy, not an actor's 50 ms: here a thousand
            # readers share one process and its GIL, which would starve the leaders' fetches
            pw = NodeWeightCache(policy, self.node_root, poll_s=self.poll_s, local_poll_s=0.25)
            dw = NodeWeightCache(disc, self.node_root, poll_s=self.poll_s, local_poll_s=0.25)
            self._closers[:0] = [pw, dw]
        self.ready.set()
        have_policy = have_disc = -1
        for k in range(self.versions + 1):
            pw.wait_for_version(
                k,
                self.timeout_s,
                poll_s=self.poll_s,
                should_stop=lambda have=have_policy: self.progress.failed or _went_back(pw, have),
            )
            header = self._take(pw, None)
            have_policy = header.version
            # the actor takes the newest discriminator weights without waiting (its very first
            # fetch waits for v0); here each reader waits for version k of both, so that a
            # version is done when every reader holds both: the same Redis calls (the
            # discriminators are published first), a node-local wait where the node's leader
            # is still writing them
            latest = dw.wait_for_version(
                k, self.timeout_s, poll_s=self.poll_s, should_stop=lambda: self.progress.failed
            )
            if latest > have_disc:
                have_disc = self._take(dw, latest).version
            self.progress.done(self.index, have_policy, have_disc)

    @staticmethod
    def _take(weights, version):
        """The actor's fetch_state_dict without the decoding: from Redis the bytes, from the
        node's copy its file (checked for size)."""
        # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
        from services.weights.node_weights import NodeWeightCache

        if isinstance(weights, NodeWeightCache):
            try:
                header, path = weights.blob_path(version)
                if os.stat(path).st_size == header.size_bytes:
                    return header
            except (FileNotFoundError, KeyError):
                pass
        header, _ = weights.fetch_bytes(version)
        return header


def _went_back(weights, have: int) -> bool:
    latest = weights.latest_version()
    return latest is not None and latest < have


class _Progress:
    def __init__(self, readers: int):
        self.cond = threading.Condition()
        self.policy = [-1] * readers
        self.disc = [-1] * readers
        self.failed = False

    def done(self, i: int, policy: int, disc: int) -> None:
        with self.cond:
            self.policy[i], self.disc[i] = policy, disc
            self.cond.notify_all()

    def fail(self) -> None:
        with self.cond:
            self.failed = True
            self.cond.notify_all()

    def wait_all(self, version: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not self.failed and (min(self.policy) < version or min(self.disc) < version):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(
                        f"readers did not all take v{version} within {timeout_s:.0f} s "
                        f"({sum(p >= version for p in self.policy)}/{len(self.policy)} did)"
                    )
                self.cond.wait(min(left, 1.0))


def _info(client, section: str) -> dict:
    return client.info(section)


def run_setting(
    readers: int, nodes: int, blobs: tuple[bytes, bytes], versions: int, per_actor: bool, timeout_s: float
) -> dict:
    # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
    import redis

    from services.weights.redis_server import RedisServer
    from services.weights.weight_store import WeightStore
    from services.wire.node_folder import default_cache_root

    prefix = "fanout"
    poll_s = 1.0  # ServiceSettings.weight_poll_s
    base = None if per_actor else tempfile.mkdtemp(prefix="teamhoi-fanout-", dir=default_cache_root())
    threads: list[_Reader] = []
    with RedisServer() as server:
        admin = redis.Redis.from_url(server.url)
        pub = [
            WeightStore(server.url, "policy", prefix=prefix),
            WeightStore(server.url, "discriminator", prefix=prefix),
        ]
        try:
            for store, blob in zip(pub, blobs):
                store.publish_bytes(0, blob)
            progress = _Progress(readers)
            old_stack = threading.stack_size(512 * 1024)  # 1,024 threads: keep their address space small
            try:
                for i in range(readers):
                    root = None if base is None else os.path.join(base, f"node{i % nodes}")
                    if root is not None:
                        os.makedirs(root, mode=0o700, exist_ok=True)
                    t = _Reader(i, server.url, prefix, root, versions, progress, timeout_s, poll_s)
                    t.start()
                    threads.append(t)
            finally:
                threading.stack_size(old_stack)
            progress.wait_all(0, timeout_s)
            _info(admin, "stats")
            a = _info(admin, "stats")["total_net_output_bytes"]
            info_bytes = _info(admin, "stats")["total_net_output_bytes"] - a  # one INFO stats reply
            egress, clients = [], 0
            t0 = time.perf_counter()
            for v in range(1, versions + 1):
                clients = max(clients, int(_info(admin, "clients")["connected_clients"]) - 1)  # all waiting
                before = _info(admin, "stats")["total_net_output_bytes"]
                # discriminators first: an actor woken by the policy takes the newest of those
                # it finds, and the bench's version is done when every reader holds both
                for store, blob in reversed(list(zip(pub, blobs))):
                    store.publish_bytes(v, blob, step=v)
                progress.wait_all(v, timeout_s)
                after = _info(admin, "stats")["total_net_output_bytes"]
                # the clients INFO above and the stats INFO that read `before` went out after it
                egress.append(after - before - 2 * info_bytes)
            seconds = (time.perf_counter() - t0) / versions
            errors = [t.error for t in threads if t.error is not None]
            if errors or progress.failed:
                raise RuntimeError(
                    f"{len(errors)} reader(s) failed, first: {errors[0]!r}" if errors else "readers failed"
                )
        finally:
            progress.fail() if threads else None  # stops the waits of readers still in one
            for t in threads:
                t.join(timeout=30)
            for s in pub:
                s.close()
            if base is not None:
                shutil.rmtree(base, ignore_errors=True)
        time.sleep(0.2)
        mem = _info(admin, "memory")
        admin.close()
    return {
        "readers": readers,
        "nodes": nodes,
        "blob": sum(map(len, blobs)),
        "egress": sum(egress) / len(egress),
        "peak": int(mem["used_memory_peak"]),
        "data": int(mem["used_memory"]),
        "clients": clients,
        "seconds": seconds,
    }


def run(args: argparse.Namespace) -> int:
    print(f"bench fanout: building {args.preset}'s models for the blobs ...", flush=True)
    blobs = _blobs(args.preset, args.inference_dtype)
    blob = sum(map(len, blobs))
    mode = "per-actor fetch, a subscription per wait (before issue 36)" if args.per_actor else "node cache"
    print(
        f"blobs: policy {len(blobs[0]) / MB:.2f} MB + discriminators {len(blobs[1]) / MB:.2f} MB "
        f"({args.inference_dtype}); mode: {mode}; {args.versions} versions per setting"
    )
    print(
        f"{'readers':>7} {'nodes':>5} {'blob MB':>8} {'egress MB/version':>18} {'/ (nodes x blob)':>16} "
        f"{'peak MB':>8} {'data MB':>8} {'clients':>7} {'s/version':>9}"
    )
    last = None
    for readers in args.readers:
        for nodes in args.nodes:
            if nodes > readers:
                continue
            fetchers = readers if args.per_actor else nodes
            estimate = (2 * fetchers + (0 if args.per_actor else 2 * nodes) + 4) * blob / MB
            if estimate > args.memory_budget_mb:
                print(
                    f"{readers:>7} {nodes:>5} skipped: ~{estimate:.0f} MB estimated > --memory-budget-mb "
                    f"{args.memory_budget_mb}"
                )
                continue
            try:
                r = run_setting(readers, nodes, blobs, args.versions, args.per_actor, args.timeout_s)
            except (RuntimeError, TimeoutError, OSError) as exc:
                print(f"{readers:>7} {nodes:>5} failed: {exc}")
                return 1
            print(
                f"{readers:>7} {nodes:>5} {r['blob'] / MB:>8.2f} {r['egress'] / MB:>18.2f} "
                f"{r['egress'] / (nodes * r['blob']):>16.3f} {r['peak'] / MB:>8.1f} {r['data'] / MB:>8.1f} "
                f"{r['clients']:>7} {r['seconds']:>9.2f}",
                flush=True,
            )
            last = r
    if last is None:
        print("bench fanout: no setting ran (each was skipped)")
        return 1
    print(
        f"fanout: {last['readers']} readers on {last['nodes']} nodes, egress {last['egress'] / MB:.2f} MB per "
        f"version (blob {last['blob'] / MB:.2f} MB), peak memory {last['peak'] / MB:.1f} MB"
    )
    return 0
