"""A learner group over torch.distributed (issue 27): K replica processes of the PPO or AMP
learner that reduce their updates with all-reduce (gloo on CPU, NCCL on CUDA).

The learners see the group only as a `teamhoi.rl.reducer.Reducer`; this module is the one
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
