"""Sharded ingress (issue 36, docs/services.md "Sharded ingress"): with a learner group of K
replicas each actor sends each env group's TrajectoryChunk straight to the replica that
owns the group, instead of every chunk going to rank 0 and rank 0 forwarding shards.

- Ownership (`OwnerMap`, rank 0's): by (actor, env group), so that it is known before the
  round's chunks exist: the contiguous runs of the sorted (actor id, group order) list of
  registered groups, balanced by agent steps per round (team size x envs, as Register
  reports them; `learner_group.shard_sizes`). Rank 0 recomputes it at every registration
  that changes the registered groups and answers the registrant with the owner of each of its
  groups (`RegisterReply.shard_addresses`; "" = rank 0). Every SubmitReply names the newest
  map's version; an actor that routes by an older one registers again after its round, so
  its routing changes only between its rounds. A group of one replica owns everything: its
  addresses are all "" and actors send as they always did.
- Follower (`FollowerIngress`): serves `Learner.SubmitChunk` with the codec, limits and
  checks of rank 0 (`decode_learner_chunk`), for the (actor, group) pairs the map gives it
  (read from the rendezvous store, signed by rank 0), holds the decoded chunk and reports a
  receipt (its id and the small fields: team size, table, agent steps, rollout metrics,
  episode ends, its outlier score) to rank 0 through the store.
- Rank 0 (`LeaderIngress`, owned by the group leader): publishes the map to the followers,
  reads their receipts and offers each to its own assembler as a `HeldChunk`, so the round
  is assembled, deduplicated, timed out and cut off exactly as before over the chunks of
  every replica; the update then sends a follower only the ids of the chunks it holds
  (`learner_group.GroupLeader`, `shard_plan`).

Trust as at rank 0 (docs/reliability.md): a follower decodes nothing from a sender the map
does not name, with that team size; its buffer is capped per (actor, group); receipts and
the map are signed with the group secret (the store is writable by anyone who reaches it).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import grpc
import torch

from services.wire.codec import ChunkKey, ChunkSpec, ChunkValidationError, proto_to_chunk
from services.wire.group_wire import ForgedValue, Signer
from services.wire.grpc_util import (
    LEARNER_SERVICE,
    abort_invalid,
    add_health,
    add_unary_service,
    bind,
    make_server,
)
from services.wire.limits import InputLimits, episode_ends_problem, rollout_metrics_problem
from services.wire.proto import service_pb2
from teamhoi.rl.batch import RolloutChunk
from teamhoi.task.observation_bounds import observation_bounds

log = logging.getLogger(__name__)

OUTLIER_FLOOR = 0.1  # of the element's bound (teamhoi.task.observation_bounds)
OBS_PARTS = ("proprio", "object", "goal", "teammates")
MAP_REFRESH_S = 0.1  # a follower re-reads the map at most this often for a sender it does not know
REPORT_POLL_S = 0.002  # rank 0's reader: the wait between two looks at the followers' receipts


def owners_key(rank: int) -> str:
    return f"ingress/owners/{rank}"


def address_key(rank: int) -> str:
    return f"ingress/address/{rank}"


def receipt_key(epoch_prefix: str, rank: int, seq: int) -> str:
    return f"{epoch_prefix}ingress/receipt/{rank}/{seq}"


# ------------------------------------------------------------------------------ the chunks


@dataclasses.dataclass(frozen=True)
class HeldChunk:
    """A chunk that follower `rank` decoded and holds: what rank 0 needs of it to assemble
    the round, plan the update's shards and keep its statistics."""

    rank: int
    key: ChunkKey
    team_size: int
    table: str
    num_agent_steps: int
    holder: str = ""  # the follower incarnation (nonce) that holds it: a restarted one does not

    @property
    def policy_version(self) -> int:
        return self.key.policy_version


@dataclasses.dataclass(frozen=True)
class Submitted:
    """One accepted TrajectoryChunk as the learner's update uses it: the chunk itself (rank 0
    decoded it) or a `HeldChunk` (a follower did)."""

    chunk: RolloutChunk | HeldChunk
    rollout_metrics: dict[str, float]  # the actor's collect() metrics (on its first env group's chunk)
    episode_ends: tuple[float, ...]  # r_form at the end of each episode of this env group in this collect
    outlier: tuple[str, float]  # (observation part, score) against the normaliser when it arrived


def outlier_floors(cfg: Any, proprio_dim: int) -> dict[str, torch.Tensor]:
    bounds = observation_bounds(cfg, proprio_dim)
    return {part: OUTLIER_FLOOR * torch.as_tensor(bounds.part(part), dtype=torch.float64) for part in OBS_PARTS}


def worst_outlier(normalizer: Any, floors: dict[str, torch.Tensor], chunk: RolloutChunk) -> tuple[str, float]:
    """The observation part of `chunk` that strays most from the normaliser's statistics,
    and by how many floored standard deviations (`ObservationNormalizer.outlier_scores`)."""
    parts = {p: torch.from_numpy(getattr(chunk, f"obs_{p}")) for p in OBS_PARTS}
    scores = normalizer.outlier_scores(parts, floors)
    part, score = max(scores.items(), key=lambda kv: kv[1], default=("", 0.0))
    return str(part), float(score)


def decode_learner_chunk(request, spec: ChunkSpec, limits: InputLimits) -> tuple[ChunkKey, RolloutChunk, dict, tuple]:
    """A TrajectoryChunk's (dedup key, chunk, rollout metrics, episode ends), every field
    checked (ChunkValidationError naming the field): rank 0 and the followers decode alike."""
    problem = rollout_metrics_problem(request.rollout_metrics, limits)
    if problem is not None:
        raise ChunkValidationError("rollout_metrics", problem)
    problem = episode_ends_problem(request.episode_end_r_form)
    if problem is not None:
        raise ChunkValidationError("episode_end_r_form", problem)
    chunk = proto_to_chunk(request, spec)
    return ChunkKey.from_proto(request.id), chunk, dict(request.rollout_metrics), tuple(request.episode_end_r_form)


# ------------------------------------------------------------------------------ ownership


def shard_sizes(weights: list[int], parts: int) -> list[int]:
    """Split items of `weights` (in order) into `parts` contiguous non-empty runs of about
    equal total weight; returns the run lengths. Contiguous runs keep the single learner's
    sample order (rank order = item order), which makes the group's update equal its."""
    if len(weights) < parts:
        raise ValueError(
            f"learner group: {len(weights)} items for {parts} replicas; every replica needs one "
            "(fewer replicas, or more actors / environment groups per update)"
        )
    total = float(sum(weights))
    sizes, start, acc = [], 0, 0.0
    for p in range(parts - 1):
        target = total * (p + 1) / parts
        end = start + 1
        acc += weights[start]
        # keep adding while that brings the cut nearer the target and leaves one item per later part
        while end < len(weights) - (parts - 1 - p) and abs(acc + weights[end] - target) <= abs(acc - target):
            acc += weights[end]
            end += 1
        sizes.append(end - start)
        start = end
    sizes.append(len(weights) - start)
    return sizes


class OwnerMap:
    """Rank 0's ownership of the registered (actor, env group) pairs (module docstring).
    `addresses[r]`: the gRPC address of replica r's ingress ("" for rank 0 itself): the
    list itself, which a re-formed group updates in place (a restarted follower's new port)."""

    def __init__(self, addresses: list[str]):
        if not addresses or addresses[0] != "":
            raise ValueError(f"OwnerMap: addresses[0] must be rank 0's own, '' (got {addresses[:1]})")
        self.addresses = addresses
        self._version = 0
        self._addressed = tuple(addresses)
        self._groups: dict[str, tuple[tuple[str, int, int], ...]] = {}  # actor -> ((group, team size, weight), ...)
        self._owner: dict[tuple[str, str], int] = {}
        self._lock = threading.Lock()

    @property
    def replicas(self) -> int:
        return len(self.addresses)

    @property
    def version(self) -> int:
        """Grows when an owner or an owner's address changed: actors route anew."""
        if tuple(self.addresses) != self._addressed:
            self._addressed = tuple(self.addresses)
            self._version += 1
        return self._version

    def register(self, actor_id: str, groups: list[tuple[str, int, int]]) -> tuple[list[str], int]:
        """Register `actor_id`'s groups ((env group, team size, weight) in its order); returns
        the address of each group's owner and the map's version."""
        with self._lock:
            entry = tuple(groups)
            if self._groups.get(actor_id) != entry:
                self._groups[actor_id] = entry
                self._recompute()
            return [self.addresses[self._owner[(actor_id, g)]] for g, _, _ in groups], self.version

    def _recompute(self) -> None:
        pairs = [(a, g, n, w) for a in sorted(self._groups) for g, n, w in self._groups[a]]
        ranks = [0] * len(pairs)
        if len(pairs) >= self.replicas:  # fewer pairs than replicas: rank 0 owns them all for now
            start = 0
            for r, size in enumerate(shard_sizes([max(1, w) for _, _, _, w in pairs], self.replicas)):
                ranks[start : start + size] = [r] * size
                start += size
        owner = {(a, g): r for (a, g, _, _), r in zip(pairs, ranks)}
        if owner != self._owner:
            self._owner = owner
            self._version += 1

    def follower_tables(self) -> dict[int, dict[str, Any]]:
        """Per follower rank, the pairs it owns ({actor: {group: team size}}) and the version."""
        with self._lock:
            tables: dict[int, dict[str, Any]] = {r: {} for r in range(1, self.replicas)}
            for (a, g), r in self._owner.items():
                if r:
                    team = next(n for gg, n, _ in self._groups[a] if gg == g)
                    tables[r].setdefault(a, {})[g] = team
            return {r: {"version": self.version, "owners": t} for r, t in tables.items()}


def shard_plan(holders: list[int], weights: list[int], parts: int) -> tuple[list[int], bool]:
    """The replica of each item of a batch (in batch order) for one group update, and whether
    the shards are contiguous runs in batch order (then the group's update equals one
    learner's on the batch; the shards concatenated by rank are the group's sample order).

    holders[i]: 0 when rank 0 holds item i (it can send it to any replica), r > 0 when
    follower r does (it must stay there). Items of rank 0 go where the balanced cut of
    `shard_sizes` puts them, clamped between the followers' items around them; when the
    followers' items do not come in rank order (actors that routed by different maps in one
    round) or a replica would get none, each follower updates on what it holds and rank 0 on
    the rest, rank 0 handing one of its items to each follower that holds none (the same
    chunks in another order: the update is a valid one, no longer one learner's bit for bit)."""
    n = len(holders)
    cut = [0] * n
    start = 0
    for r, size in enumerate(shard_sizes([max(1, w) for w in weights], parts)):
        cut[start : start + size] = [r] * size
        start += size
    low, lows = 0, []
    for h in holders:
        low = max(low, h)
        lows.append(low)
    high, highs = parts - 1, [0] * n
    for i in range(n - 1, -1, -1):
        if holders[i]:
            high = min(high, holders[i])
        highs[i] = high
    ordered = all(not h or lo == h for h, lo in zip(holders, lows))  # followers' items in rank order
    if ordered:
        ranks = [h if h else min(max(c, lo), hi) for h, c, lo, hi in zip(holders, cut, lows, highs)]
        if set(ranks) == set(range(parts)):
            return ranks, True
    ranks = list(holders)
    spare = [i for i, h in enumerate(holders) if not h]
    for r in range(1, parts):
        if r not in ranks and len(spare) > 1:
            ranks[spare.pop()] = r
    if set(ranks) != set(range(parts)):
        raise ValueError(
            f"learner group: {n} chunks, {parts} replicas, held {sorted(set(holders))}: every replica needs "
            "one (fewer replicas, or more actors / environment groups per update)"
        )
    return ranks, False


# ------------------------------------------------------------------------------ rank 0


class LeaderIngress:
    """Rank 0's side of the followers' ingress: the map published to them, their receipts
    read (one thread, its own store connection) and handed to `on_receipt`."""

    def __init__(self, store_factory: Callable[[], Any], signer: Signer, replicas: int):
        self._store_factory = store_factory
        self.signer = signer
        self.replicas = int(replicas)
        self.addresses: list[str] = [""] * self.replicas
        self.on_receipt: Callable[[HeldChunk, dict], None] | None = None
        self._next = {r: 0 for r in range(1, self.replicas)}
        # What each follower received (its receipts: chunks and message bytes), for the record.
        self.received = {r: {"chunks": 0, "bytes": 0} for r in range(1, self.replicas)}
        self._prefix = ""
        self._holders: dict[int, str] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._tables: dict[int, dict] | None = None
        self._store = store_factory()
        self._thread = threading.Thread(target=self._read, daemon=True, name="learner-ingress-receipts")
        self._thread.start()

    def open_epoch(self, prefix: str, addresses: dict[int, str], holders: dict[int, str]) -> None:
        """A (re-)formed group: its followers' ingress addresses and incarnations (nonces),
        their receipts from 0."""
        with self._lock:
            self._prefix = prefix
            self._next = {r: 0 for r in range(1, self.replicas)}
            self._holders = dict(holders)
            for r, a in addresses.items():
                self.addresses[r] = a
            if self._tables is not None:
                self._write_tables(self._tables)

    def publish(self, tables: dict[int, dict]) -> None:
        """The map's per-follower tables (OwnerMap.follower_tables) into the store."""
        with self._lock:
            self._tables = tables
            self._write_tables(tables)

    def _write_tables(self, tables: dict[int, dict]) -> None:
        for r, table in tables.items():
            self._store.set(owners_key(r), self.signer.sign(owners_key(r), table))

    def _read(self) -> None:
        while not self._stop.is_set():
            got = False
            try:
                with self._lock:
                    for r in range(1, self.replicas):
                        key = receipt_key(self._prefix, r, self._next[r])
                        if not self._store.check([key]):
                            continue
                        raw = self._store.get(key)
                        self._store.delete_key(key)
                        self._next[r] += 1
                        got = True
                        self._deliver(r, key, raw)
            except Exception as exc:  # the store went (the group is closing or failed): the update says so
                if not self._stop.is_set():
                    log.warning("learner ingress: reading the followers' receipts stopped: %s", exc)
                return
            if not got:
                time.sleep(REPORT_POLL_S)

    def _deliver(self, rank: int, key: str, raw: bytes) -> None:
        try:
            body = self.signer.open(key, raw)
            held, extra = receipt_from_json(rank, self._holders[rank], body)
        except (ForgedValue, KeyError, TypeError, ValueError) as exc:
            log.warning("learner ingress: refused receipt %s: %s", key, exc)
            return
        self.received[rank]["chunks"] += 1
        self.received[rank]["bytes"] += extra["bytes"]
        if self.on_receipt is not None:
            self.on_receipt(held, extra)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._store = None


def receipt_to_json(held: HeldChunk, metrics: dict, ends: tuple, outlier: tuple[str, float], size: int) -> dict:
    k = held.key
    return {
        "bytes": int(size),
        "key": [k.actor_id, k.env_group, k.policy_version, k.sequence],
        "team_size": held.team_size,
        "table": held.table,
        "steps": held.num_agent_steps,
        "metrics": {str(m): float(v) for m, v in metrics.items()},
        "ends": [float(v) for v in ends],
        "outlier": [outlier[0], float(outlier[1])],
    }


def receipt_from_json(rank: int, holder: str, body: Any) -> tuple[HeldChunk, dict]:
    """A signed receipt's HeldChunk and its small fields (each of its declared type)."""
    a, g, v, s = body["key"]
    if not (isinstance(a, str) and isinstance(g, str) and isinstance(v, int) and isinstance(s, int)):
        raise ValueError(f"receipt key {body['key']!r}")
    held = HeldChunk(rank, ChunkKey(a, g, v, s), int(body["team_size"]), str(body["table"]), int(body["steps"]), holder)
    extra = {
        "metrics": {str(m): float(x) for m, x in dict(body["metrics"]).items()},
        "ends": tuple(float(x) for x in body["ends"]),
        "outlier": (str(body["outlier"][0]), float(body["outlier"][1])),
        "bytes": int(body["bytes"]),
    }
    return held, extra


# ------------------------------------------------------------------------------ followers


class FollowerIngress:
    """A follower's `Learner.SubmitChunk` (module docstring): decodes, screens and holds the
    chunks of the pairs the map gives this rank, reports each to rank 0. `learner_lock`:
    held by the follower's update loop (the normaliser the screening reads)."""

    def __init__(
        self,
        store_factory: Callable[[], Any],
        signer: Signer,
        rank: int,
        cfg: Any,
        learner: Any,
        proprio_dim: int,
        action_dim: int,
        settings: Any,
        bind_host: str | None,
        tls: Any = None,
    ):
        from services.wire.limits import message_limit, service_chunk_spec

        self.rank = int(rank)
        self.signer = signer
        self.learner = learner
        self.learner_lock = threading.Lock()
        self.limits = InputLimits.from_env(actors=int(cfg.num_actors)).validate()
        self.spec = service_chunk_spec(cfg, proprio_dim, action_dim, learner.net_cfg.log_std, self.limits)
        self.floors = outlier_floors(cfg, proprio_dim)
        self.max_policy_lag = int(cfg.max_policy_lag)
        self.max_held_per_group = self.max_policy_lag + 2  # an honest actor holds one per round in the window
        self._store = store_factory()
        self._store_lock = threading.Lock()
        self._lock = threading.Lock()
        self._owners: dict[str, dict[str, int]] = {}
        self.map_version = 0
        self._map_read_at = -1e9
        self._held: dict[ChunkKey, RolloutChunk] = {}
        self._per_group: dict[tuple[str, str], int] = {}
        self._seen: set[ChunkKey] = set()
        self._prefix = ""
        self._seq = 0
        self.received_chunks = 0
        self.received_bytes = 0
        # bind_host None: no port at all (the follower publishes no address, learner_group
        # ._open_ingress); its chunks come from rank 0 inside the update messages.
        self.server: grpc.Server | None = None
        self.host, self.port = "", 0
        if bind_host is None:
            return
        limit = message_limit(cfg, proprio_dim, action_dim, self.limits, settings.max_message_bytes)
        self.server = make_server(
            limit,
            settings.server_workers,
            settings.caller_tokens(),
            max_concurrent_rpcs=2 * self.limits.max_actors + settings.server_workers,
        )
        add_unary_service(
            self.server,
            service_pb2.DESCRIPTOR,
            "Learner",
            {"Register": self._not_here, "SubmitChunk": self.rpc_submit, "Status": self._not_here},
        )
        add_health(self.server, LEARNER_SERVICE)
        self.host, self.port = bind(self.server, f"{bind_host}:0", tls)  # tls: auth.TlsFiles, None = plaintext
        self.server.start()

    def open_epoch(self, prefix: str) -> None:
        """The group (re-)formed: receipts numbered from 0 under the epoch's keys."""
        with self._store_lock:
            self._prefix, self._seq = prefix, 0

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop(1.0).wait(2.0)

    def _not_here(self, request, context):
        context.abort(
            grpc.StatusCode.FAILED_PRECONDITION,
            f"learner replica {self.rank} takes chunks only; Register with and ask Status of rank 0 (the learner)",
        )

    def _team_size(self, actor_id: str, env_group: str) -> int | None:
        """The team size the map registers for (actor, group) on this rank, re-read from the
        store (at most every MAP_REFRESH_S) for a pair it does not hold yet."""
        team = self._owners.get(actor_id, {}).get(env_group)
        now = time.monotonic()
        if team is None and now - self._map_read_at > MAP_REFRESH_S:
            self._map_read_at = now
            key = owners_key(self.rank)
            with self._store_lock:
                raw = self._store.get(key) if self._store.check([key]) else None
            if raw is not None:
                try:
                    body = self.signer.open(key, raw)
                    self._owners = {str(a): {str(g): int(n) for g, n in gs.items()} for a, gs in body["owners"].items()}
                    self.map_version = int(body["version"])
                except (ForgedValue, KeyError, TypeError, ValueError, AttributeError) as exc:
                    log.warning("learner replica %d: refused %s: %s", self.rank, key, exc)
            team = self._owners.get(actor_id, {}).get(env_group)
        return team

    def rpc_submit(self, request, context) -> service_pb2.SubmitReply:
        size = request.ByteSize()
        actor_id, env_group = request.id.actor_id, request.id.env_group
        team = self._team_size(actor_id, env_group)
        if team is None:
            context.abort(
                grpc.StatusCode.FAILED_PRECONDITION,
                f"env group {env_group[: self.limits.max_id_chars]!r} of actor "
                f"{actor_id[: self.limits.max_id_chars]!r} is not owned by learner replica {self.rank}; "
                "call Register (with rank 0) again",
            )
        if team != request.team_size:
            abort_invalid(
                context,
                ChunkValidationError(
                    "team_size",
                    f"{request.team_size}, but env group {env_group!r} was registered with team size {team}",
                ),
            )
        key = ChunkKey.from_proto(request.id)
        with self._lock:
            if key in self._seen:
                return service_pb2.SubmitReply(outcome=service_pb2.SUBMIT_DUPLICATE, shard_map_version=self.map_version)
            if self._per_group.get((actor_id, env_group), 0) >= self.max_held_per_group:
                context.abort(
                    grpc.StatusCode.RESOURCE_EXHAUSTED,
                    f"env group {env_group!r} of actor {actor_id!r} already has {self.max_held_per_group} chunks held",
                )
        try:
            key, chunk, metrics, ends = decode_learner_chunk(request, self.spec, self.limits)
        except ChunkValidationError as err:
            abort_invalid(context, err)
        with self.learner_lock:
            outlier = worst_outlier(self.learner.model.obs_normalizer, self.floors, chunk)
        held = HeldChunk(self.rank, key, int(chunk.team_size), str(chunk.table), int(chunk.num_agent_steps))
        with self._lock:
            if key in self._seen:  # the same chunk twice at once
                return service_pb2.SubmitReply(outcome=service_pb2.SUBMIT_DUPLICATE, shard_map_version=self.map_version)
            self._seen.add(key)
            self._held[key] = chunk
            g = (actor_id, env_group)
            self._per_group[g] = self._per_group.get(g, 0) + 1
            self.received_chunks += 1
            self.received_bytes += size
        receipt = receipt_to_json(held, metrics, ends, outlier, size)
        with self._store_lock:
            rkey = receipt_key(self._prefix, self.rank, self._seq)
            self._seq += 1
            self._store.set(rkey, self.signer.sign(rkey, receipt))
        return service_pb2.SubmitReply(outcome=service_pb2.SUBMIT_ACCEPTED, shard_map_version=self.map_version)

    def take(self, ref: Any) -> RolloutChunk:
        """The held chunk an update message names ({"held": [actor, group, version, sequence]})."""
        a, g, v, s = ref["held"]
        key = ChunkKey(str(a), str(g), int(v), int(s))
        with self._lock:
            chunk = self._held.pop(key, None)
            if chunk is None:
                raise KeyError(f"learner replica {self.rank} holds no chunk {key} (lost with an earlier incarnation?)")
            self._per_group[(key.actor_id, key.env_group)] -= 1
            return chunk

    def prune(self, newest_version: int) -> None:
        """After an update whose newest chunk is of `newest_version`: forget what the next
        rounds can no longer take (older than their lag window)."""
        floor = int(newest_version) + 1 - self.max_policy_lag
        with self._lock:
            for key in [k for k in self._held if k.policy_version < floor]:
                del self._held[key]
            self._seen = {k for k in self._seen if k.policy_version >= floor}
            self._per_group = {}
            for k in self._held:
                g = (k.actor_id, k.env_group)
                self._per_group[g] = self._per_group.get(g, 0) + 1

    def counts(self) -> dict[str, int]:
        with self._lock:
            return {"chunks": self.received_chunks, "bytes": self.received_bytes}
