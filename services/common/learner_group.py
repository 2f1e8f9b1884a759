"""A learner group over torch.distributed (issue 27): K replica processes of the PPO or AMP
learner that reduce their updates with all-reduce (gloo on CPU, NCCL on CUDA).

The learners see the group only as a `teamhoi.nn.reducer.Reducer`; this module is the one
place that opens the process group (a TCP rendezvous, hence in services/, not in the
library). Every replica of a group calls `ProcessGroupReducer(rank, world_size, address)`
with the same address (rank 0 listens on it), then passes the reducer to its learner.

`run_replicas(fn, K, *args)` starts K local processes (torch.multiprocessing spawn, one
free port) and calls `fn(reducer, *args)` in each: local mode, the learner benchmark and
the equivalence tests use it. See docs/services.md ("Learner group").
"""

from __future__ import annotations

import datetime
import hashlib
import logging
import os
import pickle
import socket
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

log = logging.getLogger(__name__)

BACKENDS = ("gloo", "nccl")


def default_backend(device: str) -> str:
    """NCCL for CUDA learners, gloo for CPU ones."""
    return "nccl" if str(device).startswith("cuda") else "gloo"


class ProcessGroupReducer:
    """`Reducer` over a torch.distributed process group (all-reduce SUM).

    address: "host:port" of rank 0's rendezvous. With NCCL, CPU tensors are summed through
    a copy on `device` (NCCL reduces only CUDA tensors); gloo sums them in place.

    The group is its own process group object (a TCPStore under `name` and a gloo / NCCL
    backend), not torch's default group, so one process can lead several groups (local
    mode: the PPO learner's and the discriminator's)."""

    def __init__(self, rank: int, world_size: int, address: str, backend: str = "gloo",
                 device: str | torch.device = "cpu", timeout_s: float = 300.0, name: str = "learner"):
        if backend not in BACKENDS:
            raise ValueError(f"learner group backend must be one of {list(BACKENDS)}, got {backend!r}")
        if not 0 <= int(rank) < int(world_size):
            raise ValueError(f"learner group rank must lie in [0, {world_size}), got {rank}")
        self.rank, self.world_size, self.backend = int(rank), int(world_size), backend
        self.device = torch.device(device)
        host, port = address.rsplit(":", 1)
        timeout = datetime.timedelta(seconds=timeout_s)
        self._store = dist.TCPStore(host, int(port), self.world_size, self.rank == 0, timeout=timeout)
        store = dist.PrefixStore(name, self._store)
        if backend == "nccl":
            self._pg = dist.ProcessGroupNCCL(store, self.rank, self.world_size)
        else:
            self._pg = dist.ProcessGroupGloo(store, self.rank, self.world_size, timeout)
        log.info("learner group %s: replica %d of %d joined %s (%s)", name, self.rank, self.world_size, address, backend)

    def _on_backend(self, tensor: torch.Tensor) -> torch.Tensor:
        """NCCL reduces only CUDA tensors: a CUDA copy of a CPU tensor there."""
        return tensor.to(self.device) if self.backend == "nccl" and tensor.device.type != "cuda" else tensor

    def sum_(self, tensor: torch.Tensor) -> torch.Tensor:
        work = self._on_backend(tensor)
        self._pg.allreduce([work]).wait()
        if work is not tensor:
            tensor.copy_(work.to(tensor.device))
        return tensor

    def broadcast_object(self, obj: Any = None) -> Any:
        """Rank 0's `obj` on every replica (pickled; the others pass None)."""
        if self.rank == 0:
            data = torch.frombuffer(bytearray(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)), dtype=torch.uint8)
            size = torch.tensor([data.numel()], dtype=torch.int64)
        else:
            size = torch.zeros(1, dtype=torch.int64)
        self._broadcast(size)
        if self.rank != 0:
            data = torch.empty(int(size[0]), dtype=torch.uint8)
        self._broadcast(data)
        return obj if self.rank == 0 else pickle.loads(data.numpy().tobytes())

    def _broadcast(self, tensor: torch.Tensor) -> None:
        work = self._on_backend(tensor)
        self._pg.broadcast(work, 0).wait()
        if work is not tensor:
            tensor.copy_(work.to(tensor.device))

    def barrier(self) -> None:
        self.sum_(torch.zeros(1))

    def close(self) -> None:
        self._pg = None
        self._store = None


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _replica_main(rank: int, fn: Callable[..., Any], world_size: int, address: str, backend: str, device: str,
                  threads: int, args: tuple) -> None:
    if threads > 0:
        torch.set_num_threads(threads)
    reducer = ProcessGroupReducer(rank, world_size, address, backend=backend, device=device)
    try:
        fn(reducer, *args)
        reducer.barrier()  # no replica tears its group down while another still reduces
    finally:
        reducer.close()


def run_replicas(fn: Callable[..., Any], world_size: int, *args: Any, device: str = "cpu", threads: int = 0,
                 backend: str | None = None) -> None:
    """Run `fn(reducer, *args)` in `world_size` new local processes, one replica each, and
    wait for all of them (an exception in any is raised here). `fn` must be importable
    (a module-level function); results travel back through files or queues it is given.
    `threads` > 0 sets torch's CPU threads per replica (one core each: threads=1)."""
    if world_size < 1:
        raise ValueError(f"learner group replicas must be >= 1, got {world_size}")
    address = f"127.0.0.1:{free_port()}"
    # Each replica's intra-op pool; inherited by the spawned interpreters before torch loads.
    env_threads = os.environ.get("OMP_NUM_THREADS")
    if threads > 0:
        os.environ["OMP_NUM_THREADS"] = str(threads)
    try:
        torch.multiprocessing.spawn(_replica_main, args=(fn, world_size, address, backend or default_backend(device),
                                                         device, threads, args),
                                    nprocs=world_size, join=True)
    finally:
        if threads > 0:
            if env_threads is None:
                os.environ.pop("OMP_NUM_THREADS", None)
            else:
                os.environ["OMP_NUM_THREADS"] = env_threads


# ---------------------------------------------------------------------------------------
# Local mode: the service's learner as rank 0 of a group of local follower processes


def shard_sizes(weights: list[int], parts: int) -> list[int]:
    """Split items of `weights` (in order) into `parts` contiguous non-empty runs of about
    equal total weight; returns the run lengths. Contiguous runs keep the single learner's
    sample order (rank order = item order), which makes the group's update equal its."""
    if len(weights) < parts:
        raise ValueError(f"learner group: {len(weights)} items for {parts} replicas; every replica needs one "
                         "(fewer replicas, or more actors / environment groups per update)")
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


class GroupLeader:
    """Rank 0 of a learner group in the service's process: stands in for the PPOLearner
    (kind 'ppo') or DiscriminatorLearner (kind 'disc') the service holds. `update` sends
    every follower its shard (contiguous, balanced by samples) and updates on shard 0;
    every other attribute is the wrapped learner's."""

    def __init__(self, learner: Any, kind: str, replicas: int, cfg: Any, timeout_s: float = 300.0):
        if kind not in ("ppo", "disc"):
            raise ValueError(f"GroupLeader kind must be 'ppo' or 'disc', got {kind!r}")
        import multiprocessing as mp

        self.__dict__.update(learner=learner, kind=kind, replicas=int(replicas), _fingerprint=None)
        device = str(learner.device)
        address = f"127.0.0.1:{free_port()}"
        ctx = mp.get_context("spawn")
        self.__dict__["procs"] = [
            ctx.Process(target=_follower_main, name=f"learner-group-{kind}-{r}", daemon=True,
                        args=(kind, r, self.replicas, address, cfg.to_dict(), default_backend(device), device,
                              timeout_s))
            for r in range(1, self.replicas)
        ]
        for p in self.procs:
            p.start()
        self.__dict__["reducer"] = ProcessGroupReducer(0, self.replicas, address, default_backend(device), device,
                                                       timeout_s=timeout_s, name=kind)
        learner.reducer = self.reducer
        log.info("learner group %s: %d replicas (%d follower processes)", kind, self.replicas, len(self.procs))

    def __getattr__(self, name: str) -> Any:
        return getattr(self.__dict__["learner"], name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self.learner, name, value)

    def _sync(self) -> None:
        fp = state_fingerprint(self.learner)
        if fp != self._fingerprint:
            self.reducer.broadcast_object(("state", _full_state(self.learner)))

    def _after(self) -> None:
        self.__dict__["_fingerprint"] = state_fingerprint(self.learner)

    def update(self, *args: Any) -> Any:
        """PPO: update(chunks); discriminator: update(windows (N, 625), far (N,), row_sizes (R,))."""
        self._sync()
        if self.kind == "ppo":
            (chunks,) = args
            sizes = shard_sizes([c.num_agent_steps for c in chunks], self.replicas)
            cuts = np.cumsum([0, *sizes])
            shards = [list(chunks[cuts[r]:cuts[r + 1]]) for r in range(self.replicas)]
            self.reducer.broadcast_object(("update", float(self.learner.progress), shards))
            stats = self.learner.update(shards[0])
        else:
            windows, far, row_sizes = args
            rows = np.asarray(row_sizes, dtype=np.int64)
            sizes = shard_sizes(rows.tolist(), self.replicas)
            row_cuts = np.cumsum([0, *sizes])
            win_cuts = np.concatenate([[0], np.cumsum(rows)])[row_cuts]
            w, f = np.asarray(windows, np.float32), np.asarray(far, bool)
            shards = [(w[win_cuts[r]:win_cuts[r + 1]], f[win_cuts[r]:win_cuts[r + 1]], rows[row_cuts[r]:row_cuts[r + 1]])
                      for r in range(self.replicas)]
            self.reducer.broadcast_object(("update", None, shards))
            stats = self.learner.update(*shards[0])
        self._after()
        return stats

    def close(self) -> None:
        """Stop the followers (they exit after the message)."""
        try:
            self.reducer.broadcast_object(("stop",))
        except Exception as exc:  # a follower already gone: terminate the rest below
            log.warning("learner group %s: stop message failed: %s", self.kind, exc)
        for p in self.procs:
            p.join(timeout=30)
            if p.is_alive():
                p.terminate()
        self.reducer.close()


def _follower_main(kind: str, rank: int, world_size: int, address: str, cfg_dict: dict, backend: str, device: str,
                   timeout_s: float) -> None:
    """A follower replica: build the run's learner as the service does, then follow rank 0's
    messages: ('state', full state), ('update', progress, shards), ('stop',)."""
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s learner-group-{kind}-{rank} %(levelname)s %(message)s")
    from teamhoi.config import TrainConfig

    from services.common.learners import build_run_learners

    cfg = TrainConfig.from_dict(cfg_dict)
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    reducer = ProcessGroupReducer(rank, world_size, address, backend, device, timeout_s=timeout_s, name=kind)
    built = build_run_learners(cfg)
    learner = built.ppo if kind == "ppo" else built.disc
    del built  # the other learner (and its buffers) is rank 0's business
    learner.reducer = reducer
    while True:
        msg = reducer.broadcast_object(None)
        if msg[0] == "stop":
            break
        if msg[0] == "state":
            learner.load_state_dict(msg[1])
            continue
        _, progress, shards = msg
        if kind == "ppo":
            learner.set_progress(progress)
            learner.update(shards[rank])
        else:
            learner.update(*shards[rank])
    reducer.close()


def lead_groups(built: Any, cfg: Any, kinds: tuple[str, ...]) -> list[GroupLeader]:
    """For each of `kinds` ('ppo': learner.replicas, 'disc': amp.replicas) above 1, replace
    the built learner (services.common.learners.RunLearners) by a GroupLeader of that many
    local replicas; returns the leaders (close them when the service stops)."""
    leaders = []
    if "ppo" in kinds and cfg.learner.replicas > 1:
        built.ppo = GroupLeader(built.ppo, "ppo", cfg.learner.replicas, cfg)
        leaders.append(built.ppo)
    if "disc" in kinds and built.disc is not None and cfg.amp.replicas > 1:
        built.disc = GroupLeader(built.disc, "disc", cfg.amp.replicas, cfg)
        leaders.append(built.disc)
    return leaders
