"""Cross-replica reductions of a learner group (issue 27: a learner that scales out).

A learner group is K replica processes; each holds a shard of the update's samples and the
same weights, optimiser state and shuffling generator. The learners (`PPOLearner`,
`DiscriminatorLearner`) reach the other replicas only through a `Reducer`: one in-place sum
over the group. Everything a single learner computes over all samples (means over rows,
per-team-size advantage statistics, running-normaliser moments, gradients) is rebuilt here
from sums, so one update of K replicas equals the single-replica update on the same samples
up to float rounding.

Library code: no sockets. The torch.distributed implementation (gloo on CPU, NCCL on CUDA)
lives in `services.update.learner_group`; `LOCAL` (one replica) is the identity, and the
learners keep their single-process code path for it, bit for bit.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Protocol

import torch


class Reducer(Protocol):
    """What a learner needs of its group: its place in it and an element-wise sum."""

    rank: int
    world_size: int

    def sum_(self, tensor: torch.Tensor) -> torch.Tensor:
        """Replace `tensor` in place by its element-wise sum over the replicas; returns it.
        Every replica calls it in the same order with tensors of the same shape and dtype."""
        ...


class LocalReducer:
    """One replica: every sum is the tensor itself."""

    rank = 0
    world_size = 1

    def sum_(self, tensor: torch.Tensor) -> torch.Tensor:
        return tensor


LOCAL = LocalReducer()


def is_group(reducer: Reducer | None) -> bool:
    """True when updates must reduce across more than one replica."""
    return reducer is not None and int(reducer.world_size) > 1


def sum_scalars(reducer: Reducer, values: Iterable[float | int], device: torch.device | str = "cpu") -> list[float]:
    """Sum a few Python numbers over the group (float64, one reduction)."""
    t = torch.tensor([float(v) for v in values], dtype=torch.float64, device=device)
    return reducer.sum_(t).tolist()


def gather_cat(reducer: Reducer, local: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Concatenate every replica's `local` (any length along dim 0, same trailing shape and
    dtype) in rank order; returns (concatenation, offset of this replica's rows in it).

    Built from sums (counts first, then each replica writes its rows into zeros), so the
    reducer needs no all-gather of ragged tensors."""
    counts = torch.zeros(int(reducer.world_size), dtype=torch.float64, device=local.device)
    counts[int(reducer.rank)] = float(local.shape[0])
    counts = reducer.sum_(counts).to(torch.int64).tolist()
    offset = int(sum(counts[: int(reducer.rank)]))
    total = int(sum(counts))
    work_dtype = torch.float64 if not torch.is_floating_point(local) else local.dtype
    out = torch.zeros((total, *local.shape[1:]), dtype=work_dtype, device=local.device)
    out[offset : offset + local.shape[0]] = local.to(work_dtype)
    reducer.sum_(out)
    return out.to(local.dtype), offset


def moments(reducer: Reducer, flat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(count, mean, population variance) over the rows of every replica's `flat` (n, *shape),
    in float64: the count and sum first, then the squared deviations from the group mean
    (two passes, so the variance does not suffer the cancellation of sum(x^2) - n mean^2)."""
    flat = flat.to(torch.float64)
    shape = flat.shape[1:]
    head = torch.cat(
        [torch.tensor([float(flat.shape[0])], dtype=torch.float64, device=flat.device), flat.sum(dim=0).reshape(-1)]
    )
    reducer.sum_(head)
    count = head[0]
    if float(count) == 0.0:
        return (
            count,
            torch.zeros(shape, dtype=torch.float64, device=flat.device),
            torch.zeros(shape, dtype=torch.float64, device=flat.device),
        )
    mean = (head[1:] / count).reshape(shape)
    m2 = reducer.sum_((flat - mean).square().sum(dim=0))
    return count, mean, m2 / count


def group_moments(
    reducer: Reducer, x: torch.Tensor, labels: torch.Tensor, num_labels: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per label value l in 0..num_labels-1: (count, mean, sum of squared deviations) of the
    1-D `x[labels == l]` over every replica, each a float64 (num_labels,) tensor."""
    x64 = x.detach().to(torch.float64)
    lab = labels.to(torch.int64)
    head = torch.zeros(2, num_labels, dtype=torch.float64, device=x.device)
    head[0].index_add_(0, lab, torch.ones_like(x64))
    head[1].index_add_(0, lab, x64)
    reducer.sum_(head)
    count, total = head[0], head[1]
    mean = torch.where(count > 0, total / count.clamp_min(1.0), torch.zeros_like(total))
    ss = torch.zeros(num_labels, dtype=torch.float64, device=x.device)
    ss.index_add_(0, lab, (x64 - mean[lab]).square())
    reducer.sum_(ss)
    return count, mean, ss


def sum_gradients(reducer: Reducer, params: Iterable[torch.nn.Parameter]) -> None:
    """Sum the gradients of `params` over the group in one reduction. A parameter without a
    gradient on this replica (e.g. its shard of the minibatch was empty) contributes zeros;
    one without a gradient on every replica keeps grad None, as in a single learner (Adam
    then skips it there too).

    One bucket per step: every gradient flattened and one has-a-gradient flag per parameter,
    packed by one `torch.cat`; afterwards each gradient is a view of the summed bucket (no
    copy back). Per-parameter slice copies in and out cost more than gloo's all-reduce of
    the bucket itself at the paper's 254 PPO tensors (issue 27)."""
    params = [p for p in params if p.requires_grad]
    if not params:
        return
    dtype, device = params[0].dtype, params[0].device
    parts = [
        p.grad.reshape(-1) if p.grad is not None else torch.zeros(p.numel(), dtype=dtype, device=device) for p in params
    ]
    parts.append(torch.tensor([float(p.grad is not None) for p in params], dtype=dtype, device=device))
    flat = reducer.sum_(torch.cat(parts))
    total = flat.numel() - len(params)
    flags = flat[total:].tolist()  # one host read, not one per parameter
    for p, summed, flag in zip(params, flat[:total].split([p.numel() for p in params]), flags):
        if flag > 0:
            p.grad = summed.view_as(p)
