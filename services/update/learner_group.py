"""A learner group over torch.distributed (issue 27): K replica processes of the PPO or AMP
learner that reduce their updates with all-reduce (gloo on CPU, NCCL on CUDA), on one node
or several.

The learners see the group only as a `teamhoi.nn.reducer.Reducer`; this module is the one
place that opens the process group (a TCP rendezvous, hence in services/, not in the
library).

- `run_replicas(fn, K, *args)` starts K local processes (torch.multiprocessing spawn; the
  rendezvous in this process on a loopback port the kernel picks) and calls `fn(reducer,
  *args)` in each: the learner benchmark and the equivalence tests use it.
- `GroupLeader` is rank 0 in the service's process: it opens the group's rendezvous (a
  TCPStore), either spawns K-1 local followers (`learner.group_address` null) or waits for
  K-1 followers that join it by address (`python -m services.learner --follow HOST:PORT`,
  `follow`), then sends each follower only its own shard of every update. A PPO follower
  serves the chunks of its own env groups too (sharded ingress, services.update.shard_ingress):
  its shard's message then names them rather than carrying them.

Rendezvous (one TCPStore per group, on the leader, listening only on the group's address:
loopback in local mode) and protocol, without pickle (services.wire.group_wire; issue 32):
anyone who reaches the store can write any key, so every value is signed (HMAC) with the
group secret derived from the run's auth token, checked before it is parsed, and a follower
builds nothing but tensors, numbers, strings and `RolloutChunk`s from what it receives.
`group/config` (signed with the group secret): the session id, kind, world size, backend,
device, timeout and the run's TrainConfig as JSON (a follower needs no preset of its own).
Ranks: a follower claims the first free slot `group/claim/<r>` (compare-and-set; a value
not signed by a follower of this session is taken over, so no outsider can fill the group),
the leader confirms the first genuine claim of each slot in `group/rank/<r>` (rewritten if
tampered with), the follower says it is ready in `group/ready/<r>`. Each follower
incarnation beats `group/alive/<nonce>` once a second from the moment it read the config
(the leader names a dead or hung rank by the beat that stopped). Before the group forms,
a claim whose beat stood still for CLAIM_STALE_S is freed by the leader, and a joining
follower waits for such a slot instead of calling the group full; a follower whose leader
goes away before the group formed joins the leader's next incarnation: a follower killed in
any phase (its leader re-forming, restarting) rejoins as a new incarnation (issue 38). Messages to follower r: the key `msg/<r>/<seq>` holds the signed frame (message
type, header and total bytes, the payload's HMAC); the follower checks the frame, then the
byte count against a limit derived from the config, allocates, receives the bytes over a gloo
control group (point to point; CPU, also beside an NCCL group), checks the payload's HMAC and
only then reads the header (group_wire.unpack). Unsigned values are refused with a warning
(nothing allocated) and the follower keeps waiting for the genuine one.
See docs/services.md ("Learner group") and docs/reliability.md.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import hmac
import json
import logging
import multiprocessing as mp
import os
import secrets
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from services.update.learners import build_run_learners
from services.update.shard_ingress import (
    FollowerIngress,
    HeldChunk,
    LeaderIngress,
    address_key,
    shard_plan,
    shard_sizes,
)
from services.wire.allocator import keep_freed_memory
from services.wire.auth import TlsFiles, TlsUnavailable, is_loopback
from services.wire.group_wire import MAC_HEX, ForgedValue, Signer, group_key, pack, unpack
from services.wire.limits import InputLimits, largest_messages
from services.wire.settings import ServiceSettings
from teamhoi.config import TrainConfig, envs_for_team_size
from teamhoi.rl.columns import FIXED_SIZES

log = logging.getLogger(__name__)

BACKENDS = ("gloo", "nccl")
KINDS = {
    "ppo": (
        "learner",
        "learner.replicas",
        "learner.group_address",
        "learner.group_timeout_s",
        "TEAMHOI_LEARNER_FOLLOWERS",
    ),
    "disc": (
        "discriminator",
        "amp.replicas",
        "amp.group_address",
        "amp.group_timeout_s",
        "TEAMHOI_DISCRIMINATOR_FOLLOWERS",
    ),
}
HEARTBEAT_S = 1.0  # a follower's beat; the leader calls a rank gone after 2.5 beats without one
# A rank slot claimed before the group formed is freed (and a joining follower stops waiting
# for it) when its holder's beat stood still this long: generous against a loaded machine's
# scheduling delays (a live follower beats every HEARTBEAT_S from a thread of its own), short
# against a container's restart (starting Python and torch alone takes longer here).
CLAIM_STALE_S = 10 * HEARTBEAT_S
WILDCARD_HOSTS = ("0.0.0.0", "::", "")


class LearnerGroupError(RuntimeError):
    """The group lost a replica (died, hung past the timeout, never joined) or left its lock
    step: no update can continue on it. Not a bad update to roll back (the chunk service
    fails on it; a restart builds a new group from the checkpoint, docs/reliability.md)."""


def default_backend(device: str) -> str:
    """NCCL for CUDA learners, gloo for CPU ones."""
    return "nccl" if str(device).startswith("cuda") else "gloo"


def split_address(address: str, what: str = "learner group address") -> tuple[str, int]:
    host, sep, port = str(address).rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"{what}: {address!r} is not HOST:PORT with a port in [1, 65535]")
    return host.strip("[]"), int(port)


def gloo_device(bind_host: str | None):
    """The gloo device a replica's peers connect to: $GLOO_SOCKET_IFNAME's interface when
    set, else the address `bind_host` resolves to, else (wildcard) the one this machine's
    hostname resolves to (a container's own address under Docker)."""
    interface = os.environ.get("GLOO_SOCKET_IFNAME", "").strip()
    if interface:
        return dist.ProcessGroupGloo.create_device(interface=interface.split(",")[0])
    if bind_host and bind_host not in WILDCARD_HOSTS:
        return dist.ProcessGroupGloo.create_device(hostname=bind_host)
    return dist.ProcessGroupGloo.create_default_device()


def source_address(host: str, port: int) -> str:
    """This machine's address on the route to host:port (a UDP connect sends nothing)."""
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_DGRAM) as s:
        s.connect(addr)
        return str(s.getsockname()[0])


def gloo_group(store, prefix: str, rank: int, world_size: int, timeout: datetime.timedelta, bind_host: str | None):
    opts = dist.ProcessGroupGloo._Options()
    opts._timeout = timeout
    opts._devices = [gloo_device(bind_host)]
    return dist.ProcessGroupGloo(dist.PrefixStore(prefix, store), rank, world_size, opts)


def listen_store(host: str, port: int, timeout: datetime.timedelta) -> dist.TCPStore:
    """A TCPStore server that listens on host:port only (port 0: one the kernel picks, read
    it from `.port`). torch's own server binds every interface whatever its host argument
    (issue 32), so the socket is bound here and handed over (`master_listen_fd`; the store
    owns it from then on and closes it when it is freed): no port is chosen first and bound
    later."""
    family, kind, proto, _, addr = socket.getaddrinfo(
        host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
    )[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
        sock.listen(512)
        store = dist.TCPStore(
            host,
            int(sock.getsockname()[1]),
            None,
            True,
            timeout=timeout,
            wait_for_workers=False,
            master_listen_fd=sock.fileno(),
        )
    except BaseException:
        sock.close()
        raise
    sock.detach()
    return store


class ProcessGroupReducer:
    """`Reducer` over a torch.distributed process group (all-reduce SUM).

    address: "host:port" of rank 0's rendezvous. With NCCL, CPU tensors are summed through
    a copy on `device` (NCCL reduces only CUDA tensors); gloo sums them in place.

    The group is its own process group object (a TCPStore under `name` and a gloo / NCCL
    backend), not torch's default group, so one process can lead several groups (local
    mode: the PPO learner's and the discriminator's). `store`: an open rendezvous
    (GroupLeader, follow); None opens one that waits for `world_size` members.
    `bind_host`: the address gloo listens on for its peers (default: the address's host)."""

    def __init__(
        self,
        rank: int,
        world_size: int,
        address: str,
        backend: str = "gloo",
        device: str | torch.device = "cpu",
        timeout_s: float = 300.0,
        name: str = "learner",
        store=None,
        bind_host: str | None = None,
    ):
        if backend not in BACKENDS:
            raise ValueError(f"learner group backend must be one of {list(BACKENDS)}, got {backend!r}")
        if not 0 <= int(rank) < int(world_size):
            raise ValueError(f"learner group rank must lie in [0, {world_size}), got {rank}")
        self.rank, self.world_size, self.backend = int(rank), int(world_size), backend
        self.device = torch.device(device)
        host, port = split_address(address)
        timeout = datetime.timedelta(seconds=timeout_s)
        if store is None:
            if self.rank == 0:
                store = listen_store(host, port, timeout)
            else:
                store = dist.TCPStore(host, port, None, False, timeout=timeout)
        self._store = store
        if backend == "nccl":
            # torch's stub lists only the (store, rank, size, options) constructor; the binding also
            # takes (store, rank, size, timeout=its 10-minute default), the one called here.
            self._pg = dist.ProcessGroupNCCL(  # type: ignore[call-arg]
                dist.PrefixStore(name, store), self.rank, self.world_size
            )
        else:
            self._pg = gloo_group(store, name, self.rank, self.world_size, timeout, bind_host or host)
        log.info(
            "learner group %s: replica %d of %d joined %s (%s)", name, self.rank, self.world_size, address, backend
        )

    def _on_backend(self, tensor: torch.Tensor) -> torch.Tensor:
        """NCCL reduces only CUDA tensors: a CUDA copy of a CPU tensor there."""
        return tensor.to(self.device) if self.backend == "nccl" and tensor.device.type != "cuda" else tensor

    def sum_(self, tensor: torch.Tensor) -> torch.Tensor:
        work = self._on_backend(tensor)
        self._pg.allreduce([work]).wait()
        if work is not tensor:
            tensor.copy_(work.to(tensor.device))
        return tensor

    def barrier(self) -> None:
        self.sum_(torch.zeros(1))

    def close(self) -> None:
        self._pg = None
        self._store = None


def _replica_main(
    rank: int,
    fn: Callable[..., Any],
    world_size: int,
    address: str,
    backend: str,
    device: str,
    threads: int,
    args: tuple,
) -> None:
    if threads > 0:
        torch.set_num_threads(threads)
    # As the learner service's own process (ChunkService.start): freed activation and
    # gradient blocks (16-19 MB at the 4,096-sample minibatch) stay in the heap for the next
    # minibatch instead of being unmapped and faulted in again (services.wire.allocator).
    keep_freed_memory()
    host, port = split_address(address)
    store = dist.TCPStore(host, port, None, False, timeout=datetime.timedelta(seconds=300))
    reducer = ProcessGroupReducer(rank, world_size, address, backend=backend, device=device, store=store)
    try:
        fn(reducer, *args)
        reducer.barrier()  # no replica tears its group down while another still reduces
    finally:
        reducer.close()


def run_replicas(
    fn: Callable[..., Any],
    world_size: int,
    *args: Any,
    device: str = "cpu",
    threads: int = 0,
    backend: str | None = None,
) -> None:
    """Run `fn(reducer, *args)` in `world_size` new local processes, one replica each, and
    wait for all of them (an exception in any is raised here). `fn` must be importable
    (a module-level function); results travel back through files or queues it is given.
    `threads` > 0 sets torch's CPU threads per replica (one core each: threads=1)."""
    if world_size < 1:
        raise ValueError(f"learner group replicas must be >= 1, got {world_size}")
    # The rendezvous is this process's, on loopback (no port chosen here and bound later).
    store = listen_store("127.0.0.1", 0, datetime.timedelta(seconds=300))
    address = f"127.0.0.1:{store.port}"
    # Each replica's intra-op pool; inherited by the spawned interpreters before torch loads.
    env_threads = os.environ.get("OMP_NUM_THREADS")
    if threads > 0:
        os.environ["OMP_NUM_THREADS"] = str(threads)
    try:
        torch.multiprocessing.spawn(
            _replica_main,
            args=(fn, world_size, address, backend or default_backend(device), device, threads, args),
            nprocs=world_size,
            join=True,
        )
    finally:
        del store  # closes its listening socket
        if threads > 0:
            if env_threads is None:
                os.environ.pop("OMP_NUM_THREADS", None)
            else:
                os.environ["OMP_NUM_THREADS"] = env_threads


# ---------------------------------------------------------------------------------------
# The service's learner as rank 0 of a group of follower processes (local or on other nodes)


def state_fingerprint(learner: Any) -> str:
    """Digest of everything an update reads (weights, normalisers, optimiser step counts,
    generators, version): the leader resends its state when this changed outside an update
    (a restore, a resume, --init-from)."""
    h = hashlib.sha1()
    with torch.no_grad():
        for k, v in learner.model.state_dict().items():
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    h.update(learner.generator.get_state().numpy().tobytes())
    for name in ("policy_version", "discriminator_version"):
        h.update(str(getattr(learner, name, None)).encode())
    rng = getattr(learner, "rng", None)
    if rng is not None:
        h.update(repr(rng.bit_generator.state).encode())
    return h.hexdigest()


def _full_state(learner: Any) -> dict:
    if hasattr(learner, "discriminator_version"):
        return learner.state_dict(include_buffers=True)
    return learner.state_dict()


MESSAGE_TYPES = ("state", "update", "reform", "stop")


def epoch_name(epoch: int, name: str) -> str:
    """A rendezvous key or process-group prefix of the group's `epoch`: the group re-forms
    under a new epoch when a follower died after it formed (GroupLeader._reform), so no key
    or gloo pair of the group before (a frame the dead follower never read) is met again.
    Epoch 0 keeps the plain names."""
    return name if epoch == 0 else f"epoch/{epoch}/{name}"


def member_nonces(body: Any, world_size: int) -> dict[int, str] | None:
    """The {rank: incarnation} of a signed `group/form` value (None: not one)."""
    members = body.get("members") if isinstance(body, dict) else None
    if not (isinstance(members, dict) and len(members) == world_size - 1):
        return None
    try:
        out = {int(r): n for r, n in members.items()}
    except (TypeError, ValueError):
        return None
    if sorted(out) != list(range(1, world_size)) or not all(isinstance(n, str) for n in out.values()):
        return None
    return out


def _beat(store, signer: Signer, nonce: str) -> int:
    """The signed heartbeat count of the follower incarnation named `nonce` (-1: none, or
    not signed for this session). Keyed by the incarnation, not the rank: a follower beats
    from the moment it read the config, before it holds a rank, so a claim whose writer was
    killed at any point is seen to be dead (its beat stops or never starts)."""
    key = f"group/alive/{nonce}"
    try:
        if not store.check([key]):
            return -1
        return int(signer.open(key, store.get(key))["n"])
    except (ForgedValue, KeyError, TypeError, ValueError):
        return -1


def _tensor_bytes(tree: Any) -> int:
    if isinstance(tree, torch.Tensor):
        return tree.numel() * tree.element_size()
    if isinstance(tree, dict):
        return sum(_tensor_bytes(v) for v in tree.values())
    if isinstance(tree, (list, tuple)):
        return sum(_tensor_bytes(v) for v in tree)
    return 0


def group_message_limit(kind: str, cfg: Any, learner: Any, proprio_dim: int, action_dim: int) -> int:
    """The most bytes one message of the leader may declare to a follower of this config:
    the learner's full state (weights and normalisers, Adam's two moments, the policy
    average: 4x the model; the discriminators' window buffers at capacity) plus one update's
    shard at most (every actor the services may admit, InputLimits.max_actors or the
    configured count, one chunk per team size and round, twice for stale chunks), plus 1 MiB
    of header. A frame declaring more is refused before anything is allocated."""
    state = 4 * _tensor_bytes(learner.model.state_dict())
    for name in ("replay_full", "replay_masked", "demo_buf_full", "demo_buf_masked"):
        buf = getattr(learner, name, None)
        if buf is not None:
            state += 4 * int(buf.capacity) * int(buf.dim)
    actors = max(int(cfg.num_actors), InputLimits.from_env().max_actors)
    sizes = list(cfg.envs.team_sizes)
    if kind == "ppo":
        update = largest_messages(cfg, proprio_dim, action_dim)[0] * len(sizes)
    else:
        T = int(cfg.ppo.horizon)
        update = sum(T * envs_for_team_size(cfg.envs, n) * (n * (4 * FIXED_SIZES["W"] + 1) + 8) for n in sizes)
    return int(state + 2 * actors * update + (1 << 20))


class GroupLeader:
    """Rank 0 of a learner group in the service's process: stands in for the PPOLearner
    (kind 'ppo') or DiscriminatorLearner (kind 'disc') the service holds. `update` sends
    every follower its own shard (contiguous, balanced by samples; `shard_plan`) and updates
    on shard 0; every other attribute is the wrapped learner's. A PPO group's followers take
    the chunks of the env groups they own themselves (`ingress`, services.update.shard_ingress):
    their shard's message names those chunks instead of carrying them.

    address None: spawn replicas - 1 local followers, the rendezvous on a loopback port the
    kernel picks; "HOST:PORT": listen there (only there). Either way wait up to
    join_timeout_s for replicas - 1 followers to join (`follow`: a follower joins once its
    learner is built, so the group starts ready). timeout_s bounds every collective and
    message after that (a dead or hung replica). `secret`: the group secret
    (group_wire.group_key of the run's auth token); followers by address need it, local
    followers get a random one when it is None."""

    def __init__(
        self,
        learner: Any,
        kind: str,
        replicas: int,
        cfg: Any,
        timeout_s: float = 300.0,
        address: str | None = None,
        join_timeout_s: float = 600.0,
        secret: bytes | None = None,
        ingress_settings: ServiceSettings | None = None,
    ):
        if kind not in KINDS:
            raise ValueError(f"GroupLeader kind must be one of {list(KINDS)}, got {kind!r}")
        service, size_key, address_key, timeout_key, followers_var = KINDS[kind]
        if int(replicas) < 2:
            raise ValueError(f"{size_key}: a learner group needs >= 2 replicas, got {replicas}")
        external = address is not None
        if secret is None:
            if external:
                raise LearnerGroupError(
                    f"learner group {kind}: followers joining {address} ({address_key}) need the "
                    "group secret: set $TEAMHOI_GROUP_SECRET_FILE (compose secret group_secret, "
                    "deploy/make-certs.sh) or one shared $TEAMHOI_AUTH_TOKEN[_FILE] for the "
                    "service and its followers"
                )
            secret = secrets.token_bytes(32)  # handed to the local followers by their parent only
        host, port = split_address(address, address_key) if external else ("127.0.0.1", 0)
        session = secrets.token_hex(16)
        # The learner's certificate (SHA-256), "" when it serves plaintext: a PPO follower
        # serves its chunk ingress with the same certificate or not at all (_open_ingress).
        ingress_settings = ingress_settings or ServiceSettings()
        tls = ingress_settings.tls.certificate_sha256() if kind == "ppo" else ""
        self.__dict__.update(
            learner=learner,
            kind=kind,
            replicas=int(replicas),
            external=external,
            timeout_s=float(timeout_s),
            join_timeout_s=float(join_timeout_s),
            procs=[],
            _fingerprint=None,
            _seq=0,
            _broken=None,
            _claims={},
            _refused=set(),
            signer=Signer(secret, session),
            _updates=0,
            sent_bytes={r: 0 for r in range(1, int(replicas))},
            epoch=0,  # the group's formations: +1 each time it re-forms (epoch_name)
            _lock=threading.Lock(),  # an update, or a re-forming: never both
            _closing=threading.Event(),
            _lost=[],  # the followers the failed update found silent (recover)
            _secret=secret,
            _watcher=None,
            # the settings a local PPO follower serves its ingress with (its tokens, TLS, host)
            _ingress_settings=ingress_settings,
            tls=tls,
            ingress=None,
        )
        timeout = datetime.timedelta(seconds=timeout_s)
        try:
            store = listen_store(host, port, timeout)
        except Exception as exc:  # the port is taken, the host is not this machine's
            raise LearnerGroupError(
                f"learner group {kind}: cannot listen on {host}:{port} ({address_key}): {exc}"
            ) from exc
        if not external:
            address = f"127.0.0.1:{store.port}"
        self.__dict__.update(store=store, address=address)
        device = str(learner.device)
        backend = default_backend(device)
        store.set(
            "group/config",
            Signer(secret).sign(
                "group/config",
                {
                    "session": session,
                    "kind": kind,
                    "world_size": self.replicas,
                    "backend": backend,
                    "device": device,
                    "timeout_s": float(timeout_s),
                    "config": cfg.to_dict(),
                    "tls": tls,
                },
            ),
        )
        if not external:
            for r in range(1, self.replicas):
                self._start_local_follower(r)
        self._wait_for_followers()
        self._form()
        if kind == "ppo":  # the followers' chunk ingress (services.update.shard_ingress)
            # the port, not the store: the rendezvous stops listening once the group frees it
            host, store_port = split_address(address)[0], int(store.port)
            self.__dict__["ingress"] = LeaderIngress(
                lambda: dist.TCPStore(host, store_port, None, False, timeout=timeout), self.signer, self.replicas
            )
            self._open_ingress()
        where = "local processes" if not external else "followers joined by address"
        log.info("learner group %s: %d replicas on %s (%s)", kind, self.replicas, address, where)
        # Watches the followers' beats while no update runs: a follower that died after the
        # group formed is dropped and its rank given to its restart (issue 38).
        watcher = threading.Thread(target=self._watch, daemon=True, name=f"learner-group-{kind}-watch")
        self.__dict__["_watcher"] = watcher
        watcher.start()

    def _form(self) -> None:
        """Open this epoch's process groups with the admitted followers: `group/form` (signed:
        the epoch's rank -> incarnation) tells each to open them, then both groups in the
        order every follower opens them (the learner's reductions, then the control
        messages: gloo also when the reductions run on NCCL). The next update sends every
        follower the full state first (a new incarnation holds none)."""
        _, size_key, _, timeout_key, _ = KINDS[self.kind]
        epoch, host = self.epoch, split_address(self.address)[0]
        timeout = datetime.timedelta(seconds=self.timeout_s)
        key = epoch_name(epoch, "group/form")
        members = {str(r): self._claims[r]["nonce"] for r in range(1, self.replicas)}
        self.store.set(key, self.signer.sign(key, {"epoch": epoch, "members": members}))
        try:
            reducer = ProcessGroupReducer(
                0,
                self.replicas,
                self.address,
                default_backend(str(self.learner.device)),
                str(self.learner.device),
                timeout_s=self.timeout_s,
                name=epoch_name(epoch, "reduce"),
                store=self.store,
                bind_host=host,
            )
            control = gloo_group(self.store, epoch_name(epoch, "control"), 0, self.replicas, timeout, host)
        except Exception as exc:  # every follower joined the rendezvous, but not every pair connected
            self._stop_local()
            who = ", ".join(f"rank {r} {self._where(r)}" for r in range(1, self.replicas))
            raise LearnerGroupError(
                f"learner group {self.kind} ({size_key}={self.replicas}): the process group did not "
                f"form on {self.address} with {who} within {self.timeout_s:g} s ({timeout_key}): {exc}; "
                "every replica must reach every other one (a follower binds the address of "
                "its route to the leader; $GLOO_SOCKET_IFNAME names an interface)"
            ) from exc
        self.__dict__.update(reducer=reducer, control=control, _seq=0, _fingerprint=None)
        self.learner.reducer = reducer

    def _open_ingress(self) -> None:
        """The PPO followers' ingress addresses of this epoch (each incarnation publishes its
        own once its groups opened), waited for up to join_timeout_s."""
        deadline = time.monotonic() + self.join_timeout_s
        found: dict[int, str] = {}
        while len(found) < self.replicas - 1:
            for r in range(1, self.replicas):
                body = self._open(address_key(r))
                if isinstance(body, dict) and body.get("nonce") == self._claims[r]["nonce"]:
                    found[r] = str(body["address"])
                    # never hand actors a replica that does not serve the learner's certificate
                    if found[r] and body.get("tls") != self.tls:
                        log.warning(
                            "learner group %s: rank %d serves its ingress without the learner's certificate; "
                            "rank 0 takes its groups' chunks",
                            self.kind,
                            r,
                        )
                        found[r] = ""
            if len(found) < self.replicas - 1:
                now = time.monotonic()
                lost = [
                    r for r in range(1, self.replicas) if r not in found and self._stood_still(self._claims[r], now)
                ]
                if lost:  # killed before it served: re-formed with its restart, whose ingress is awaited there
                    self._reform(lost, "before its chunk ingress opened")
                    return
                if now > deadline:
                    missing = [r for r in range(1, self.replicas) if r not in found]
                    raise LearnerGroupError(
                        f"learner group {self.kind}: follower rank(s) {missing} opened no chunk ingress within "
                        f"{self.join_timeout_s:g} s"
                    )
                time.sleep(0.05)
        holders = {r: self._claims[r]["nonce"] for r in range(1, self.replicas)}
        self.ingress.open_epoch(epoch_name(self.epoch, ""), found, holders)
        log.info("learner group %s: follower ingress at %s", self.kind, found)

    def _open(self, key: str) -> Any:
        """The signed value under `key` (None: absent or not signed for this session)."""
        if not self.store.check([key]):
            return None
        raw = self.store.get(key)
        try:
            return self.signer.open(key, raw)
        except (ForgedValue, ValueError) as exc:
            if (key, raw) not in self._refused and len(self._refused) < 100:  # once per value, a few at most
                self._refused.add((key, raw))
                log.warning("learner group %s: refused %s: %s", self.kind, key, _stranger(exc, raw))
            return None

    def _stood_still(self, claim: dict, now: float) -> bool:
        """Whether `claim`'s follower beat stood still for CLAIM_STALE_S (its beat read now,
        and the moment it last changed kept in the claim)."""
        beat = _beat(self.store, self.signer, claim["nonce"])
        if beat != claim["beat"]:
            claim["beat"], claim["beat_at"] = beat, now
            return False
        return now - claim["beat_at"] > CLAIM_STALE_S

    def _admit(self) -> int:
        """One pass over the rank slots: confirm the first genuine claim of each for this
        epoch (rewriting a confirmation someone overwrote) and free the slot of a claimant
        whose beat stopped (killed while it built its learner or joined: its restart, a new
        incarnation, must be able to take the slot; issue 38); returns how many confirmed
        ranks are ready."""
        ready = 0
        now = time.monotonic()
        for r in range(1, self.replicas):
            claim = self._claims.get(r)
            if claim is not None and self._stood_still(claim, now):
                self._free(r, claim, "before the group formed")
                claim = None
            if claim is None:
                body = self._open(f"group/claim/{r}")
                if not (
                    isinstance(body, dict)
                    and body.get("rank") == r
                    and isinstance(body.get("nonce"), str)
                    and isinstance(body.get("where"), str)
                ):
                    continue
                claim = self._claims[r] = {
                    "nonce": body["nonce"],
                    "where": body["where"][:200],
                    "ready": False,
                    "beat": _beat(self.store, self.signer, body["nonce"]),
                    "beat_at": now,
                }
            key = f"group/rank/{r}"
            confirm = self.signer.sign(key, {"rank": r, "nonce": claim["nonce"], "epoch": self.epoch})
            if not (self.store.check([key]) and self.store.get(key) == confirm):
                self.store.set(key, confirm)
            if not claim["ready"]:
                body = self._open(f"group/ready/{r}")
                claim["ready"] = isinstance(body, dict) and body.get("nonce") == claim["nonce"]
            ready += claim["ready"]
        return ready

    def _free(self, rank: int, claim: dict, when: str) -> None:
        """Give up rank `rank`'s claimant, whose beat stood still for CLAIM_STALE_S (`when`:
        before or after the group formed): its confirmation, readiness and (still its) claim
        are deleted, so the next genuine claim takes the slot."""
        log.warning(
            "learner group %s: rank %d's follower %s stopped beating for %.0f s %s "
            "(killed or hung); its slot is free for the next follower (its restart)",
            self.kind,
            rank,
            claim["where"],
            CLAIM_STALE_S,
            when,
        )
        del self._claims[rank]
        for key in (f"group/rank/{rank}", f"group/ready/{rank}"):
            self.store.delete_key(key)
        body = self._open(f"group/claim/{rank}")
        if isinstance(body, dict) and body.get("nonce") == claim["nonce"]:
            self.store.delete_key(f"group/claim/{rank}")

    def _start_local_follower(self, rank: int) -> None:
        """A local follower process (learner.group_address null), for `rank`'s slot (it claims
        the first free one); the group secret passes to it from this process only."""
        p = mp.get_context("spawn").Process(
            target=_local_follower_main,
            name=f"learner-group-{self.kind}-{rank}",
            daemon=True,
            args=(self.kind, self.address, self.join_timeout_s, self._secret, self._ingress_settings),
        )
        p.start()
        self.procs.append(p)

    def _wait_for_followers(self) -> None:
        service, size_key, _, _, followers_var = KINDS[self.kind]
        want = self.replicas - 1
        deadline = time.monotonic() + self.join_timeout_s
        while (joined := self._admit()) < want:
            if self._closing.is_set():
                raise LearnerGroupError(f"learner group {self.kind}: closed while waiting for its followers")
            dead = [(p.name, p.exitcode) for p in self.procs if p.exitcode is not None]
            if dead:
                self._stop_local()
                raise LearnerGroupError(
                    f"learner group {self.kind}: local follower process(es) {dead} (name, exit "
                    f"code) ended before joining {self.address}; see their log above"
                )
            if time.monotonic() > deadline:
                # arrived: holds a confirmed rank; joined: built its learner too (follow)
                arrived = len(self._claims)
                missing = [r for r in range(1, self.replicas) if r not in self._claims]
                how = (
                    f"start {want - arrived} more with `python -m services.{service} --follow {self.address}` "
                    f"(compose: ${followers_var}={want} sizes {service}-replica)"
                    if self.external
                    else "the local follower processes did not start in time"
                )
                if not missing:
                    how = "every follower arrived but not all built their learner in time: raise the timeout"
                self._stop_local()
                raise LearnerGroupError(
                    f"learner group {self.kind} ({size_key}={self.replicas}): {arrived} of {want} followers arrived "
                    f"at {self.address} within {self.join_timeout_s:.0f} s ($TEAMHOI_GROUP_JOIN_TIMEOUT_S), {joined} "
                    f"of them ready (learner built); missing rank(s) {missing}: {how}"
                )
            time.sleep(0.05)
        log.info(
            "learner group %s: %d followers joined %s: %s",
            self.kind,
            want,
            self.address,
            ", ".join(f"rank {r} {self._where(r)}" for r in range(1, self.replicas)),
        )

    # re-forming ------------------------------------------------------------------------------
    def _watch(self) -> None:
        """While no update runs: a follower whose beat stood still for CLAIM_STALE_S (killed
        between two updates, e.g. while the service waits for a round) is dropped and the
        group re-formed with its restart, which would otherwise wait for its rank for ever
        (issue 38's chaos run stalled so)."""
        claims = self._claims
        while not self._closing.wait(HEARTBEAT_S):
            if not self._lock.acquire(blocking=False):
                continue  # an update runs: it meets a dead follower itself
            try:
                if self._closing.is_set() or self._broken is not None:
                    return
                now = time.monotonic()
                lost = [r for r in range(1, self.replicas) if self._stood_still(claims[r], now)]
                if lost:
                    self._reform(lost, "after the group formed")
            except Exception as exc:  # the store or the re-forming failed: the next update says so
                if self._broken is None:
                    self.__dict__["_broken"] = f"re-forming the group failed: {type(exc).__name__}: {exc}"
                log.error("learner group %s: %s", self.kind, self._broken)
                return
            finally:
                self._lock.release()

    def _reform(self, lost: list[int], when: str) -> None:
        """Drop the followers of `lost` ranks, re-form the group under the next epoch with
        their restarts (waited for up to join_timeout_s, LearnerGroupError after that) and the
        followers still alive (told by a 'reform' message, they wait for the new epoch's
        `group/form`). The next update sends every follower the full state."""
        survivors = [r for r in range(1, self.replicas) if r not in lost]
        epoch = self.epoch + 1
        for r in survivors:
            try:
                self._send("reform", [(r, pack({"epoch": epoch}))])
            except Exception as exc:  # it went too: its beat stops, and the slot is freed below
                log.warning("learner group %s: rank %d missed the re-forming message: %s", self.kind, r, exc)
        for r in lost:
            self._free(r, self._claims[r], when)
        self.reducer.close()
        self.__dict__.update(epoch=epoch, control=None)
        # local followers: whatever process ended is started again (nobody else restarts it)
        for p in [p for p in self.procs if p.exitcode is not None]:
            self.procs.remove(p)
            self._start_local_follower(int(p.name.rsplit("-", 1)[1]))
        self._wait_for_followers()
        self._form()
        if self.ingress is not None:
            self._open_ingress()
        log.warning(
            "learner group %s: re-formed (epoch %d) with %s",
            self.kind,
            epoch,
            ", ".join(f"rank {r} {self._where(r)}" for r in range(1, self.replicas)),
        )

    def recover(self) -> bool:
        """After an update that failed (LearnerGroupError) because followers stopped (killed):
        re-form the group with their restarts; True when it did, and the caller, holding the
        learner's state from before that update, restores it and updates again. False when
        the failure was not a follower's (rank 0's, the network's): nothing is mended."""
        with self._lock:
            if self._broken is None or not self._lost or self._closing.is_set():
                return False
            lost = list(self._lost)
            self.__dict__["_lost"] = []
            self._reform(lost, "in update")
            self.__dict__["_broken"] = None
            return True

    def _where(self, rank: int) -> str:
        claim = self._claims.get(rank)
        return claim["where"] if claim else "(unknown)"

    def __getattr__(self, name: str) -> Any:
        return getattr(self.__dict__["learner"], name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self.learner, name, value)

    # messages --------------------------------------------------------------------------------
    def _send(self, what: str, messages: Any, wait: bool = True) -> list:
        """One message (group_wire.pack: buffer, header bytes) to each follower rank: its
        signed frame under msg/<rank>/<seq> of the epoch (the follower polls the store for it), the bytes
        point to point. `messages`: {rank: packed} or (rank, packed) pairs, packed one after
        another as they are sent: each follower starts on its message as soon as it is out,
        not after every follower's is packed (issue 36). wait=False: returns the sends'
        (work, buffer) pairs still in flight, for the caller to wait on after its own work."""
        seq = self._seq
        self.__dict__["_seq"] = seq + 1
        works = []
        for rank, (data, header) in messages.items() if isinstance(messages, dict) else messages:
            key = epoch_name(self.epoch, f"msg/{rank}/{seq}")
            self.store.set(
                key,
                self.signer.sign(
                    key,
                    {
                        "type": what,
                        "header": int(header),
                        "bytes": int(data.numel()),
                        "mac": self.signer.payload_mac(key, data),
                    },
                ),
            )
            self.sent_bytes[rank] += int(data.numel())  # message bytes to each follower, for the record
            works.append((self.control.send([data], rank, 0), data))  # the buffer lives until its send ends
        if not wait:
            return works
        for work, _ in works:
            work.wait()
        return []

    def _to_all(self, what: str, obj: Any) -> None:
        packed = pack(obj)
        self._send(what, {r: packed for r in range(1, self.replicas)})

    def _sync(self) -> None:
        fp = state_fingerprint(self.learner)
        if fp != self._fingerprint:
            self._to_all("state", _full_state(self.learner))

    def _after(self) -> None:
        self.__dict__["_fingerprint"] = state_fingerprint(self.learner)

    def update(self, *args: Any) -> Any:
        """PPO: update(chunks); discriminator: update(windows (N, 625), far (N,), row_sizes (R,)).
        Raises LearnerGroupError (naming the group and the missing ranks) when a follower
        died or hung: the group left its lock step and cannot update again until `recover`
        re-formed it."""
        with self._lock:
            return self._update(*args)

    def _update(self, *args: Any) -> Any:
        if self._broken is not None:
            raise LearnerGroupError(f"learner group {self.kind} is broken since an earlier update: {self._broken}")
        if self.kind == "ppo":
            # chunks: RolloutChunks (rank 0 holds them) and HeldChunks (a follower does: its
            # message names them instead of carrying them; services.update.shard_ingress)
            (chunks,) = args
            # held by a follower that died since (the update is made again after re-forming)
            kept = [c for c in chunks if not isinstance(c, HeldChunk) or c.holder == self._claims[c.rank]["nonce"]]
            if len(kept) < len(chunks):
                log.warning(
                    "learner group ppo update %d: %d chunk(s) held by restarted followers are lost; updating without them",
                    self._updates + 1,
                    len(chunks) - len(kept),
                )
            chunks = kept
            holders = [c.rank if isinstance(c, HeldChunk) else 0 for c in chunks]
            ranks, in_order = shard_plan(holders, [c.num_agent_steps for c in chunks], self.replicas)
            if not in_order:
                log.warning(
                    "learner group ppo update %d: the followers' chunks are not in batch order (actors "
                    "routed by different ownership maps this round): each replica updates on what it holds",
                    self._updates + 1,
                )
            shards = [[c for c, r in zip(chunks, ranks) if r == p] for p in range(self.replicas)]
            newest = max(c.policy_version for c in chunks)
            messages = [
                {
                    "progress": float(self.learner.progress),
                    "newest": int(newest),
                    "shard": [_held_ref(c) if isinstance(c, HeldChunk) else c for c in shard],
                }
                for shard in shards
            ]
        else:
            windows, far, row_sizes = args
            rows = np.asarray(row_sizes, dtype=np.int64)
            sizes = shard_sizes(rows.tolist(), self.replicas)
            row_cuts = np.cumsum([0, *sizes])
            win_cuts = np.concatenate([[0], np.cumsum(rows)])[row_cuts]
            w, f = np.asarray(windows, np.float32), np.asarray(far, bool)
            shards = [
                (
                    w[win_cuts[r] : win_cuts[r + 1]],
                    f[win_cuts[r] : win_cuts[r + 1]],
                    rows[row_cuts[r] : row_cuts[r + 1]],
                )
                for r in range(self.replicas)
            ]
            messages = [{"shard": shard} for shard in shards]
        try:
            self._sync()
            # rank 0 starts its own update while the followers' bytes are still on the wire (the
            # control group's sends run beside the reduce group's collectives)
            sending = self._send("update", ((r, pack(messages[r])) for r in range(1, self.replicas)), wait=False)
            stats = self.learner.update(shards[0]) if self.kind == "ppo" else self.learner.update(*shards[0])
            for work, _ in sending:
                work.wait()
        except Exception as exc:
            # Any failure here leaves the followers mid-update (or without their message):
            # the replicas no longer run the same steps, so the group is done.
            raise self._group_failed(exc) from exc
        self._after()
        self.__dict__["_updates"] = self._updates + 1
        return stats

    def _silent_ranks(self) -> list[int]:
        """Followers whose signed heartbeat stopped (2.5 beats without one) or whose local process ended."""
        ranks = range(1, self.replicas)
        nonces = [self._claims[r]["nonce"] for r in ranks]
        before = [_beat(self.store, self.signer, n) for n in nonces]
        time.sleep(2.5 * HEARTBEAT_S)
        return [r for r, n, b in zip(ranks, nonces, before) if _beat(self.store, self.signer, n) <= b]

    def _group_failed(self, exc: BaseException) -> LearnerGroupError:
        _, size_key, _, timeout_key, _ = KINDS[self.kind]
        try:
            silent = self._silent_ranks()
        except Exception as probe:  # the store itself failed: nothing more to tell
            silent, exc = [], RuntimeError(f"{exc}; the rendezvous store failed too: {probe}")
        self.__dict__["_lost"] = silent
        if silent:
            who = ", ".join(f"rank {r} {self._where(r)}" for r in silent)
            what = f"follower {who} stopped (died, or hung past {timeout_key}={self.timeout_s:g} s)"
        else:
            what = "every follower is still alive (the failure is rank 0's or the network's)"
        msg = (
            f"learner group {self.kind} ({size_key}={self.replicas}, {self.address}) failed in update "
            f"{self._updates + 1}: {what}: {type(exc).__name__}: {exc}"
        )
        self.__dict__["_broken"] = msg
        log.error("%s", msg)
        return LearnerGroupError(msg)

    def close(self, stop_followers: bool = True) -> None:
        """With stop_followers (the run is over), a 'stop' message: the followers exit 0.
        Without (this leader fails: its service's start or loop raised), no message: each
        follower finds the leader gone and exits 1, so its supervisor (compose `restart:
        on-failure`) starts it again to join the leader's next incarnation; a follower that
        exited 0 would not be restarted, and the restarted leader would wait for it in vain."""
        self._closing.set()
        if self._watcher is not None:
            self._watcher.join(timeout=2 * HEARTBEAT_S + CLAIM_STALE_S)
        if self.ingress is not None:
            self.ingress.close()
        if self._broken is None and stop_followers:
            try:
                self._to_all("stop", None)
            except Exception as exc:  # a follower already gone: terminate the rest below
                log.warning("learner group %s: stop message failed: %s", self.kind, exc)
        for p in self.procs:
            p.join(timeout=30)
        self._stop_local()
        self.reducer.close()
        self.__dict__["control"] = None
        self.__dict__["store"] = None  # the rendezvous stops listening once freed

    def _stop_local(self) -> None:
        for p in self.procs:
            if p.is_alive():
                p.terminate()
                p.join(timeout=10)


def _held_ref(c: HeldChunk) -> dict:
    """What an update message says of a chunk its follower holds: the chunk's id."""
    k = c.key
    return {"held": [k.actor_id, k.env_group, k.policy_version, k.sequence]}


def _stranger(exc: BaseException, raw: bytes) -> str:
    """A refusal's text: the reason, and what the value says of its writer (unverified)."""
    said = ""
    for body in (bytes(raw), bytes(raw)[MAC_HEX + 1 :]) if len(raw) < 4096 else ():  # unsigned, or signed wrongly
        try:
            body = json.loads(body)
        except ValueError:
            continue
        if isinstance(body, dict) and isinstance(body.get("where"), str):
            said = f"; it says it comes from {body['where'][:120]!r} (unverified)"
    return f"{exc} (a process without the run's group secret wrote it){said}"


# ---------------------------------------------------------------------------------------
# Followers


def _local_follower_main(
    kind: str, address: str, join_timeout_s: float, secret: bytes, settings: ServiceSettings
) -> None:
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s learner-group-{kind} %(levelname)s %(message)s")
    follow(kind, address, join_timeout_s=join_timeout_s, secret=secret, settings=settings)


def _heartbeat(
    host: str, port: int, nonce: str, timeout: datetime.timedelta, stop: threading.Event, signer: Signer
) -> None:
    """Beat group/alive/<nonce> (a signed count, the first at once) on a connection of its
    own (a store client serialises its calls; the main thread's polls must not delay a beat)."""
    key = f"group/alive/{nonce}"
    try:
        store = dist.TCPStore(host, port, None, False, timeout=timeout)
        n = 0
        while True:
            store.set(key, signer.sign(key, {"n": n}))
            if stop.wait(HEARTBEAT_S):
                return
            n += 1
    except Exception as exc:  # the leader is gone: the main loop fails on its own next call
        log.warning("learner group follower %s: heartbeat stopped: %s", nonce[:8], exc)


def _poll(store, key: str, still_member: Callable[[], bool] | None = None) -> None:
    """Wait for `key` by polling (a timed-out TCPStore wait leaves its answer in the socket):
    as long as the leader lives; its death breaks the connection and raises here.
    `still_member`, asked once a second: False (the leader dropped this follower, taking
    it for dead) raises _Dropped."""
    delay, asked = 0.001, time.monotonic()
    while not store.check([key]):
        time.sleep(delay)
        delay = min(0.05, delay * 2)
        if still_member is not None and time.monotonic() - asked > HEARTBEAT_S:
            asked = time.monotonic()
            if not still_member():
                raise _Dropped(f"waiting for {key}, this follower's rank was given up by the leader")


def _wait_listening(host: str, port: int, deadline: float) -> None:
    """Until host:port accepts a connection. A TCPStore client retries by itself, but its
    back-off grows to about 12 s between tries: a follower started before its leader would
    join that much late (past a short join timeout). Plain connects every 0.2 s instead."""
    while True:
        try:
            socket.create_connection((host, port), timeout=1.0).close()
            return
        except OSError as exc:
            if time.monotonic() > deadline:
                raise TimeoutError(f"nothing listens on {host}:{port}: {exc}") from exc
            time.sleep(0.2)


def _group_config(body: Any) -> dict:
    """The signed group config's fields, each of its declared type (ForgedValue otherwise)."""
    types = {
        "session": str,
        "kind": str,
        "world_size": int,
        "backend": str,
        "device": str,
        "timeout_s": float,
        "config": dict,
        "tls": str,
    }
    if not isinstance(body, dict) or set(body) != set(types):
        raise ForgedValue(
            f"group/config: fields {sorted(body) if isinstance(body, dict) else body!r}, expected {sorted(types)}"
        )
    for name, tp in types.items():
        if not isinstance(body[name], tp) or isinstance(body[name], bool):
            raise ForgedValue(f"group/config: {name} = {body[name]!r} is not a {tp.__name__}")
    if (
        body["kind"] not in KINDS
        or body["backend"] not in BACKENDS
        or body["world_size"] < 2
        or not body["timeout_s"] > 0
    ):
        raise ForgedValue(
            f"group/config: kind {body['kind']!r}, backend {body['backend']!r}, world size "
            f"{body['world_size']}, timeout {body['timeout_s']}"
        )
    return body


def _confirmed(store, signer: Signer, rank: int) -> tuple[str, int] | None:
    """The incarnation (nonce) the leader confirmed for `rank` and the group epoch it will
    join (None: none yet, or an outsider's value: the leader rewrites its own)."""
    key = f"group/rank/{rank}"
    if not store.check([key]):
        return None
    try:
        body = signer.open(key, store.get(key))
    except ForgedValue:
        return None
    if not (isinstance(body, dict) and body.get("rank") == rank):
        return None
    nonce, epoch = body.get("nonce"), body.get("epoch")
    if not isinstance(nonce, str) or not isinstance(epoch, int) or isinstance(epoch, bool) or epoch < 0:
        return None
    return nonce, epoch


def _await_form(store, signer: Signer, epoch: int, rank: int, nonce: str, world_size: int) -> None:
    """Until the leader's signed `group/form` of `epoch` names this incarnation for `rank`
    (the leader opens the epoch's process groups then); _Dropped when it names another
    one, or the leader gave this follower's rank up meanwhile."""
    key = epoch_name(epoch, "group/form")
    refused = False
    while True:
        _poll(store, key, lambda: (_confirmed(store, signer, rank) or ("",))[0] == nonce)
        try:
            body = signer.open(key, store.get(key))
            members = member_nonces(body, world_size) if body.get("epoch") == epoch else None
        except (ForgedValue, AttributeError) as exc:
            members = None
            if not refused:
                refused = True
                log.warning("learner group follower: refused %s: %s", key, exc)
        if members is not None:
            if members[rank] != nonce:
                raise _Dropped(f"{key} gives rank {rank} to another incarnation")
            return
        time.sleep(0.1)


def _claim_rank(store, signer: Signer, world_size: int, nonce: str, where: str, deadline: float) -> int | None:
    """The rank slot the leader confirms for this follower incarnation (`nonce`); None: every
    slot is held by a live follower (the group is full). A slot whose claim is not signed
    for this session (an outsider's write) is taken over by compare-and-set; the leader's
    confirmation decides between two genuine claims of one slot. A slot held by another
    incarnation counts as full only while that one beats: a holder whose beat stands still
    (a follower killed while the group formed, whose restart this may be) is waited out,
    since the leader frees its slot after CLAIM_STALE_S (GroupLeader._free), or the leader
    itself is gone and this follower joins its next incarnation (issue 38). Raises
    TimeoutError at `deadline`."""
    beats: dict[str, tuple[int, float, bool]] = {}  # holder -> (beat, when it last changed, seen changing)
    told: set[str] = set()  # stale holders already logged
    while True:
        undecided = False  # a slot may still become ours
        for r in range(1, world_size):
            key = f"group/claim/{r}"
            mine = signer.sign(key, {"rank": r, "nonce": nonce, "where": where})
            held = store.compare_set(key, "", mine)
            for _ in range(1000):
                if held == mine:
                    break
                try:
                    signer.open(key, held)
                    break  # another genuine follower's
                except ForgedValue:
                    held = store.compare_set(key, held, mine)
            if held == mine:
                confirmed = _confirmed(store, signer, r)
                holder = confirmed[0] if confirmed else None
                if holder == nonce:
                    return r
                if holder is None:  # the leader has not confirmed it yet: hold this one slot only
                    undecided = True  # (claiming on would take a second rank for this one follower)
                    break
            else:
                try:
                    body = signer.open(key, held)
                    holder = body.get("nonce") if isinstance(body, dict) else None
                except ForgedValue:  # an outsider won every compare-and-set above: try again
                    holder = None
                if not isinstance(holder, str):
                    undecided = True
                    continue
            beat, now = _beat(store, signer, holder), time.monotonic()
            last = beats.get(holder)
            if last is None or beat != last[0]:
                beats[holder] = (beat, now, last is not None)
            last = beats[holder]
            if not (last[2] and now - last[1] <= CLAIM_STALE_S):  # not seen beating (yet), or stopped
                undecided = True
                if now - last[1] > CLAIM_STALE_S and holder not in told:
                    told.add(holder)
                    log.warning(
                        "learner group follower %s: rank %d is held by an incarnation whose beat stood still "
                        "for %.0f s (killed?); waiting for the leader to free the slot",
                        where,
                        r,
                        CLAIM_STALE_S,
                    )
        if not undecided:
            return None
        if time.monotonic() > deadline:
            raise TimeoutError("every rank slot stayed held by a claim the leader did not free")
        time.sleep(0.1)


class _LeaderLost(Exception):
    """The leader's rendezvous went away before this follower's group formed (the leader
    restarted, or failed while this follower waited for a rank): join its next incarnation."""


class _Dropped(Exception):
    """The leader gave this follower's rank up (its beat stood still past CLAIM_STALE_S:
    hung or stopped): it must not open a group whose rank another incarnation holds."""


@dataclasses.dataclass
class _Session:
    """What a follower holds once the leader of one session confirmed its rank, it built its
    learner and said it is ready."""

    store: Any
    signer: Signer
    rank: int
    world_size: int
    backend: str
    device: str
    timeout_s: float
    bind_host: str
    learner: Any
    limit: int
    cfg: Any  # the run's TrainConfig, from the leader's signed config
    dims: tuple[int, int]  # (proprio, action) widths of the learner
    stop: threading.Event
    nonce: str  # this incarnation's
    epoch: int  # the group formation it joined (epoch_name)
    tls: str  # the learner's certificate (SHA-256; "": plaintext), from the signed config


def follow(
    kind: str,
    address: str,
    join_timeout_s: float = 600.0,
    secret: bytes | None = None,
    settings: ServiceSettings | None = None,
) -> int:
    """A follower replica: join the group rank 0 leads at `address` (a rank slot, the run's
    config from its store, both signed with the group secret `secret`), build the run's
    learner as the service does, then follow rank 0's signed messages: 'state' (full
    state), 'update' (progress, shard), 'stop'. Returns 0 after 'stop'; a leader that dies
    once the group formed, a failed update, a missing or wrong secret raise. A leader lost
    before the group formed (it restarted, or failed while this follower waited for a rank)
    is no error: the follower joins its next incarnation at the same address, within
    join_timeout_s (issue 38: whatever phase the group is in, a restarted follower rejoins).
    A PPO follower also serves the chunks of the env groups it owns (`FollowerIngress`, on
    `settings`' learner host, a port the kernel picks; default settings: loopback)."""
    if kind not in KINDS:
        raise ValueError(f"learner group kind must be one of {list(KINDS)}, got {kind!r}")
    service = KINDS[kind][0]
    host, port = split_address(address, f"--follow of services.{service}")
    me = f"on {socket.gethostname()} pid {os.getpid()}"
    if not secret:
        raise LearnerGroupError(
            f"learner group follower {me}: refused to join {address}: no group secret (set "
            "$TEAMHOI_GROUP_SECRET_FILE, the run's group_secret, or the one shared "
            "$TEAMHOI_AUTH_TOKEN[_FILE])"
        )
    deadline = time.monotonic() + join_timeout_s
    built: dict = {}  # the learner built for the leader's config: kept across its incarnations
    while True:
        try:
            session = _join_session(kind, address, secret, join_timeout_s, deadline, built)
            break
        except (_LeaderLost, _Dropped) as exc:
            if time.monotonic() > deadline:
                raise LearnerGroupError(
                    f"learner group follower {me}: no leader answered at {address} within {join_timeout_s:g} "
                    f"s ($TEAMHOI_GROUP_JOIN_TIMEOUT_S): {exc}"
                ) from exc
            if isinstance(exc, _LeaderLost):
                what = (
                    f"the leader at {address} went away before the group formed ({exc}); joining its next incarnation"
                )
            else:
                what = f"dropped by the leader before the group formed ({exc}); joining again"
            log.warning("learner group %s follower %s: %s", kind, me, what)
            time.sleep(0.5)
    store, signer, rank, world_size = session.store, session.signer, session.rank, session.world_size
    learner, limit, stop, epoch = session.learner, session.limit, session.stop, session.epoch

    def still_member() -> bool:
        confirmed = _confirmed(store, signer, rank)
        return confirmed is not None and confirmed[0] == session.nonce

    reducer, control = _open_groups(kind, address, session, epoch)
    learner.reducer = reducer
    ingress = _open_ingress(kind, host, port, session, settings or ServiceSettings()) if kind == "ppo" else None
    seq = 0
    try:
        while True:
            key = epoch_name(epoch, f"msg/{rank}/{seq}")
            try:
                _poll(store, key, still_member)
                raw = store.get(key)
                store.delete_key(key)
            except _Dropped as exc:
                raise LearnerGroupError(f"learner group {kind} rank {rank}: dropped by the leader: {exc}") from exc
            except Exception as exc:
                raise LearnerGroupError(f"learner group {kind} rank {rank}: leader at {address} gone: {exc}") from exc
            try:
                what, header, size, mac = _frame(signer.open(key, raw), limit)
            except ForgedValue as exc:
                # Nothing is allocated from an unsigned frame; the leader's own follows.
                log.warning(
                    "learner group %s rank %d: refused %s: %s; nothing allocated", kind, rank, key, _stranger(exc, raw)
                )
                continue
            try:
                data = torch.empty(size, dtype=torch.uint8)
                control.recv([data], 0, 0).wait()
                if not hmac.compare_digest(signer.payload_mac(key, data), mac):
                    raise ForgedValue(f"{key}: the {size} bytes received do not match the signed frame's HMAC")
                seq += 1
                if what == "stop":
                    log.warning("learner group %s rank %d: stopped by the leader after %d messages", kind, rank, seq)
                    return 0
                msg = unpack(data, header)
                if what == "reform":
                    # another follower died: the group opens again under the next epoch with its restart
                    epoch, seq = int(msg["epoch"]), 0
                    reducer.close()
                    log.warning("learner group %s rank %d: re-forming (epoch %d)", kind, rank, epoch)
                    _await_form(store, signer, epoch, rank, session.nonce, world_size)
                    reducer, control = _open_groups(kind, address, session, epoch)
                    learner.reducer = reducer
                    if ingress is not None:
                        ingress.open_epoch(epoch_name(epoch, ""))
                elif ingress is not None:  # PPO: the normaliser its screening reads changes
                    with ingress.learner_lock:
                        if what == "state":
                            learner.load_state_dict(msg)
                        else:
                            learner.set_progress(msg["progress"])
                            learner.update([ingress.take(c) if isinstance(c, dict) else c for c in msg["shard"]])
                    if what == "update":
                        ingress.prune(msg["newest"])
                elif what == "state":
                    learner.load_state_dict(msg)
                else:
                    learner.update(*msg["shard"])
            except Exception as exc:  # a replica (rank 0 included) died or hung mid-update
                raise LearnerGroupError(
                    f"learner group {kind} rank {rank}: message {seq} from {address} "
                    f"failed: {type(exc).__name__}: {exc}"
                ) from exc
    finally:
        stop.set()
        reducer.close()
        if ingress is not None:
            if ingress.server is not None:
                # what it served itself, not rank 0's forwards (deploy/compose_check.py reads it)
                took = ingress.counts()
                log.warning(
                    "learner group %s rank %d: chunk ingress took %d chunks (%d bytes) from actors directly",
                    kind,
                    rank,
                    took["chunks"],
                    took["bytes"],
                )
            ingress.stop()


def _open_ingress(kind: str, host: str, port: int, session: _Session, settings: ServiceSettings) -> FollowerIngress:
    """This PPO follower's chunk ingress, its address published (signed, with this
    incarnation's nonce and the certificate it serves) for the leader to hand to the actors.
    It serves as the learner does (docs/services.md "Sharded ingress"), or publishes "" and
    serves no port at all (rank 0 takes its groups' chunks and forwards its shard, as before
    sharded ingress), saying why in one line: when it holds no caller's token (a compose
    replica mounts the group secret only) it must not serve actors off loopback
    unauthenticated; when the learner serves TLS it must serve the learner's certificate,
    never plaintext (`ingress_tls`)."""
    timeout = datetime.timedelta(seconds=session.timeout_s)
    serve_host = settings.learner_address.rpartition(":")[0] or "127.0.0.1"
    refusal = ""
    if not (settings.caller_tokens() or is_loopback(f"{serve_host}:0")):
        refusal = "no caller tokens ($TEAMHOI_ACTOR_TOKEN_FILE)"
    tls, why = ingress_tls(session.tls, settings)
    refusal = refusal or why
    try:
        ingress = FollowerIngress(
            lambda: dist.TCPStore(host, port, None, False, timeout=timeout),
            session.signer,
            session.rank,
            session.cfg,
            session.learner,
            *session.dims,
            settings,
            None if refusal else serve_host,
            tls,
        )
    except Exception as exc:  # the port: nothing this follower can serve with
        session.stop.set()
        raise LearnerGroupError(f"learner group {kind} rank {session.rank}: no chunk ingress: {exc}") from exc
    ingress.open_epoch(epoch_name(session.epoch, ""))
    advertised = session.bind_host if ingress.host in WILDCARD_HOSTS else ingress.host
    where = "" if refusal else f"{advertised}:{ingress.port}"
    key = address_key(session.rank)
    body = {"address": where, "nonce": session.nonce, "tls": session.tls if where else ""}
    session.store.set(key, session.signer.sign(key, body))
    if refusal:
        log.warning(
            "learner group %s rank %d: %s: no chunk ingress; actors send this replica's chunks to rank 0, "
            "which forwards its shard",
            kind,
            session.rank,
            refusal,
        )
    else:
        log.warning(
            "learner group %s rank %d: chunk ingress on %s (%s)",
            kind,
            session.rank,
            where,
            "TLS, the learner's certificate" if tls else "plaintext",
        )
    return ingress


def ingress_tls(learner_tls: str, settings: ServiceSettings) -> tuple[TlsFiles | None, str]:
    """(the TLS a follower's ingress serves with `settings`, "" or why it cannot serve) when
    its learner serves the certificate of SHA-256 `learner_tls` ("": plaintext). The learner's
    certificate is the group's identity: actors verify a replica as the learner (its address
    is picked when it starts: no certificate could name it), so a replica of a TLS learner
    serves that very certificate (local followers get the learner's files from their parent,
    `--follow` reads $TEAMHOI_TLS_CERT / $TEAMHOI_TLS_KEY). A plaintext learner's replicas
    serve plaintext too: its actors hold no CA to verify one with."""
    if not learner_tls:
        return None, ""
    tls = settings.tls
    try:
        if not tls.cert:
            raise TlsUnavailable("the learner serves TLS and this replica has no certificate ($TEAMHOI_TLS_CERT)")
        if tls.certificate_sha256() != learner_tls:
            raise TlsUnavailable(
                f"its certificate {tls.cert} is not the learner's (actors verify a replica as the learner)"
            )
        tls.server_credentials()  # readable, and the key is the certificate's
    except TlsUnavailable as exc:
        return None, str(exc)
    return tls, ""


def _open_groups(kind: str, address: str, session: _Session, epoch: int) -> tuple[ProcessGroupReducer, Any]:
    """This follower's two process groups of `epoch` (the reductions, the control messages),
    in the leader's order (GroupLeader._form)."""
    timeout = datetime.timedelta(seconds=session.timeout_s)
    try:
        reducer = ProcessGroupReducer(
            session.rank,
            session.world_size,
            address,
            session.backend,
            session.device,
            timeout_s=session.timeout_s,
            name=epoch_name(epoch, "reduce"),
            store=session.store,
            bind_host=session.bind_host,
        )
        control = gloo_group(
            session.store, epoch_name(epoch, "control"), session.rank, session.world_size, timeout, session.bind_host
        )
    except Exception as exc:  # the leader gave up waiting for the others, or cannot reach us back
        session.stop.set()
        raise LearnerGroupError(
            f"learner group {kind} rank {session.rank}: the group of {session.world_size} did not form at "
            f"{address} within {session.timeout_s:g} s: {exc}"
        ) from exc
    log.warning(
        "learner group %s: follower rank %d of %d joined %s from %s (epoch %d)",
        kind,
        session.rank,
        session.world_size,
        address,
        session.bind_host,
        epoch,
    )
    return reducer, control


READY_GATE_ENV = "TEAMHOI_GROUP_READY_GATE"


def _hold_at_gate(deadline: float) -> None:
    """While the file named by $TEAMHOI_GROUP_READY_GATE exists (and the join deadline has
    not passed), a follower that holds its confirmed rank waits before it says it is ready,
    still beating. It makes the phase "rank confirmed, learner not ready" one that lasts
    until whoever holds the gate removes the file: a chaos test SIGKILLs a follower in that
    phase every time instead of racing a build that a cached learner makes instant."""
    gate = os.environ.get(READY_GATE_ENV, "").strip()
    if not gate:
        return
    while os.path.exists(gate) and time.monotonic() < deadline:
        time.sleep(0.05)


def _join_session(
    kind: str, address: str, secret: bytes, join_timeout_s: float, deadline: float, built: dict
) -> _Session:
    """Join the session of the leader listening at `address` now: its signed config, a rank
    slot (claimed, confirmed), the learner (built once per config, `built`), readiness said.
    Raises _LeaderLost when the leader's store fails meanwhile, LearnerGroupError for what
    no retry mends (no leader at all by `deadline`, a config not signed with `secret`,
    another kind of group, a full group)."""
    service, size_key, _, _, followers_var = KINDS[kind]
    host, port = split_address(address, f"--follow of services.{service}")
    me = f"on {socket.gethostname()} pid {os.getpid()}"
    join = datetime.timedelta(seconds=join_timeout_s)
    try:
        _wait_listening(host, port, deadline)
    except TimeoutError as exc:
        raise LearnerGroupError(
            f"learner group follower: no leader answered at {address} within {join_timeout_s:g} "
            f"s ($TEAMHOI_GROUP_JOIN_TIMEOUT_S): {exc}"
        ) from exc
    try:
        store = dist.TCPStore(host, port, None, False, timeout=join)
        store.wait(["group/config"])
        raw = store.get("group/config")
    except Exception as exc:  # it stopped listening again: restarting
        raise _LeaderLost(str(exc)) from exc
    try:
        conf = _group_config(Signer(secret).open("group/config", raw))
    except (ForgedValue, ValueError) as exc:
        raise LearnerGroupError(
            f"learner group follower {me}: refused to join {address}: its group/config is not "
            f"signed with this follower's group secret ({exc}): this follower's group secret (or "
            "shared auth token) is not the leader run's, or another process wrote the key; nothing "
            "of it was used"
        ) from exc
    leads, world_size = conf["kind"], conf["world_size"]
    if leads != kind:
        raise LearnerGroupError(
            f"learner group follower: {address} leads a {KINDS[leads][0]!r} group, not a "
            f"{service!r} one (use python -m services.{KINDS[leads][0]} --follow)"
        )
    signer = Signer(secret, conf["session"])
    bind_host = source_address(host, port)
    where = f"on {socket.gethostname()} ({bind_host}) pid {os.getpid()}"
    nonce = secrets.token_hex(16)  # names this incarnation's beat, claims, confirmation and readiness
    # Beating from now on, before any claim: a claim whose writer dies at any later point is
    # seen to be dead (its beat stops), and the leader frees its slot for the next one.
    stop = threading.Event()
    threading.Thread(
        target=_heartbeat,
        args=(host, port, nonce, join, stop, signer),
        daemon=True,
        name=f"learner-group-{kind}-{nonce[:8]}-heartbeat",
    ).start()

    def claim() -> int:
        try:
            rank = _claim_rank(store, signer, world_size, nonce, where, deadline)
        except TimeoutError as exc:
            stop.set()
            raise LearnerGroupError(
                f"learner group follower {where}: no rank at {address} within {join_timeout_s:g} s "
                f"($TEAMHOI_GROUP_JOIN_TIMEOUT_S): {exc}"
            ) from exc
        except Exception as exc:  # the store failed: the leader is gone
            stop.set()
            raise _LeaderLost(str(exc)) from exc
        if rank is None:
            stop.set()
            raise LearnerGroupError(
                f"learner group {kind} at {address} is full: {size_key}={world_size} has "
                f"{world_size - 1} followers already; start {world_size - 1} (${followers_var})"
            )
        return rank

    claim()  # a slot first: a follower too many learns it before it builds anything
    device = conf["device"]
    key = json.dumps(conf["config"], sort_keys=True) + device
    if built.get("key") != key:
        cfg = TrainConfig.from_dict(conf["config"])
        # The leader's device kind, not this node's `auto`: the backend (NCCL or gloo) is the
        # leader's choice and every replica must hold its tensors where that backend reduces.
        cfg.device = "cuda" if device.startswith("cuda") else "cpu"
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        # Built before joining: the leader's first message then finds every replica ready, and
        # the build's time counts against the join timeout, not against the collective one.
        run = build_run_learners(cfg)
        learner = run.ppo if kind == "ppo" else run.disc
        built.clear()
        built.update(
            key=key,
            learner=learner,
            limit=group_message_limit(kind, cfg, learner, run.proprio_dim, run.action_dim),
            cfg=cfg,
            dims=(run.proprio_dim, run.action_dim),
        )
        del run  # the other learner (and its buffers) is rank 0's business
    # The slot again (at once when it is still this follower's: a leader that took this
    # one for dead while it built its learner gave the slot up; another one is claimed).
    rank = claim()
    _hold_at_gate(deadline)
    ready_key = f"group/ready/{rank}"
    try:
        store.set(ready_key, signer.sign(ready_key, {"rank": rank, "nonce": nonce}))
        confirmed = _confirmed(store, signer, rank)
        if confirmed is None or confirmed[0] != nonce:
            raise _Dropped(f"rank {rank} was given up by the leader while this follower said it is ready")
        epoch = confirmed[1]
        _await_form(store, signer, epoch, rank, nonce, world_size)
    except _Dropped:
        stop.set()
        raise
    except Exception as exc:
        stop.set()
        raise _LeaderLost(str(exc)) from exc
    return _Session(
        store=store,
        signer=signer,
        rank=rank,
        world_size=world_size,
        backend=conf["backend"],
        device=device,
        timeout_s=conf["timeout_s"],
        bind_host=bind_host,
        learner=built["learner"],
        limit=built["limit"],
        cfg=built["cfg"],
        dims=built["dims"],
        stop=stop,
        nonce=nonce,
        epoch=epoch,
        tls=conf["tls"],
    )


def _frame(body: Any, limit: int) -> tuple[str, int, int, str]:
    """A signed message frame's (type, header bytes, total bytes, payload HMAC), each checked:
    the total against `limit` (group_message_limit) before anything is allocated."""
    if not (
        isinstance(body, dict)
        and set(body) == {"type", "header", "bytes", "mac"}
        and body["type"] in MESSAGE_TYPES
        and isinstance(body["mac"], str)
    ):
        raise ForgedValue(f"frame {str(body)[:120]} is not {{type in {list(MESSAGE_TYPES)}, header, bytes, mac}}")
    size, header = body["bytes"], body["header"]
    if not (isinstance(size, int) and isinstance(header, int) and 0 < header <= size <= limit):
        raise ForgedValue(
            f"frame declares {size!r} bytes with a header of {header!r}; allowed: 0 < header <= "
            f"bytes <= {limit} (group_message_limit of this config)"
        )
    return body["type"], header, size, body["mac"]


def group_secret(settings: Any) -> bytes | None:
    """The group key of a service's (or follower's) settings: derived from the run's group secret
    (`credentials.group_secret`, $TEAMHOI_GROUP_SECRET[_FILE]: per-role credentials, where a
    follower holds nothing else), else from the one shared auth token; None without either."""
    secret = settings.credentials.group_secret or settings.auth_token
    return group_key(secret) if secret else None


def lead_groups(
    built: Any,
    cfg: Any,
    kinds: tuple[str, ...],
    join_timeout_s: float = 600.0,
    secret: bytes | None = None,
    ingress_settings: ServiceSettings | None = None,
) -> list[GroupLeader]:
    """For each of `kinds` ('ppo': learner.*, 'disc': amp.*) with replicas above 1, replace
    the built learner (services.update.learners.RunLearners) by a GroupLeader of that many
    replicas: local followers, or followers joining `group_address` (waited for up to
    join_timeout_s, ServiceSettings.group_join_timeout_s); returns the leaders (close them
    when the service stops). `secret`: the group secret (`group_secret(settings)`; None:
    local followers only, with a random one). `ingress_settings`: the learner service's, which
    its local PPO followers serve their chunk ingress with."""
    leaders = []
    if "ppo" in kinds and cfg.learner.replicas > 1:
        g = cfg.learner
        built.ppo = GroupLeader(
            built.ppo,
            "ppo",
            g.replicas,
            cfg,
            timeout_s=g.group_timeout_s,
            address=g.group_address,
            join_timeout_s=join_timeout_s,
            secret=secret,
            ingress_settings=ingress_settings,
        )
        leaders.append(built.ppo)
    if "disc" in kinds and built.disc is not None and cfg.amp.replicas > 1:
        g = cfg.amp
        built.disc = GroupLeader(
            built.disc,
            "disc",
            g.replicas,
            cfg,
            timeout_s=g.group_timeout_s,
            address=g.group_address,
            join_timeout_s=join_timeout_s,
            secret=secret,
        )
        leaders.append(built.disc)
    return leaders
