"""Masked AMP discriminator learner (spec 6).

Library code: no sockets, no Ray. The single-process trainer calls
`DiscriminatorLearner.update` directly; the discriminator service (`services/discriminator`)
wraps the same object. Samplers compute the style reward with a `DiscriminatorPair`
snapshot (`teamhoi.nn.discriminator`, re-exported here with the pure reward functions).
Its settings are `teamhoi.rl.amp_config.AMPConfig`, the run config's `amp` section (built for
a run by `AMPConfig.from_config`).

One update (`DiscriminatorLearner.update(agent_windows, far, row_sizes)`):
1. draw `demo_refresh` (512) new reference windows into each demo buffer (spec 6; the
   reference refreshes once per training iteration, its "epoch");
2. schedule "per_ppo_minibatch" (spec 6 / 8, the reference): one step per PPO minibatch
   of this iteration (ppo_epochs x ceil(rows / ppo_minibatch_size),
   `teamhoi.rl.ppo.ppo_gradient_steps`); each step takes the agents of `ppo_rows_factor` x
   minibatch_size random distinct environment rows (consecutive blocks of one permutation
   per sweep over the rows, `teamhoi.rl.ppo.RowBlocks`) plus as many replay windows (replay : current
   1 : 1; the current windows again while the replay is empty, as the reference does). D_masked
   trains on all of them, masked, against minibatch_size demo windows; D_full on the far ones
   of each, only when more than `full_min_samples` of the current AND of the replay windows
   are far, against as many demo windows as far current ones. Before its loss each
   discriminator's input normaliser folds in the step's agent, replay and demo windows;
   schedule "epochs": the normalisers fold in the current agent windows and as many demo
   windows once, then `epochs` passes; each minibatch of `minibatch_size` current agent
   windows is joined by as many replay draws (D_full: the far ones of them) and matched by as
   many demo windows as agent windows;
3. store the current agent windows, with their far flags, in the ONE agent replay (the
   reference's amp_replay_buffer): `amp.replay_size` environment rows of the run's mean team
   size, everything kept until it is full, then each row with probability `replay_keep_prob`;
4. discriminator_version += 1.

Loss of one discriminator on one minibatch (spec 6), agent -> 0 and demo -> 1:
    L = loss_weight * ( 0.5 (BCE(agent, 0) + BCE(demo, 1))
                        + gradient_penalty * mean_demo |d logit / d x_norm|^2
                        + logit_reg * |W_logit|^2 + weight_decay * sum |W|^2 )
x_norm is the normalised demo input; W are the Linear weights (not biases).

An update without any far agent window leaves D_full unchanged (and reports NaN for it).
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from teamhoi.nn.discriminator import (  # noqa: F401  (re-exported: the sampler-side API)
    AMP_INPUT_DIM,
    Discriminator,
    DiscriminatorPair,
    StyleReward,
    blend_style_rewards,
    build_discriminators,
    far_from_table,
    masked_input,
    style_blend,
    style_reward_from_logits,
)
from teamhoi.nn.reducer import LOCAL, Reducer, gather_cat, is_group, sum_gradients
from teamhoi.rl.amp_config import AMPConfig
from teamhoi.rl.batch import RolloutChunk
from teamhoi.rl.ppo import (
    RowBlocks,
    autocast_context,
    clip_gradients,
    ppo_gradient_steps,
    resolve_device,
    row_agent_indices,
)

log = logging.getLogger(__name__)

DemoSampler = Callable[[int, np.random.Generator], np.ndarray]  # (count, rng) -> (count, 625)


# The learner's window buffers, as named in its state_dict.
BUFFERS = ("replay", "demo_buf_full", "demo_buf_masked")


def replay_capacity(cfg: AMPConfig) -> int:
    """Windows the agent replay holds: `replay_size` environment rows (the reference's 200k
    rows of its team slots) of `replay_agents_per_row` agents each (the run's mean team size
    per row, `AMPConfig.from_config`)."""
    return max(1, int(round(cfg.replay_size * cfg.replay_agents_per_row)))


# Adam epsilon of both discriminators (rl_games: 1e-8, as the PPO learner's default).
DISC_ADAM_EPS = 1e-8


# ---------------------------------------------------------------------------------------
# Buffers


class WindowBuffer:
    """Circular buffer of (capacity, dim) float32 windows on one device, each with a flag
    (the agent replay: far from the table; demo buffers: unused).

    keep_prob < 1 gives the AMP replay rule (spec 6 / the reference's `_store_replay_amp_obs`):
    until `capacity` windows have been stored everything is kept; after that each offered
    environment ROW (all its agents' windows together; `row_sizes`, or one window per row)
    is kept with probability keep_prob, so the buffer keeps a long memory of old policies. A
    batch larger than the capacity is subsampled to `capacity` windows first.
    """

    def __init__(
        self, capacity: int, dim: int = AMP_INPUT_DIM, keep_prob: float = 1.0, device: torch.device | str = "cpu"
    ):
        self.capacity, self.dim, self.keep_prob = int(capacity), int(dim), float(keep_prob)
        self.device = torch.device(device)
        self.data: torch.Tensor | None = None  # allocated on first store
        self.flags: torch.Tensor | None = None  # (capacity,) bool, with data
        self.size = 0
        self.head = 0  # next write position
        self.total_stored = 0  # windows ever written

    def __len__(self) -> int:
        return self.size

    def keep_mask(
        self, count: int, generator: torch.Generator, row_sizes: torch.Tensor | np.ndarray | None = None
    ) -> torch.Tensor | None:
        """Which windows of an offer of `count` `store` keeps ((count,) bool on the CPU, drawn
        with store's generator calls), None: all. A learner-group replica draws it (every
        replica the same) and gathers only the kept windows (DiscriminatorLearner.update), then
        stores them with `kept=True`: the same buffer as storing the whole offer."""
        if not (self.keep_prob < 1.0 and self.total_stored >= self.capacity and count > 0):
            return None
        if row_sizes is None:
            return torch.rand(count, generator=generator) < self.keep_prob
        sizes = torch.as_tensor(row_sizes, dtype=torch.int64)
        keep_row = torch.rand(int(sizes.shape[0]), generator=generator) < self.keep_prob
        return torch.repeat_interleave(keep_row, sizes)

    def store(
        self,
        x: torch.Tensor,
        generator: torch.Generator,
        row_sizes: torch.Tensor | np.ndarray | None = None,
        flags: torch.Tensor | None = None,
        kept: bool = False,
    ) -> int:
        """Offer windows x (N, dim), rows of `row_sizes` agents (contiguous; None: one window
        per row) with per-window `flags` (N,) bool (None: False); returns how many were written.
        kept: x is what `keep_mask` kept of an offer (its draw already made)."""
        x = x.detach().to(self.device, torch.float32).reshape(-1, self.dim)
        f = (
            torch.zeros(x.shape[0], dtype=torch.bool, device=self.device)
            if flags is None
            else flags.detach().to(self.device, torch.bool).reshape(-1)
        )
        keep = None if kept else self.keep_mask(int(x.shape[0]), generator, row_sizes)
        if keep is not None:
            keep = keep.to(self.device)
            x, f = x[keep], f[keep]
        if x.shape[0] > self.capacity:
            pick = torch.randperm(x.shape[0], generator=generator)[: self.capacity].to(self.device)
            x, f = x[pick], f[pick]
        n = int(x.shape[0])
        if n == 0:
            return 0
        if self.data is None:
            self.data = torch.empty(self.capacity, self.dim, dtype=torch.float32, device=self.device)
            self.flags = torch.zeros(self.capacity, dtype=torch.bool, device=self.device)
        idx = (self.head + torch.arange(n, device=self.device)) % self.capacity
        self.data[idx] = x
        self.flags[idx] = f
        self.head = (self.head + n) % self.capacity
        self.size = min(self.capacity, self.size + n)
        self.total_stored += n
        return n

    def flagged(self) -> int:
        """Windows held whose flag is set (the replay: far from the table)."""
        return 0 if self.flags is None else int(self.flags[: self.size].sum())

    def sample(self, count: int, generator: torch.Generator) -> torch.Tensor:
        """`count` windows drawn uniformly with replacement."""
        return self.take(self.sample_indices(count, generator))

    def sample_indices(self, count: int, generator: torch.Generator) -> torch.Tensor:
        """The rows (count,) that `sample(count, generator)` returns, drawn with the same
        generator calls: a learner-group replica draws a whole minibatch's rows (every
        replica the same draws) and gathers only its share of them (`take`)."""
        if self.size == 0:
            raise RuntimeError("WindowBuffer.sample: the buffer is empty")
        return torch.randint(self.size, (count,), generator=generator)

    def take(self, idx: torch.Tensor) -> torch.Tensor:
        """The windows at rows `idx` (from `sample_indices`)."""
        return self.data[idx.to(self.device)]

    def take_flags(self, idx: torch.Tensor) -> torch.Tensor:
        """The flags of the windows at rows `idx`."""
        return self.flags[idx.to(self.device)]

    def state_dict(self) -> dict[str, Any]:
        data = None if self.data is None else self.data[: self.size].cpu().clone()
        flags = None if self.flags is None else self.flags[: self.size].cpu().clone()
        return {
            "data": data,
            "flags": flags,
            "size": self.size,
            "head": self.head,
            "total_stored": self.total_stored,
            "capacity": self.capacity,
        }

    def adopt(self, sd: dict[str, Any]) -> None:
        """Take another buffer's windows (`state_dict()` of any capacity): the newest
        min(capacity, its size) of them, oldest first (`--init-from` with
        `train.init_from_buffers`: stages may size them differently)."""
        self.data, self.flags, self.size, self.head, self.total_stored = None, None, 0, 0, 0
        if sd["data"] is None or int(sd["size"]) == 0:
            return
        data = sd["data"]
        flags = sd.get("flags")
        flags = torch.zeros(data.shape[0], dtype=torch.bool) if flags is None else flags
        if int(sd["size"]) == int(sd["capacity"]):  # full: oldest at head
            h = int(sd["head"])
            data, flags = torch.cat([data[h:], data[:h]]), torch.cat([flags[h:], flags[:h]])
        data = data[-self.capacity :].to(self.device, torch.float32)
        flags = flags[-self.capacity :].to(self.device, torch.bool)
        self.data = torch.empty(self.capacity, self.dim, dtype=torch.float32, device=self.device)
        self.flags = torch.zeros(self.capacity, dtype=torch.bool, device=self.device)
        n = int(data.shape[0])
        self.data[:n] = data
        self.flags[:n] = flags
        self.size, self.head, self.total_stored = n, n % self.capacity, n

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        if int(sd["capacity"]) != self.capacity:
            raise ValueError(f"WindowBuffer.load_state_dict: capacity {sd['capacity']} != configured {self.capacity}")
        self.size, self.head, self.total_stored = int(sd["size"]), int(sd["head"]), int(sd["total_stored"])
        self.data, self.flags = None, None
        if sd["data"] is not None:
            self.data = torch.empty(self.capacity, self.dim, dtype=torch.float32, device=self.device)
            self.data[: self.size] = sd["data"].to(self.device)
            self.flags = torch.zeros(self.capacity, dtype=torch.bool, device=self.device)
            if sd.get("flags") is not None:
                self.flags[: self.size] = sd["flags"].to(self.device)


# ---------------------------------------------------------------------------------------
# Loss


@dataclass
class DiscLossTerms:
    total: torch.Tensor  # loss_weight * (logistic + penalties)
    logistic: torch.Tensor
    grad_penalty: torch.Tensor
    logit_reg: torch.Tensor
    weight_decay: torch.Tensor
    agent_logits: torch.Tensor
    demo_logits: torch.Tensor


def discriminator_loss(
    disc: Discriminator,
    agent: torch.Tensor,
    demo: torch.Tensor,
    cfg: AMPConfig,
    agent_total: int | None = None,
    demo_total: int | None = None,
    penalties: bool = True,
) -> DiscLossTerms:
    """The spec-6 loss of one discriminator (module docstring) on raw agent / demo inputs
    (already masked for D_masked).

    A learner-group replica holds a share of the minibatch's rows: `agent_total` /
    `demo_total` are the minibatch's row counts, every mean becomes (this replica's sum) /
    (that count), so the replicas' losses add up to the minibatch's, and the parameter
    penalties are added on one replica only (`penalties`). None: the rows are the whole
    minibatch (plain means)."""

    def mean_over(x: torch.Tensor, total: int | None) -> torch.Tensor:
        return x.mean() if total is None else x.sum() / total

    agent_logits = disc(agent)
    demo_norm = disc.normalize(demo).detach().requires_grad_(True)
    demo_logits = disc.logits_from_normalized(demo_norm)
    # BCE with logits: target 0 -> softplus(l); target 1 -> softplus(-l).
    logistic = 0.5 * (
        mean_over(F.softplus(agent_logits), agent_total) + mean_over(F.softplus(-demo_logits), demo_total)
    )
    (grad,) = torch.autograd.grad(demo_logits.sum(), demo_norm, create_graph=True)
    gp = mean_over(grad.square().sum(dim=-1), demo_total)
    logit_reg = disc.logit.weight.square().sum()
    wd = torch.stack([w.square().sum() for w in disc.weight_tensors()]).sum()
    inner = logistic + cfg.gradient_penalty * gp
    if penalties:
        inner = inner + cfg.logit_reg * logit_reg + cfg.weight_decay * wd
    total = cfg.loss_weight * inner
    return DiscLossTerms(total, logistic, gp, logit_reg, wd, agent_logits.detach(), demo_logits.detach())


# ---------------------------------------------------------------------------------------
# Stats


@dataclass
class DiscriminatorStats:
    """One update. `_full` / `_masked` suffixes name the discriminator; NaN = not trained."""

    discriminator_version: int
    loss_full: float
    loss_masked: float
    logistic_full: float
    logistic_masked: float
    grad_penalty_full: float
    grad_penalty_masked: float
    agent_accuracy_full: float  # fraction of agent windows with logit < 0
    agent_accuracy_masked: float
    demo_accuracy_full: float  # fraction of demo windows with logit > 0
    demo_accuracy_masked: float
    agent_logit_full: float  # mean logits
    agent_logit_masked: float
    demo_logit_full: float
    demo_logit_masked: float
    samples_full: int  # current agent windows D_full trained on (the far ones)
    samples_masked: int
    replay_size_full: int
    replay_size_masked: int
    steps_full: int
    steps_masked: int
    update_seconds: float
    samples_per_s: float  # current agent windows / update_seconds

    def to_flat_dict(self, prefix: str = "disc/") -> dict[str, float]:
        return {f"{prefix}{f.name}": float(getattr(self, f.name)) for f in fields(self)}


# ---------------------------------------------------------------------------------------
# Learner


class DiscriminatorLearner:
    """Trains D_full and D_masked (spec 6); owns their optimisers, buffers and version.

    learner = DiscriminatorLearner(AMPConfig(...), demo_full=ds_far.sample_windows,
                                   demo_masked=ds_near.sample_windows)
    stats = learner.update(agent_windows (N, 625), far (N,) bool)   # or update_from_chunks
    blob = learner.inference_state_dict()     # DiscriminatorPair weights for samplers
    learner.state_dict() / load_state_dict()  # networks, optimisers, buffers, RNGs, version

    demo_full / demo_masked: (count, rng) -> (count, 625) raw (un-masked) reference windows
    of the far-table and near-table sets; the learner masks D_masked's itself. Both demo
    buffers are filled to `demo_buffer_size` at construction.
    """

    def __init__(
        self, cfg: AMPConfig, demo_full: DemoSampler, demo_masked: DemoSampler, reducer: Reducer | None = None
    ):
        """`reducer`: one replica of a learner group (`teamhoi.nn.reducer`, `update`):
        `update` takes this replica's shard of the windows; every replica must be built with
        the same config and demo samplers (identical demo buffers)."""
        self.cfg = cfg
        self.reducer = reducer
        self.device = resolve_device(cfg.device)
        self.model = DiscriminatorPair(
            cfg.hidden_sizes, cfg.style_reward_scale, logit_init_scale=cfg.logit_init_scale
        ).to(self.device)
        # foreach: multi-tensor Adam kernels (as in PPOLearner), the same arithmetic bit for bit.
        self.opt_full = torch.optim.Adam(
            self.model.full.parameters(), lr=cfg.learning_rate, eps=DISC_ADAM_EPS, foreach=True
        )
        self.opt_masked = torch.optim.Adam(
            self.model.masked.parameters(), lr=cfg.learning_rate, eps=DISC_ADAM_EPS, foreach=True
        )
        self.demo_full, self.demo_masked = demo_full, demo_masked
        self.generator = torch.Generator(device="cpu")
        self.generator.manual_seed(int(cfg.seed))
        self.rng = np.random.default_rng(int(cfg.seed))  # demo sampling
        # ONE agent replay for both discriminators, as the reference's (its amp_replay_buffer):
        # replay_size environment rows of the run's mean team size, kept row by row; each
        # window flagged far / near, D_full draws the far ones of the step's replay sample.
        self.replay = WindowBuffer(replay_capacity(cfg), AMP_INPUT_DIM, cfg.replay_keep_prob, self.device)
        self.demo_buf_full = WindowBuffer(cfg.demo_buffer_size, AMP_INPUT_DIM, 1.0, self.device)
        self.demo_buf_masked = WindowBuffer(cfg.demo_buffer_size, AMP_INPUT_DIM, 1.0, self.device)
        self._refill_demos(cfg.demo_buffer_size)
        self.discriminator_version = 0

    # -- demos ---------------------------------------------------------------------------
    def _draw(self, sampler: DemoSampler, count: int, masked: bool) -> torch.Tensor:
        w = np.asarray(sampler(count, self.rng), dtype=np.float32)
        if w.shape != (count, AMP_INPUT_DIM):
            raise ValueError(f"demo sampler returned shape {w.shape}, expected ({count}, {AMP_INPUT_DIM})")
        x = torch.from_numpy(w).to(self.device)
        return masked_input(x) if masked else x

    def _refill_demos(self, count: int) -> None:
        if count <= 0:
            return
        self.demo_buf_full.store(self._draw(self.demo_full, count, masked=False), self.generator)
        self.demo_buf_masked.store(self._draw(self.demo_masked, count, masked=True), self.generator)

    # -- update --------------------------------------------------------------------------
    def update_from_chunks(self, chunks: Sequence[RolloutChunk]) -> DiscriminatorStats:
        """All AMP windows of the chunks (spec 6: every agent step is a sample; `windows_of_chunks`)."""
        return self.update(*windows_of_chunks(chunks))

    @property
    def group(self) -> bool:
        """True when this learner is one replica of a learner group of more than one."""
        return is_group(self.reducer)

    def update(
        self,
        agent_windows: torch.Tensor | np.ndarray,
        far: torch.Tensor | np.ndarray,
        row_sizes: np.ndarray | None = None,
    ) -> DiscriminatorStats:
        """agent_windows (N, 625) raw; far (N,) bool = all 5 frames beyond FAR_DISTANCE (spec 6: 1 m);
        row_sizes (R,): agents of each environment row, rows contiguous in agent_windows
        (`row_sizes_of`); None = one window per row.

        A single learner is a learner group of one. In a group (`reducer`, issue 27) each
        replica holds a shard of the update's windows (the shards, concatenated in rank
        order, are the update's windows) and identical demo and replay buffers: the demo
        buffers because every replica draws them from the same seeded sampler, the replay
        because every replica stores the gathered windows of every update. So every random
        draw (permutations, replay and demo samples) is the single learner's, on every
        replica; each minibatch is split across the group, the current windows by their
        owner, the replay and demo samples in equal contiguous slices by rank (`_share`),
        and the gradients are summed over the group (`_step`): the step equals the single
        learner's (spec 6's loss, gradient penalty included, is a mean over rows). For a
        group of one every slice is the whole and every reduction the identity."""
        t0 = time.perf_counter()
        cfg, R = self.cfg, self._reducer
        x = torch.as_tensor(agent_windows, dtype=torch.float32).to(self.device).reshape(-1, AMP_INPUT_DIM)
        far = torch.as_tensor(far, dtype=torch.bool).to(self.device).reshape(-1)
        if far.shape[0] != x.shape[0]:
            raise ValueError(f"DiscriminatorLearner.update: {x.shape[0]} windows but {far.shape[0]} far flags")
        sizes = (
            torch.ones(x.shape[0], dtype=torch.int64)
            if row_sizes is None
            else torch.as_tensor(row_sizes, dtype=torch.int64)
        )
        if int(sizes.sum()) != int(x.shape[0]):
            raise ValueError(
                f"DiscriminatorLearner.update: row_sizes sum to {int(sizes.sum())}, not {x.shape[0]} windows"
            )
        self.model.train()
        self._refill_demos(cfg.demo_refresh)
        if self.group:
            all_sizes, _ = gather_cat(R, sizes)
            far_all_f, offset = gather_cat(R, far.to(torch.float32).cpu())
            far_all = far_all_f > 0.5
        else:
            all_sizes, far_all, offset = sizes, far.cpu(), 0
        N = int(far_all.shape[0])
        x_full = x[far]
        far_offset = int(far_all[:offset].sum())
        n_far = int(far_all.sum())
        if cfg.schedule == "per_ppo_minibatch":  # the normalisers are updated in every step
            res_full, res_masked = self._train_per_ppo_minibatch(x, offset, far_all, all_sizes)
        else:
            x_masked = masked_input(x)
            self._update_normalizer(self.model.full, x_full, n_far, self.demo_buf_full)
            self._update_normalizer(self.model.masked, x_masked, N, self.demo_buf_masked)
            res_full = self._train_epochs(
                self.model.full, self.opt_full, x_full, far_offset, n_far, self.demo_buf_full, masked=False
            )
            res_masked = self._train_epochs(
                self.model.masked, self.opt_masked, x_masked, offset, N, self.demo_buf_masked, masked=True
            )
        # raw windows (masked when drawn for D_masked), far flags for D_full, kept row by row;
        # a group's replay is replicated: every replica stores the group's windows, in rank order.
        # Once the replay is full it keeps each row with probability replay_keep_prob (~1 %): the
        # keep draw is replicated, so only the kept windows are gathered (issue 36), not the batch.
        if self.group:
            keep = self.replay.keep_mask(N, self.generator, all_sizes)
            if keep is None:
                x_kept, far_kept = gather_cat(R, x)[0], far_all
            else:
                x_kept = gather_cat(R, x[keep[offset : offset + int(x.shape[0])].to(x.device)])[0]
                far_kept = far_all[keep]
            self.replay.store(x_kept, self.generator, flags=far_kept.to(x_kept.device), kept=True)
        else:
            self.replay.store(x, self.generator, row_sizes=row_sizes, flags=far)
        self.discriminator_version += 1
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        dt = time.perf_counter() - t0
        return DiscriminatorStats(
            discriminator_version=self.discriminator_version,
            **{f"{k}_full": v for k, v in res_full.items()},
            **{f"{k}_masked": v for k, v in res_masked.items()},
            samples_full=n_far,
            samples_masked=N,
            replay_size_full=self.replay.flagged(),
            replay_size_masked=len(self.replay),
            update_seconds=dt,
            samples_per_s=N / dt,
        )

    @property
    def _reducer(self) -> Reducer:
        return self.reducer if self.reducer is not None else LOCAL

    def _slice(self, x: torch.Tensor) -> torch.Tensor:
        """This replica's contiguous share of a tensor every replica holds identically (all
        of it for a group of one)."""
        if not self.group:
            return x
        m, k, r = int(x.shape[0]), int(self.reducer.world_size), int(self.reducer.rank)
        return x[r * m // k : (r + 1) * m // k]

    def _share(self, buf: WindowBuffer, count: int) -> torch.Tensor:
        """This replica's slice of `buf.sample(count, generator)` without gathering the other
        replicas' rows: the generator advances exactly as for the whole sample (every replica
        keeps the single learner's random stream), the copy is this replica's 1/K of it."""
        return buf.take(self._slice(buf.sample_indices(count, self.generator)))

    def _update_normalizer(
        self, disc: Discriminator, agent: torch.Tensor, agent_total: int, demo_buf: WindowBuffer
    ) -> None:
        """Fold this replica's agent rows (`agent_total` over the group) and its share of as
        many demo windows into `disc`'s input normaliser (moments over the group)."""
        if agent_total == 0:
            return
        demo = self._share(demo_buf, agent_total)
        disc.normalizer.update(torch.cat([agent, demo]), reducer=self._reducer)

    def ppo_steps(self, num_rows: int, num_samples: int) -> int:
        """Gradient steps of the PPO update of a batch of this size (PPOLearner.update_batch)."""
        cfg = self.cfg
        return ppo_gradient_steps(cfg.ppo_epochs, num_rows, num_samples, cfg.ppo_minibatch_size, cfg.ppo_minibatch_unit)

    def _train_per_ppo_minibatch(
        self, x: torch.Tensor, offset: int, far_all: torch.Tensor, sizes: torch.Tensor
    ) -> tuple[dict[str, float], dict[str, float]]:
        """The reference's schedule (module docstring, step 3): one step of each
        discriminator per PPO minibatch, D_full only where enough of the step is far.

        Each step draws `ppo_rows_factor` x minibatch_size random distinct environment rows
        of the iteration (the next block of a permutation drawn once per sweep over the rows,
        `RowBlocks`; their agents' windows: the current samples) and as many replay windows
        (the reference: the same number of replay rows; with an empty replay, the current
        windows themselves, as the reference uses its current batch then). D_masked: all of
        them, masked, against minibatch_size demo windows. D_full: the far ones of each, when
        more than `full_min_samples` of the current AND of the replay windows are far,
        against as many demo windows as far current ones. Each discriminator's input
        normaliser folds in the step's agent, replay and demo windows before its loss (the
        reference's RunningMeanStd updates on every call in training mode).

        `sizes` are the group's row sizes, `far_all` the group's far flags, `x` this
        replica's windows (rows offset.. of the group's)."""
        cfg, gen, replay = self.cfg, self.generator, self.replay
        N = int(sizes.sum())
        starts = torch.cumsum(sizes, 0) - sizes
        rows_per_step = min(int(sizes.shape[0]), max(1, int(cfg.ppo_rows_factor * cfg.minibatch_size)))
        acc = {"full": _StepSums(self.device, self.group), "masked": _StepSums(self.device, self.group)}
        local = (offset, offset + int(x.shape[0]))
        far_local = far_all[local[0] : local[1]].to(self.device)
        # The steps' rows: consecutive blocks of one permutation per sweep over the rows, not
        # a full permutation per step (issue 36).
        blocks = RowBlocks(int(sizes.shape[0]), rows_per_step, gen)
        for _ in range(self.ppo_steps(int(sizes.shape[0]), N)):
            rows = blocks.next()
            gidx = row_agent_indices(starts[rows], sizes[rows])
            if self.group:
                gidx_own = gidx[(gidx >= local[0]) & (gidx < local[1])] - offset
            else:
                gidx_own = gidx
            lidx = gidx_own.to(self.device)
            cur, cur_is_far = x[lidx], far_local[lidx]
            n_cur = int(gidx.numel())
            n_far = int(far_all[gidx].sum())
            if len(replay):
                ridx = replay.sample_indices(n_cur, gen)
                share = self._slice(ridx)
                rep, rep_is_far = replay.take(share), replay.take_flags(share)
                n_rep_far = int(replay.take_flags(ridx).sum())
            else:
                rep, rep_is_far, n_rep_far = cur, cur_is_far, n_far
            agent = masked_input(torch.cat([cur, rep]))
            demo = self._share(self.demo_buf_masked, cfg.minibatch_size)
            self.model.masked.normalizer.update(torch.cat([agent, demo]), reducer=self._reducer)
            self._step(self.model.masked, self.opt_masked, agent, demo, 2 * n_cur, cfg.minibatch_size, acc["masked"])
            if n_far > cfg.full_min_samples:
                cur_far, rep_far = cur[cur_is_far], rep[rep_is_far]
                demo_far = self._share(self.demo_buf_full, n_far)
                enough_replay = n_rep_far > cfg.full_min_samples
                self.model.full.normalizer.update(
                    torch.cat([cur_far, rep_far, demo_far] if enough_replay else [cur_far, demo_far]),
                    reducer=self._reducer,
                )
                if enough_replay:
                    self._step(
                        self.model.full,
                        self.opt_full,
                        torch.cat([cur_far, rep_far]),
                        demo_far,
                        n_far + n_rep_far,
                        n_far,
                        acc["full"],
                    )
        return acc["full"].means(self._reducer), acc["masked"].means(self._reducer)

    def _step(
        self, disc, opt, agent: torch.Tensor, demo: torch.Tensor, agent_total: int, demo_total: int, acc: _StepSums
    ) -> None:
        """One Adam step of spec 6's loss on this replica's rows of a minibatch of
        `agent_total` agent and `demo_total` demo rows: the loss of a group's replica is its
        share of the minibatch's (`discriminator_loss`), the gradients are summed over the
        group, then clipped and applied as by a single learner."""
        group = self.group
        with autocast_context(self.device, self.cfg.autocast):
            terms = discriminator_loss(
                disc,
                agent,
                demo,
                self.cfg,
                agent_total if group else None,
                demo_total if group else None,
                penalties=not group or self.reducer.rank == 0,
            )
        opt.zero_grad(set_to_none=True)
        terms.total.backward()
        if group:
            sum_gradients(self.reducer, disc.parameters())
        clip_gradients(disc.parameters(), self.cfg.max_grad_norm)
        opt.step()
        acc.add(terms, agent_total, demo_total)

    def _train_epochs(
        self, disc, opt, cur: torch.Tensor, offset: int, total: int, demo_buf: WindowBuffer, masked: bool
    ) -> dict[str, float]:
        """Schedule 'epochs': `epochs` passes over the current windows (`cur`: this
        replica's rows offset.. of the group's `total`); each minibatch is joined by as many
        replay draws (D_full: the far ones among them) and matched by as many demo windows."""
        cfg, replay = self.cfg, self.replay
        acc = _StepSums(self.device, self.group)
        if total > 0:
            num_mb = max(1, math.ceil(total / cfg.minibatch_size))
            for _ in range(cfg.epochs):
                perm = torch.randperm(total, generator=self.generator)
                for gidx in torch.tensor_split(perm, num_mb):
                    mine = gidx[(gidx >= offset) & (gidx < offset + cur.shape[0])] - offset if self.group else gidx
                    agent = cur[mine.to(self.device)]
                    count = int(gidx.numel())
                    if len(replay) > 0:
                        ridx = replay.sample_indices(count, self.generator)
                        share = self._slice(ridx)
                        rep = replay.take(share)
                        if masked:
                            rep, n_rep = masked_input(rep), count
                        else:  # the far ones of the draw (every replica holds the flags of all of it)
                            rep, n_rep = rep[replay.take_flags(share)], int(replay.take_flags(ridx).sum())
                        agent = torch.cat([agent, rep])
                        count += n_rep
                    self._step(disc, opt, agent, self._share(demo_buf, count), count, count, acc)
        return acc.means(self._reducer)

    # -- weights -------------------------------------------------------------------------
    def inference_state_dict(self) -> dict[str, torch.Tensor]:
        """DiscriminatorPair weights + normalisers (CPU): samplers load it with
        `DiscriminatorPair.load_state_dict` (or `build_discriminators(cfg)` then load)."""
        return self.model.inference_state_dict()

    def state_dict(self, include_buffers: bool = True) -> dict[str, Any]:
        """For a bit-exact resume include the buffers (up to ~4 x 500 MB at paper sizes).
        The state owns its tensors (the weights and Adam moments copied, the buffers' windows
        copied by `WindowBuffer.state_dict`): later updates do not change it, so a background
        writer (`teamhoi.train.checkpoint.CheckpointWriter`) can save it while training goes on."""
        sd: dict[str, Any] = {
            "model": copy.deepcopy(self.model.state_dict()),
            "opt_full": copy.deepcopy(self.opt_full.state_dict()),
            "opt_masked": copy.deepcopy(self.opt_masked.state_dict()),
            "generator": self.generator.get_state(),
            "rng": self.rng.bit_generator.state,
            "discriminator_version": self.discriminator_version,
        }
        if include_buffers:
            for name in BUFFERS:
                sd[name] = getattr(self, name).state_dict()
        else:
            sd["buffers"] = False  # loading it keeps the current buffers, as asked
        return sd

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        self.model.load_state_dict(sd["model"])
        self.opt_full.load_state_dict(sd["opt_full"])
        self.opt_masked.load_state_dict(sd["opt_masked"])
        self.generator.set_state(sd["generator"])
        self.rng.bit_generator.state = sd["rng"]
        self.discriminator_version = int(sd["discriminator_version"])
        for name in BUFFERS:
            if name in sd:
                getattr(self, name).load_state_dict(sd[name])
            elif sd.get("buffers", True):
                log.warning(
                    "DiscriminatorLearner.load_state_dict: no %s in the checkpoint; keeping the current buffer", name
                )


class _StepSums:
    """Running sums of one discriminator's step statistics, on the device (no host sync
    per step). A single learner sums the steps' means in float32; a group's replica sums
    its partial sums over the minibatch's counts in float64, summed over the group once at
    the end (`means`)."""

    KEYS = ("loss", "logistic", "grad_penalty", "agent_accuracy", "demo_accuracy", "agent_logit", "demo_logit")

    def __init__(self, device: torch.device, group: bool = False):
        self.group = group
        self.sums = torch.zeros(len(self.KEYS), dtype=torch.float64 if group else torch.float32, device=device)
        self.steps = 0

    def add(self, terms: DiscLossTerms, agent_total: int, demo_total: int) -> None:
        a, d = terms.agent_logits, terms.demo_logits
        if self.group:
            part = torch.stack(
                [
                    terms.total.detach(),
                    terms.logistic.detach(),
                    terms.grad_penalty.detach(),
                    (a < 0).float().sum() / agent_total,
                    (d > 0).float().sum() / demo_total,
                    a.sum() / agent_total,
                    d.sum() / demo_total,
                ]
            )
        else:
            part = torch.stack(
                [
                    terms.total.detach(),
                    terms.logistic.detach(),
                    terms.grad_penalty.detach(),
                    (a < 0).float().mean(),
                    (d > 0).float().mean(),
                    a.mean(),
                    d.mean(),
                ]
            )
        self.sums += part.to(self.sums.dtype)
        self.steps += 1

    def means(self, reducer: Reducer) -> dict[str, float]:
        if self.group:
            reducer.sum_(self.sums)
        out = {k: (v / self.steps if self.steps else float("nan")) for k, v in zip(self.KEYS, self.sums.tolist())}
        out["steps"] = self.steps
        return out


def windows_of_chunks(chunks: Sequence[Any]) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """(agent windows (N, 625), far flags (N,), row sizes (R,)): the arguments of
    `DiscriminatorLearner.update` for the AMP windows of `chunks`: rollout chunks, or the
    discriminator service's `AmpWindows` (the same two fields)."""
    ws, ds = [], []
    for c in chunks:
        if c.amp_windows is None or c.np_dist_windows is None:
            raise ValueError(
                f"chunk (team_size={getattr(c, 'team_size', '?')}, table={getattr(c, 'table', '?')}) "
                "has no AMP windows (mover body?)"
            )
        ws.append(np.asarray(c.amp_windows, np.float32).reshape(-1, AMP_INPUT_DIM))
        ds.append(np.asarray(c.np_dist_windows, np.float32).reshape(ws[-1].shape[0], -1))
    windows = torch.from_numpy(np.concatenate(ws))
    far = far_from_table(torch.from_numpy(np.concatenate(ds)))
    return windows, far, row_sizes_of([np.shape(c.amp_windows) for c in chunks])


def row_sizes_of(shapes: Sequence[tuple[int, ...]]) -> np.ndarray:
    """(R,) agents per environment row of windows of shapes (..., n, 625) flattened in order."""
    return np.concatenate([np.full(int(np.prod(sh[:-2])), sh[-2], dtype=np.int64) for sh in shapes])
