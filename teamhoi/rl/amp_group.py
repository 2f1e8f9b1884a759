"""The discriminator update of spec 6 as one replica of a learner group (issue 27).

`DiscriminatorLearner.update` calls `update_group` when its reducer has more than one
replica. Each replica holds a shard of the update's agent windows (the shards,
concatenated in rank order, are the update's windows) and identical demo and replay
buffers: the demo buffers because every replica draws them from the same seeded sampler,
the replay buffers because every replica stores the gathered windows of every update. So
every random draw (permutations, replay and demo samples) is the single learner's, on
every replica.

Each minibatch of the single learner is then split across the group: the current windows
by their owner, the replay and demo samples in equal contiguous slices by rank (each
replica draws the rows of the whole minibatch, the single learner's draws, and gathers
only those of its slice: `sample_share`). Every
mean of the loss becomes (this replica's sum) / (the minibatch's count), the parameter
penalties (logit_reg, weight_decay) are added on rank 0 only, and the gradients are summed
over the group: the step equals the single learner's (spec 6's loss, including the
gradient penalty, is a mean over demo rows).
"""

from __future__ import annotations

import math
import time
from typing import Any, TypeAlias

import numpy as np
import torch
import torch.nn.functional as F

from teamhoi.nn.discriminator import Discriminator, masked_input
from teamhoi.rl.ppo import clip_gradients, row_agent_indices
from teamhoi.nn.reducer import Reducer, gather_cat, sum_gradients

# The learner and its buffers (teamhoi.rl.amp.DiscriminatorLearner, WindowBuffer) are
# passed in; this module does not import teamhoi.rl.amp (which imports it).
DiscriminatorLearner: TypeAlias = Any
WindowBuffer: TypeAlias = Any

KEYS = ("loss", "logistic", "grad_penalty", "agent_accuracy", "demo_accuracy", "agent_logit", "demo_logit")


def rank_slice(x: torch.Tensor, reducer: Reducer) -> torch.Tensor:
    """This replica's contiguous share of a tensor every replica holds identically."""
    m, k, r = int(x.shape[0]), int(reducer.world_size), int(reducer.rank)
    return x[r * m // k: (r + 1) * m // k]


def sample_share(buf: "WindowBuffer", count: int, generator: torch.Generator, reducer: Reducer) -> torch.Tensor:
    """`rank_slice(buf.sample(count, generator), reducer)` without gathering the other
    replicas' rows: the generator advances exactly as for the whole sample (every replica
    keeps the single learner's random stream), the copy is this replica's 1/K of it."""
    return buf.take(rank_slice(buf.sample_indices(count, generator), reducer))


class _GroupSums:
    """Step statistics of one discriminator: per-replica partial sums over the group's
    counts, summed over the group once at the end of the update."""

    def __init__(self, device: torch.device):
        self.sums = torch.zeros(len(KEYS), dtype=torch.float64, device=device)
        self.steps = 0

    def add(self, part: torch.Tensor) -> None:
        self.sums += part.detach().to(torch.float64)
        self.steps += 1

    def means(self, reducer: Reducer) -> dict[str, float]:
        reducer.sum_(self.sums)
        vals = self.sums.tolist()
        out = {k: (v / self.steps if self.steps else float("nan")) for k, v in zip(KEYS, vals)}
        out["steps"] = self.steps
        return out


def group_step(learner: "DiscriminatorLearner", disc: Discriminator, opt: torch.optim.Optimizer, agent: torch.Tensor,
               demo: torch.Tensor, agent_total: int, demo_total: int, acc: _GroupSums) -> None:
    """One Adam step of spec 6's loss on this replica's rows of a minibatch of `agent_total`
    agent and `demo_total` demo rows (module docstring)."""
    cfg, reducer = learner.cfg, learner.reducer
    opt.zero_grad(set_to_none=True)
    agent_logits = disc(agent)
    demo_norm = disc.normalize(demo).detach().requires_grad_(True)
    demo_logits = disc.logits_from_normalized(demo_norm)
    logistic = 0.5 * (F.softplus(agent_logits).sum() / agent_total + F.softplus(-demo_logits).sum() / demo_total)
    (grad,) = torch.autograd.grad(demo_logits.sum(), demo_norm, create_graph=True)
    gp = grad.square().sum(dim=-1).sum() / demo_total
    total = logistic + cfg.gradient_penalty * gp
    if reducer.rank == 0:
        total = total + cfg.logit_reg * disc.logit.weight.square().sum() \
            + cfg.weight_decay * torch.stack([w.square().sum() for w in disc.weight_tensors()]).sum()
    total = cfg.loss_weight * total
    total.backward()
    sum_gradients(reducer, disc.parameters())
    clip_gradients(disc.parameters(), cfg.max_grad_norm)
    opt.step()
    with torch.no_grad():
        acc.add(torch.stack([
            total, logistic, gp,
            (agent_logits < 0).float().sum() / agent_total, (demo_logits > 0).float().sum() / demo_total,
            agent_logits.sum() / agent_total, demo_logits.sum() / demo_total,
        ]))


def _normalizer_update(learner: "DiscriminatorLearner", disc: Discriminator, agent_local: torch.Tensor,
                       agent_total: int, demo_buf: "WindowBuffer") -> None:
    """`DiscriminatorLearner._update_normalizer` over the group: every replica's agent rows
    and its rank slice of the single learner's draw of as many demo windows as agent
    windows in the group (together the single learner's rows; the float64 moments of
    `teamhoi.nn.reducer.moments` differ from its only by the order of the sums)."""
    if agent_total == 0:
        return
    demo = sample_share(demo_buf, agent_total, learner.generator, learner.reducer)
    disc.normalizer.update(torch.cat([agent_local, demo]), reducer=learner.reducer)


def _train_epochs(learner: "DiscriminatorLearner", disc, opt, cur: torch.Tensor, offset: int, total: int,
                  demo_buf: "WindowBuffer", masked: bool) -> dict[str, float]:
    """`DiscriminatorLearner._train_one` (schedule 'epochs') over the group; `cur` is this
    replica's rows offset..offset+len of the group's `total` current windows."""
    cfg, reducer, replay = learner.cfg, learner.reducer, learner.replay
    acc = _GroupSums(learner.device)
    if total > 0:
        num_mb = max(1, math.ceil(total / cfg.minibatch_size))
        for _ in range(cfg.epochs):
            perm = torch.randperm(total, generator=learner.generator)
            for gidx in torch.tensor_split(perm, num_mb):
                mine = (gidx[(gidx >= offset) & (gidx < offset + cur.shape[0])] - offset).to(learner.device)
                agent = cur[mine]
                count = int(gidx.numel())
                if len(replay) > 0:
                    ridx = replay.sample_indices(count, learner.generator)
                    share = rank_slice(ridx, reducer)
                    rep = replay.take(share)
                    if masked:
                        rep, n_rep = masked_input(rep), count
                    else:  # the far ones of the draw (every replica holds the flags of all of it)
                        rep, n_rep = rep[replay.take_flags(share)], int(replay.take_flags(ridx).sum())
                    agent = torch.cat([agent, rep])
                    count += n_rep
                demo = sample_share(demo_buf, count, learner.generator, reducer)
                group_step(learner, disc, opt, agent, demo, count, count, acc)
    return acc.means(reducer)


def _train_per_ppo_minibatch(learner: "DiscriminatorLearner", x: torch.Tensor, offset: int, far_all: torch.Tensor,
                             sizes: torch.Tensor) -> tuple[dict[str, float], dict[str, float]]:
    """`DiscriminatorLearner._train_per_ppo_minibatch` over the group: `sizes` are the
    group's row sizes, `far_all` the group's far flags, `x` this replica's windows. The
    replay draw is split by rank like the demo draws; with an empty replay each replica's
    current rows stand in for it (the single learner's)."""
    cfg, reducer, gen, replay = learner.cfg, learner.reducer, learner.generator, learner.replay
    N = int(sizes.sum())
    starts = torch.cumsum(sizes, 0) - sizes
    rows_per_step = min(int(sizes.shape[0]), max(1, int(cfg.ppo_rows_factor * cfg.minibatch_size)))
    acc = {"full": _GroupSums(learner.device), "masked": _GroupSums(learner.device)}
    local = (offset, offset + int(x.shape[0]))
    far_local = far_all[local[0]:local[1]].to(learner.device)
    for _ in range(learner.ppo_steps(int(sizes.shape[0]), N)):
        rows = torch.randperm(int(sizes.shape[0]), generator=gen)[:rows_per_step]
        gidx = row_agent_indices(starts[rows], sizes[rows])
        own = (gidx >= local[0]) & (gidx < local[1])
        lidx = (gidx[own] - offset).to(learner.device)
        cur, cur_is_far = x[lidx], far_local[lidx]
        n_cur = int(gidx.numel())
        n_far = int(far_all[gidx].sum())
        if len(replay):
            ridx = replay.sample_indices(n_cur, gen)
            share = rank_slice(ridx, reducer)
            rep, rep_is_far = replay.take(share), replay.take_flags(share)
            n_rep_far = int(replay.take_flags(ridx).sum())
        else:
            rep, rep_is_far, n_rep_far = cur, cur_is_far, n_far
        agent = masked_input(torch.cat([cur, rep]))
        demo = sample_share(learner.demo_buf_masked, cfg.minibatch_size, gen, reducer)
        learner.model.masked.normalizer.update(torch.cat([agent, demo]), reducer=reducer)
        group_step(learner, learner.model.masked, learner.opt_masked, agent, demo, 2 * n_cur, cfg.minibatch_size,
                   acc["masked"])
        if n_far > cfg.full_min_samples:
            cur_far, rep_far = cur[cur_is_far], rep[rep_is_far]
            demo_far = sample_share(learner.demo_buf_full, n_far, gen, reducer)
            enough_replay = n_rep_far > cfg.full_min_samples
            learner.model.full.normalizer.update(torch.cat([cur_far, rep_far, demo_far] if enough_replay
                                                           else [cur_far, demo_far]), reducer=reducer)
            if enough_replay:
                group_step(learner, learner.model.full, learner.opt_full, torch.cat([cur_far, rep_far]), demo_far,
                           n_far + n_rep_far, n_far, acc["full"])
    return acc["full"].means(reducer), acc["masked"].means(reducer)


def update_group(learner: "DiscriminatorLearner", x: torch.Tensor, far: torch.Tensor,
                 row_sizes: np.ndarray | None, t0: float) -> dict[str, Any]:
    """`DiscriminatorLearner.update` on this replica's shard (x (n, 625) raw, far (n,));
    returns the fields of its DiscriminatorStats."""
    cfg, reducer = learner.cfg, learner.reducer
    learner.model.train()
    learner._refill_demos(cfg.demo_refresh)
    sizes = torch.ones(x.shape[0], dtype=torch.int64) if row_sizes is None else torch.as_tensor(row_sizes, dtype=torch.int64)
    if int(sizes.sum()) != int(x.shape[0]):
        raise ValueError(f"DiscriminatorLearner.update: row_sizes sum to {int(sizes.sum())}, not {x.shape[0]} windows")
    all_sizes, _ = gather_cat(reducer, sizes)
    far_all_f, offset = gather_cat(reducer, far.to(torch.float32).cpu())
    far_all = far_all_f > 0.5
    N = int(far_all.shape[0])
    x_full = x[far]
    far_offset = int(far_all[:offset].sum())
    n_far = int(far_all.sum())
    if cfg.schedule == "per_ppo_minibatch":  # the normalisers are updated in every step
        res_full, res_masked = _train_per_ppo_minibatch(learner, x, offset, far_all, all_sizes)
    else:
        _normalizer_update(learner, learner.model.full, x_full, n_far, learner.demo_buf_full)
        _normalizer_update(learner, learner.model.masked, masked_input(x), N, learner.demo_buf_masked)
        res_full = _train_epochs(learner, learner.model.full, learner.opt_full, x_full, far_offset, n_far,
                                 learner.demo_buf_full, masked=False)
        res_masked = _train_epochs(learner, learner.model.masked, learner.opt_masked, masked_input(x), offset, N,
                                   learner.demo_buf_masked, masked=True)
    # Replicated replay buffer: every replica stores the group's windows, in rank order. Once
    # the replay is full it keeps each row with probability replay_keep_prob (~1 %): the keep
    # draw is replicated, so only the kept windows are gathered (issue 36), not the batch.
    keep = learner.replay.keep_mask(N, learner.generator, all_sizes)
    if keep is None:
        x_kept, far_kept = gather_cat(reducer, x)[0], far_all
    else:
        x_kept = gather_cat(reducer, x[keep[offset: offset + int(x.shape[0])].to(x.device)])[0]
        far_kept = far_all[keep]
    learner.replay.store(x_kept, learner.generator, flags=far_kept.to(x_kept.device), kept=True)
    learner.discriminator_version += 1
    if learner.device.type == "cuda":
        torch.cuda.synchronize(learner.device)
    dt = time.perf_counter() - t0
    return dict(
        discriminator_version=learner.discriminator_version,
        **{f"{k}_full": v for k, v in res_full.items()},
        **{f"{k}_masked": v for k, v in res_masked.items()},
        samples_full=n_far, samples_masked=N,
        replay_size_full=learner.replay.flagged(), replay_size_masked=len(learner.replay),
        update_seconds=dt, samples_per_s=N / dt,
    )
