"""FLOPs of a learner update and the machine's fp32 matmul peak (`teamhoi bench learner`).

How the learner's efficiency is measured:

- FLOPs: counted with the formulas of `torch.utils.flop_counter` during one untimed
  update (PPO + discriminator) that repeats a timed one: the learners are put back in the
  state that timed update started from (`learner_snapshot` / `restore_learners`), so the
  count has its minibatches, its replay fill (the discriminator's agent rows double once its
  replay holds windows) and its far-window counts. It counts every
  matmul-class operator the update executes, forward and backward (mm, addmm, bmm and the
  scaled-dot-product-attention kernels, including the double backward of the
  discriminator's gradient penalty); element-wise work (ReLU, LayerNorm, Adam) is not
  counted, it is the overhead the fraction of peak exposes. torch registers no formula for
  the CPU flash-attention kernel, so `flop_formulas` adds one (the same formulas as
  torch's other SDPA kernels). In "zero" padding mode the padded teammate tokens are part
  of the network's function (spec 7), so executed FLOPs are the useful FLOPs; in "mask"
  mode the count is what the implementation executes.
- Peak: `matmul_peak` times `torch.mm` on the network's own GEMM shapes (every Linear
  layer's forward, input-gradient and weight-gradient products at the minibatch's row
  counts), at the current torch thread count, and reports the best rate: what this
  machine's fp32 GEMM achieves on the learner's shapes.

    fraction of peak = (counted FLOPs / update seconds) / peak FLOP/s
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry, sdpa_backward_flop_count, sdpa_flop_count, shape_wrapper

from teamhoi.nn.tokenizers import GOAL_DIM, OBJECT_DIM, TEAMMATE_DIM


def _cpu_flash_attention_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:

    return sdpa_flop_count(query_shape, key_shape, value_shape)


def _cpu_flash_attention_backward_flops(
    grad_out_shape, query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs
) -> int:

    return sdpa_backward_flop_count(grad_out_shape, query_shape, key_shape, value_shape)


def flop_formulas() -> dict:
    """torch's FLOP formulas per operator (`torch.utils.flop_counter.flop_registry`) plus
    the CPU flash-attention kernels torch has none for."""

    aten = torch.ops.aten
    formulas = dict(flop_registry)
    for name, f in (
        ("_scaled_dot_product_flash_attention_for_cpu", _cpu_flash_attention_flops),
        ("_scaled_dot_product_flash_attention_for_cpu_backward", _cpu_flash_attention_backward_flops),
    ):
        if hasattr(aten, name):
            formulas[getattr(aten, name)] = shape_wrapper(f)
    return formulas


def counted_flops(fn: Callable[[], object]) -> int:
    """Matmul-class FLOPs (forward and backward) that `fn()` executes (module docstring).

    A dispatch mode applying `flop_formulas()` to every operator: `FlopCounterMode` itself
    also installs module hooks that `torch.autograd.grad` (the gradient penalty of spec 6)
    does not support."""

    formulas = flop_formulas()

    class Counter(TorchDispatchMode):
        total = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            out = func(*args, **kwargs)
            formula = formulas.get(func._overloadpacket)
            if formula is not None:
                Counter.total += int(formula(*args, **kwargs, out_val=out))
            return out

    with Counter():
        fn()
    return Counter.total


# ---------------------------------------------------------------------------------------
# Peak


@dataclass(frozen=True)
class GemmShape:
    """C (m, n) = A (m, k) @ B (k, n); 2 m n k FLOPs."""

    m: int
    k: int
    n: int

    @property
    def flops(self) -> int:
        return 2 * self.m * self.k * self.n


@dataclass
class PeakResult:
    flops_per_s: float  # best rate over the shapes
    best: GemmShape
    threads: int
    rates: dict[GemmShape, float]  # FLOP/s of every shape measured


def linear_gemms(rows: int, in_dim: int, out_dim: int) -> list[GemmShape]:
    """The three products of one Linear layer on `rows` rows: forward x W^T, input
    gradient g W, weight gradient g^T x."""
    return [GemmShape(rows, in_dim, out_dim), GemmShape(rows, out_dim, in_dim), GemmShape(out_dim, rows, in_dim)]


def learner_gemm_shapes(
    net_cfg, minibatch: int, disc_hidden: Iterable[int] = (1024, 512), amp_dim: int = 625
) -> list[GemmShape]:
    """Every distinct GEMM of a PPO minibatch of `minibatch` agent samples (actor-critic,
    spec 7) and of a discriminator step on 2 x minibatch agent windows (current + replay)
    and as many demo windows (spec 6; `disc_hidden` empty: no discriminator), forward and
    backward."""

    B, D = int(minibatch), int(net_cfg.token_dim)
    layers: list[tuple[int, int, int]] = []  # (rows, in, out)

    def mlp(rows: int, dims: list[int]) -> None:
        layers.extend((rows, a, b) for a, b in zip(dims[:-1], dims[1:]))

    hidden = list(net_cfg.tokenizer_hidden)
    for in_dim in (net_cfg.proprio_dim, OBJECT_DIM, GOAL_DIM):
        mlp(B, [in_dim, *hidden, D])
    if net_cfg.uses_teammates:
        mlp(B * max(1, net_cfg.max_teammates), [TEAMMATE_DIM, *hidden, D])
        layers.append((B * max(1, net_cfg.max_teammates), D, D))  # cross-attention keys / values
    layers.extend([(4 * B, D, D), (4 * B, D, net_cfg.ffn_dim), (4 * B, net_cfg.ffn_dim, D)])
    mlp(B, [D, *net_cfg.head_hidden, net_cfg.action_dim])
    if disc_hidden:  # agent (current + replay) and demo windows go through separate products
        mlp(2 * B, [amp_dim, *disc_hidden, 1])
    shapes: list[GemmShape] = []
    for rows, a, b in layers:
        for s in linear_gemms(rows, a, b):
            if s not in shapes:
                shapes.append(s)
    return shapes


def time_gemm(shape: GemmShape, device: str = "cpu", min_seconds: float = 0.05, dtype=torch.float32) -> float:
    """Best FLOP/s of `torch.mm` on this shape (one warm-up, then at least 2 timed runs
    and `min_seconds` in all)."""
    a = torch.randn(shape.m, shape.k, device=device, dtype=dtype)
    b = torch.randn(shape.k, shape.n, device=device, dtype=dtype)
    out = torch.empty(shape.m, shape.n, device=device, dtype=dtype)
    sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)
    torch.mm(a, b, out=out)
    sync()
    best, spent, runs = float("inf"), 0.0, 0
    while runs < 2 or spent < min_seconds:
        t0 = time.perf_counter()
        torch.mm(a, b, out=out)
        sync()
        dt = time.perf_counter() - t0
        best, spent, runs = min(best, dt), spent + dt, runs + 1
    return shape.flops / best


def matmul_peak(
    shapes: Iterable[GemmShape], device: str = "cpu", min_seconds: float = 0.05, dtype=torch.float32
) -> PeakResult:
    """The best measured FLOP/s over `shapes` at the current torch thread count."""
    rates = {s: time_gemm(s, device, min_seconds, dtype) for s in shapes}
    if not rates:
        raise ValueError("matmul_peak: no GEMM shapes")
    best = max(rates, key=rates.get)
    return PeakResult(rates[best], best, torch.get_num_threads(), rates)


def fraction_of_peak(flops: float, seconds: float, peak_flops_per_s: float) -> float:
    """Achieved FLOP/s (flops / seconds) as a fraction of the peak."""
    if seconds <= 0 or peak_flops_per_s <= 0:
        raise ValueError(f"fraction_of_peak: seconds ({seconds}) and peak ({peak_flops_per_s}) must be > 0")
    return float(flops) / float(seconds) / float(peak_flops_per_s)


@dataclass
class UpdateEfficiency:
    flops: int  # counted FLOPs of one PPO + discriminator update
    seconds: float  # timed seconds of that update
    peak: PeakResult

    @property
    def flops_per_s(self) -> float:
        return self.flops / self.seconds

    @property
    def fraction(self) -> float:
        return fraction_of_peak(self.flops, self.seconds, self.peak.flops_per_s)


def learner_snapshot(*learners) -> list[dict]:
    """Deep copies of the learners' whole state (`state_dict()`: networks, normalisers,
    optimisers, generators, versions and the discriminator's replay and demo buffers)."""
    return [copy.deepcopy(learner.state_dict()) for learner in learners]


def restore_learners(learners, snapshot: list[dict]) -> None:
    """Put the learners back in the state of `learner_snapshot(*learners)`: an update run
    next repeats the one that followed the snapshot (same draws, same shapes). The
    snapshot serves one restore (the optimisers may adopt its tensors)."""
    if len(snapshot) != len(learners):
        raise ValueError(f"restore_learners: {len(snapshot)} saved states for {len(learners)} learners")
    for learner, sd in zip(learners, snapshot):
        learner.load_state_dict(sd)


def update_flops(ppo, disc, chunks) -> int:
    """Counted FLOPs of one PPO update and (disc not None) one discriminator update of `chunks`."""
    flops = counted_flops(lambda: ppo.update(chunks))
    if disc is not None:
        flops += counted_flops(lambda: disc.update_from_chunks(chunks))
    return flops


def update_efficiency(
    ppo, disc, chunks, seconds: float, minibatch: int, peak_dtype=torch.float32, before: list[dict] | None = None
) -> UpdateEfficiency:
    """Counts the FLOPs of the timed update of `chunks` and measures the peak on the
    learner's GEMM shapes. `before`: `learner_snapshot(ppo, disc)` taken just before that
    timed update; the learners are restored to it and the update is repeated under the
    counter (without it the count is of one more update from the current state, whose
    discriminator work may differ: its replay fill). `seconds`: the timed update's
    duration; `minibatch`: the rows of one PPO minibatch (at most the batch's samples).
    The learners end one update further than the timed one (or than now, without `before`)."""
    if before is not None:
        restore_learners([ppo] if disc is None else [ppo, disc], before)
    flops = update_flops(ppo, disc, chunks)
    shapes = learner_gemm_shapes(ppo.net_cfg, minibatch, disc.cfg.hidden_sizes if disc is not None else ())
    peak = matmul_peak(shapes, str(ppo.device), dtype=peak_dtype)
    return UpdateEfficiency(flops, seconds, peak)
