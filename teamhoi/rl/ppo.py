"""PPO learner of TeamHOI (spec 8): GAE per chunk, per-team-size advantage normalisation,
clipped surrogate, normalised value loss, action-bounds loss, Adam with grad-norm clipping.

Library code: no sockets, no Ray. The single-process trainer calls `PPOLearner.update`
directly; the learner service (`services/learner`) wraps the same object.

Order of one update (`PPOLearner.update(chunks)`):
1. per chunk: GAE on the combined reward with the chunk's de-normalised values (spec 8;
   with `ppo.values_from` 'learner' this learner's critic evaluates them first,
   `with_critic_values`: the samplers ran the actor alone);
2. flatten every (t, env, agent) into one agent sample (spec 8: each agent is a sample);
3. normalise advantages per team size (or globally / not, `advantage_norm`);
4. fold this update's de-normalised sampled values (`ppo.value_norm_update`
   'values_and_returns', the default; 'returns': skipped) and then its returns into the value
   normaliser (one running mean / variance over every team size), then normalise the returns
   with it (clamped to +-`ppo.value_norm_clip`, default 5; the critic's targets);
5. `epochs` passes of shuffled minibatches of the loss below;
6. the observation normaliser (`ppo.obs_norm_update`): 'per_minibatch' (the reference) folds
   each minibatch's raw observations in just before its loss, so the first minibatch's
   ratio already sees the new statistics; 'per_update' folds the whole batch in once AFTER
   the epochs, so the first minibatch's probability ratio is exactly 1 (the samplers used the
   same normaliser) and the clipped objective sees only the parameter change;
7. policy_version += 1.

Loss per minibatch (spec 8):
    L = L_clip + critic_coef * mean((V_n - R_n)^2) + bounds_loss_coef * L_bounds
with L_clip = mean(max(-A r, -A clip(r, 1 - eps, 1 + eps))), r = exp(logp - logp_old),
L_bounds = mean_b sum_a (relu(mu - 1)^2 + relu(-1 - mu)^2); no entropy bonus (the std is
fixed, spec 7).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np
import torch

from teamhoi.nn.actor_critic import ActorCritic, NetworkConfig, PolicyInput, concat_inputs, flatten_agent_obs
from teamhoi.nn.reducer import LOCAL, Reducer, gather_cat, group_moments, is_group, moments, sum_gradients
from teamhoi.rl.advantages import ADV_EPS, compute_gae, group_mean_std, normalize_advantages
from teamhoi.rl.batch import RolloutChunk
from teamhoi.rl.ppo_config import ADVANTAGE_NORMS, AUTOCASTS, DEVICES, MINIBATCH_UNITS, PPOConfig
from teamhoi.rl.schedule import Schedule

log = logging.getLogger(__name__)


def _update_stats(
    version: int,
    m: dict[str, float],
    ev: float,
    before: dict,
    after: dict,
    ret_stats: dict,
    samples: int,
    stale_fraction: float,
    steps: int,
    seconds: float,
    epochs: int,
) -> PPOStats:
    """PPOStats of one update (the one-learner and the learner-group paths alike): `m` the
    per-minibatch means of the losses, KL, clip fraction and gradient norm; `before`,
    `after`, `ret_stats` per team size (mean, std, count)."""
    return PPOStats(
        policy_version=version,
        policy_loss=m["policy"],
        value_loss=m["value"],
        bounds_loss=m["bounds"],
        total_loss=m["total"],
        approx_kl=m["kl"],
        clip_fraction=m["clipfrac"],
        explained_variance=ev,
        grad_norm=m["grad"],
        advantage_mean_before={n: s[0] for n, s in before.items()},
        advantage_std_before={n: s[1] for n, s in before.items()},
        advantage_mean_after={n: s[0] for n, s in after.items()},
        advantage_std_after={n: s[1] for n, s in after.items()},
        return_mean={n: s[0] for n, s in ret_stats.items()},
        samples_per_team_size={n: s[2] for n, s in before.items()},
        samples=samples,
        stale_fraction=stale_fraction,
        minibatches=steps,
        update_seconds=seconds,
        samples_per_s=samples / seconds,
        sample_passes_per_s=samples * epochs / seconds,
    )


def autocast_context(device: torch.device, autocast: str):
    """The autocast context of a learner's forward pass and loss on `device` (`ppo.autocast`,
    `AUTOCASTS`: weights, Adam state and gradients stay fp32)."""
    if autocast not in AUTOCASTS:
        raise ValueError(f"autocast must be one of {list(AUTOCASTS)}, got {autocast!r}")
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=autocast == "bf16")


def resolve_device(device: str) -> torch.device:
    """'cpu', 'cuda', 'cuda:N' or 'auto' (cuda when available, else cpu; logged)."""
    if device == "auto":
        chosen = "cuda" if torch.cuda.is_available() else "cpu"
        log.info("device 'auto' resolved to %s", chosen)
        return torch.device(chosen)
    if device == "cpu" or device.startswith("cuda"):
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError(f"device={device!r} requested but CUDA is not available; use 'cpu' or 'auto'")
        return torch.device(device)
    raise ValueError(f"device must be one of {list(DEVICES)} (or 'cuda:N'), got {device!r}")


def learning_rate_schedule(cfg: PPOConfig) -> Schedule:
    """The learning rate over the run (`Schedule`): constant (spec 8), or linear down to
    learning_rate * learning_rate_final at the end of the run."""
    return Schedule(float(cfg.learning_rate), cfg.learning_rate_schedule, float(cfg.learning_rate_final))


def scheduled_learning_rate(cfg: PPOConfig, progress: float) -> float:
    """Learning rate at `progress` in [0, 1] of the run (clamped), see `learning_rate_schedule`."""
    return learning_rate_schedule(cfg).at(progress)


# ---------------------------------------------------------------------------------------
# Loss terms (pure functions, one per term of spec 8)


MAX_LOG_RATIO = 50.0
# Truncation of the behaviour-correction weight pi_prox / pi_behaviour of stale samples
# (V-trace-style truncation bounds the variance; 2 leaves lag-1 weights, ~0.7-1.4, intact).
STALE_WEIGHT_MAX = 2.0


def clipped_surrogate_loss(
    log_probs: torch.Tensor,
    old_log_probs: torch.Tensor,
    advantages: torch.Tensor,
    clip: float,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """mean(max(-A r, -A clip(r, 1-eps, 1+eps))), r = exp(logp - logp_old).

    `weights` (optional, detached): per-sample behaviour-correction weights of the decoupled
    objective for stale samples (see `PPOLearner.update_batch`); then old_log_probs are the
    proximal policy's and the loss is mean(w * max(...)). None = spec 8's loss.

    Numerical guard: log r is clamped to +-50 before exp. With the small fixed std
    (exp(-2.9) = 0.055) a stale sample can reach log r > 88, where exp overflows float32 and
    a negative advantage would make the loss inf and the gradients NaN. Ratios beyond e^50
    are far outside any trust region; the guard changes nothing below that."""
    ratio = torch.exp((log_probs - old_log_probs).clamp(-MAX_LOG_RATIO, MAX_LOG_RATIO))
    per_sample = torch.maximum(-advantages * ratio, -advantages * ratio.clamp(1.0 - clip, 1.0 + clip))
    if weights is not None:
        per_sample = weights * per_sample
    return per_sample.mean()


def value_loss(values_normalized: torch.Tensor, returns_normalized: torch.Tensor) -> torch.Tensor:
    """mean((V - R)^2) in normalised value units (no value clipping)."""
    return (values_normalized - returns_normalized).square().mean()


def action_bounds_loss(mean: torch.Tensor, soft_limit: float = 1.0) -> torch.Tensor:
    """mean over samples of sum over action dims of relu(mu - l)^2 + relu(-l - mu)^2."""
    high = torch.clamp_min(mean - soft_limit, 0.0).square()
    low = torch.clamp_max(mean + soft_limit, 0.0).square()
    return (high + low).sum(-1).mean()


def approx_kl(log_probs: torch.Tensor, old_log_probs: torch.Tensor) -> torch.Tensor:
    """k3 estimator of KL(old || new): mean((r - 1) - log r); >= 0, unbiased."""
    log_ratio = log_probs - old_log_probs
    return (torch.exp(log_ratio) - 1.0 - log_ratio).mean()


def clip_fraction(log_probs: torch.Tensor, old_log_probs: torch.Tensor, clip: float) -> torch.Tensor:
    return ((torch.exp(log_probs - old_log_probs) - 1.0).abs() > clip).float().mean()


def explained_variance(values: torch.Tensor, returns: torch.Tensor) -> float:
    """1 - Var(R - V) / Var(R); nan when the returns are constant."""
    var_r = returns.var()
    if float(var_r) == 0.0:
        return float("nan")
    return float(1.0 - (returns - values).var() / var_r)


def clip_gradients(params, max_norm: float) -> torch.Tensor:
    """Clip the global gradient norm to max_norm (0: no clipping); returns the pre-clip norm."""
    params = [p for p in params if p.grad is not None]
    if max_norm > 0:
        return torch.nn.utils.clip_grad_norm_(params, max_norm)
    return torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(p.grad) for p in params]))


@dataclass
class PPOLosses:
    total: torch.Tensor
    policy: torch.Tensor
    value: torch.Tensor
    bounds: torch.Tensor


def ppo_loss(
    log_probs: torch.Tensor,
    old_log_probs: torch.Tensor,
    advantages: torch.Tensor,
    values_normalized: torch.Tensor,
    returns_normalized: torch.Tensor,
    mean: torch.Tensor,
    cfg: PPOConfig,
    weights: torch.Tensor | None = None,
    clip: float | None = None,
) -> PPOLosses:
    """The full minibatch loss of spec 8 (see the module docstring); `weights`: behaviour
    correction of stale samples (decoupled objective), None for on-policy batches; `clip`:
    the clip epsilon, None for `cfg.clip`."""
    eps = cfg.clip if clip is None else float(clip)
    pol = clipped_surrogate_loss(log_probs, old_log_probs, advantages, eps, weights)
    val = value_loss(values_normalized, returns_normalized)
    bnd = action_bounds_loss(mean, cfg.bounds_soft_limit)
    total = pol + cfg.critic_coef * val + cfg.bounds_loss_coef * bnd
    return PPOLosses(total, pol, val, bnd)


# ---------------------------------------------------------------------------------------
# Stats


@dataclass
class PPOStats:
    """What one update did. Per-team-size dicts are keyed by team size n."""

    policy_version: int  # version AFTER this update
    policy_loss: float
    value_loss: float
    bounds_loss: float
    total_loss: float
    approx_kl: float
    clip_fraction: float
    explained_variance: float
    grad_norm: float  # mean pre-clip global grad norm over minibatches
    advantage_mean_before: dict[int, float]
    advantage_std_before: dict[int, float]
    advantage_mean_after: dict[int, float]
    advantage_std_after: dict[int, float]
    return_mean: dict[int, float]
    samples_per_team_size: dict[int, int]
    samples: int  # agent samples in the update
    stale_fraction: float  # share of samples collected by an older policy version (lag >= 1)
    minibatches: int  # optimiser steps taken
    update_seconds: float
    samples_per_s: float  # agent samples consumed per second (samples / update_seconds)
    sample_passes_per_s: float  # samples * epochs / update_seconds

    def to_flat_dict(self, prefix: str = "ppo/") -> dict[str, float]:
        """Scalar view for loggers / metrics: per-team-size entries as '<name>/n<k>'."""
        out: dict[str, float] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, dict):
                for n, x in v.items():
                    out[f"{prefix}{f.name}/n{n}"] = float(x)
            else:
                out[f"{prefix}{f.name}"] = float(v)
        return out


# ---------------------------------------------------------------------------------------
# Batch preparation


@dataclass
class PPOBatch:
    """Every agent sample of one update, flattened, on the learner device."""

    obs: PolicyInput
    actions: torch.Tensor  # (N, A)
    old_log_probs: torch.Tensor  # (N,)
    old_values: torch.Tensor  # (N,) de-normalised
    advantages: torch.Tensor  # (N,) raw GAE advantages
    returns: torch.Tensor  # (N,) de-normalised
    team_sizes: torch.Tensor  # (N,) int64
    policy_versions: torch.Tensor | None = None  # (N,) int64: version that sampled each action
    # Environment rows (one environment at one step): samples row_starts[r] .. + row_sizes[r]
    # are row r's agents (build_batch keeps them contiguous). None: every sample its own row.
    row_starts: torch.Tensor | None = None  # (R,) int64
    row_sizes: torch.Tensor | None = None  # (R,) int64

    @property
    def size(self) -> int:
        return int(self.actions.shape[0])

    @property
    def num_rows(self) -> int:
        return self.size if self.row_sizes is None else int(self.row_sizes.shape[0])


def sum_rows_before(reducer: Reducer, count: int) -> int:
    """Samples held by the replicas of lower rank: this replica's offset in the group's batch."""
    counts = torch.zeros(int(reducer.world_size), dtype=torch.float64)
    counts[int(reducer.rank)] = float(count)
    return int(reducer.sum_(counts)[: int(reducer.rank)].sum())


def _group_stats(
    reducer: Reducer, x: torch.Tensor, team_sizes: torch.Tensor, labels: int
) -> dict[int, tuple[float, float, int]]:
    """`group_mean_std` over every replica's samples (unbiased std, 0 for one sample)."""
    count, mean, ss = group_moments(reducer, x, team_sizes, labels)
    out = {}
    for n in torch.nonzero(count > 0).squeeze(1).tolist():
        c = float(count[n])
        out[int(n)] = (float(mean[n]), math.sqrt(float(ss[n]) / (c - 1)) if c > 1 else 0.0, int(c))
    return out


def _normalize_advantages_group(
    reducer: Reducer, adv: torch.Tensor, team_sizes: torch.Tensor, labels: int, mode: str
) -> torch.Tensor:
    """`normalize_advantages` with the mean / std (ddof 1) of every replica's samples: per
    team size (spec 8), over all samples ('global'), or none."""
    if mode == "none":
        return adv
    if mode not in ADVANTAGE_NORMS:
        raise ValueError(f"advantage_norm must be one of {list(ADVANTAGE_NORMS)}, got {mode!r}")
    lab = team_sizes if mode == "team_size" else torch.zeros_like(team_sizes)
    count, mean, ss = group_moments(reducer, adv, lab, labels)
    std = torch.where(count > 1, torch.sqrt(ss / (count - 1).clamp_min(1.0)), torch.zeros_like(ss))
    return ((adv.to(torch.float64) - mean[lab]) / (std[lab] + ADV_EPS)).to(adv.dtype)


def _team_stats(
    reducer: Reducer, x: torch.Tensor, team_sizes: torch.Tensor, labels: int
) -> dict[int, tuple[float, float, int]]:
    """Per team size (mean, std, count) of the update's samples: `group_mean_std` for one
    learner, `_group_stats` over every replica of a group."""
    return _group_stats(reducer, x, team_sizes, labels) if is_group(reducer) else group_mean_std(x, team_sizes)


def _normalized_advantages(
    reducer: Reducer, adv: torch.Tensor, team_sizes: torch.Tensor, labels: int, mode: str
) -> torch.Tensor:
    """`normalize_advantages` for one learner, `_normalize_advantages_group` for a group."""
    if is_group(reducer):
        return _normalize_advantages_group(reducer, adv, team_sizes, labels, mode)
    return normalize_advantages(adv, team_sizes, mode)


def _explained_variance(reducer: Reducer, values: torch.Tensor, returns: torch.Tensor) -> float:
    """`explained_variance` of the update's samples, over every replica of a group."""
    if not is_group(reducer):
        return explained_variance(values, returns)
    _, _, var = moments(reducer, torch.stack([returns, returns - values], dim=1))
    return float("nan") if float(var[0]) == 0.0 else float(1.0 - var[1] / var[0])


def minibatches_per_epoch(num_rows: int, num_samples: int, minibatch_size: int, unit: str) -> int:
    """Minibatches of one PPO epoch over a batch of `num_rows` environment rows holding
    `num_samples` agent samples (spec 8): ceil(units / minibatch_size), at least 1, where the
    units are rows ('env_rows', the reference: 32768 rows / 16384 = 2) or agent samples. The
    learner (`PPOLearner.update_batch`, one replica or a group), the discriminator's
    per-PPO-minibatch schedule and the dry run of `teamhoi.rl.iteration_schedule` all count
    with this function."""
    if unit not in MINIBATCH_UNITS:
        raise ValueError(f"minibatch unit must be one of {list(MINIBATCH_UNITS)}, got {unit!r}")
    units = num_rows if unit == "env_rows" else num_samples
    return max(1, math.ceil(units / minibatch_size))


def ppo_gradient_steps(epochs: int, num_rows: int, num_samples: int, minibatch_size: int, unit: str) -> int:
    """Gradient steps of one PPO update: epochs x `minibatches_per_epoch`."""
    return int(epochs) * minibatches_per_epoch(num_rows, num_samples, minibatch_size, unit)


def row_minibatches(
    row_starts: torch.Tensor, row_sizes: torch.Tensor, num_mb: int, generator: torch.Generator
) -> list[torch.Tensor]:
    """Shuffle the environment rows and split them into `num_mb` minibatches; each is
    returned as the indices of its rows' agent samples (spec 8: the reference's minibatch
    counts rows of its padded agent slots; a row's agents stay together)."""
    perm = torch.randperm(int(row_sizes.shape[0]), generator=generator)
    return [row_agent_indices(row_starts[rows], row_sizes[rows]) for rows in torch.tensor_split(perm, num_mb)]


class RowBlocks:
    """Blocks of `block` distinct rows out of `rows`, for a sampler that takes a few rows per
    step (the discriminator's per-PPO-minibatch schedule, spec 6): one permutation per sweep,
    sliced into consecutive blocks, a new sweep drawn when fewer than `block` rows are left.
    A block's rows are distinct (as a slice of a fresh permutation per step was) and one
    sweep's blocks are disjoint; the cost is O(rows) per sweep, O(block) per step amortised,
    not O(rows) per step (issue 36). Everything is drawn from `generator`, so a run is the same
    under its seed and a resume (the generator's state is checkpointed) is bit-exact."""

    def __init__(self, rows: int, block: int, generator: torch.Generator):
        if not 1 <= int(block) <= int(rows):
            raise ValueError(f"RowBlocks: block {block} is out of range; allowed range [1, rows={rows}]")
        self.rows, self.block, self.generator = int(rows), int(block), generator
        self._perm = torch.empty(0, dtype=torch.int64)
        self._pos = 0

    def next(self) -> torch.Tensor:
        """The next block (block,) of row indices."""
        if self._pos + self.block > int(self._perm.numel()):
            self._perm = torch.randperm(self.rows, generator=self.generator)
            self._pos = 0
        out = self._perm[self._pos : self._pos + self.block]
        self._pos += self.block
        return out


def row_agent_indices(starts: torch.Tensor, sizes: torch.Tensor) -> torch.Tensor:
    """Indices of the agent samples of the given rows (row r: starts[r] .. starts[r] + sizes[r] - 1)."""
    first = torch.repeat_interleave(starts, sizes)
    return first + torch.arange(int(sizes.sum())) - torch.repeat_interleave(torch.cumsum(sizes, 0) - sizes, sizes)


def _check_chunk(c: RolloutChunk, action_dim: int) -> None:
    T, E, n = c.actions.shape[:3]
    if n != c.team_size:
        raise ValueError(f"RolloutChunk.team_size={c.team_size} but actions have n={n} (shape {c.actions.shape})")
    if c.actions.shape[3] != action_dim:
        raise ValueError(f"RolloutChunk.actions width {c.actions.shape[3]} != NetworkConfig.action_dim {action_dim}")
    expect = {
        "log_probs": (T, E, n),
        "values": (T, E, n),
        "rewards": (T, E, n),
        "dones": (T, E),
        "bootstrap_values": (E, n),
    }
    for name, shape in expect.items():
        got = tuple(np.shape(getattr(c, name)))
        if got != shape:
            raise ValueError(f"RolloutChunk.{name} has shape {got}, expected {shape}")
    if c.obs_teammates.shape[:4] != (T, E, n, n - 1):
        raise ValueError(
            f"RolloutChunk.obs_teammates has shape {c.obs_teammates.shape}, expected ({T}, {E}, {n}, {n - 1}, 9)"
        )


def build_batch(chunks: Sequence[RolloutChunk], cfg: PPOConfig, action_dim: int, device: torch.device) -> PPOBatch:
    """GAE per chunk (spec 8) and flattening of all chunks into agent samples."""
    if not chunks:
        raise ValueError("PPOLearner.update: no chunks")
    parts: list[dict[str, Any]] = []
    inputs: list[PolicyInput] = []
    row_sizes: list[np.ndarray] = []
    for c in chunks:
        _check_chunk(c, action_dim)
        adv, ret = compute_gae(c.rewards, c.values, c.dones, c.bootstrap_values, cfg.gamma, cfg.gae_lambda)
        A = c.actions.shape[-1]
        inputs.append(flatten_agent_obs(c.obs_proprio, c.obs_object, c.obs_goal, c.obs_teammates, device=device))
        parts.append(
            dict(
                actions=np.asarray(c.actions, np.float32).reshape(-1, A),
                old_log_probs=np.asarray(c.log_probs, np.float32).reshape(-1),
                old_values=np.asarray(c.values, np.float32).reshape(-1),
                advantages=adv.reshape(-1),
                returns=ret.reshape(-1),
                team_sizes=np.full(adv.size, c.team_size, dtype=np.int64),
                policy_versions=np.full(adv.size, c.policy_version, dtype=np.int64),
            )
        )
        row_sizes.append(np.full(adv.size // c.team_size, c.team_size, dtype=np.int64))

    def cat(name):
        return torch.as_tensor(np.concatenate([p[name] for p in parts]), device=device)

    sizes = np.concatenate(row_sizes)

    return PPOBatch(
        obs=concat_inputs(inputs),
        actions=cat("actions"),
        old_log_probs=cat("old_log_probs"),
        old_values=cat("old_values"),
        advantages=cat("advantages"),
        returns=cat("returns"),
        team_sizes=cat("team_sizes"),
        policy_versions=cat("policy_versions"),
        row_starts=torch.as_tensor(np.cumsum(sizes) - sizes),
        row_sizes=torch.as_tensor(sizes),
    )


# ---------------------------------------------------------------------------------------
# Learner


class PPOLearner:
    """Owns the actor-critic, its Adam optimiser and the update counter (policy_version).

    learner = PPOLearner(NetworkConfig(...), PPOConfig(...))
    stats = learner.update(chunks)            # list[RolloutChunk] of any team sizes
    blob = learner.inference_state_dict()     # for samplers: ActorCritic.load_inference_state_dict
    ckpt = learner.state_dict(); learner.load_state_dict(ckpt)   # bit-exact resume
    """

    def __init__(
        self,
        net_cfg: NetworkConfig,
        cfg: PPOConfig | None = None,
        model: ActorCritic | None = None,
        reducer: Reducer | None = None,
    ):
        """`reducer`: this learner is one replica of a learner group (`teamhoi.nn.reducer`);
        `update` then takes this replica's shard of the chunks and every replica applies
        the update of all shards together (`update_batch`). None: one learner, a group of one."""
        self.net_cfg = net_cfg
        self.reducer = reducer
        self.cfg = cfg or PPOConfig()
        self.device = resolve_device(self.cfg.device)
        self.model = (model or ActorCritic(net_cfg)).to(self.device)
        if self.model.value_normalizer is None:
            log.info("NetworkConfig.value_norm is False: the critic learns raw returns")
        # foreach: one multi-tensor kernel per Adam operation instead of one per parameter
        # (torch's default on CUDA, not on CPU); the same arithmetic, bit for bit.
        self.optimizer = torch.optim.Adam(
            self.model.parameters(), lr=self.cfg.learning_rate, eps=self.cfg.adam_eps, foreach=True
        )
        # CPU generator: the same shuffles on any device, and its state is checkpointed.
        self.generator = torch.Generator(device="cpu")
        self.generator.manual_seed(int(self.cfg.seed))
        self.policy_version = 0
        self.progress = 0.0  # of the run, as last given to set_progress
        self.lr_schedule = learning_rate_schedule(self.cfg)  # the learning rate over the run
        self.clip = float(self.cfg.clip)  # the clip epsilon of the updates (spec 8: constant)
        # Polyak average of the iterates, kept by the trainer callback that computes it
        # (teamhoi.train.callbacks.PolicyAveraging); None when the run keeps none.
        self.average: dict[str, torch.Tensor] | None = None

    # -- schedule ------------------------------------------------------------------------
    def set_progress(self, progress: float) -> float:
        """Set the optimiser's learning rate for `progress` in [0, 1] of the run (see
        `learning_rate_schedule`); returns it. A no-op for the constant schedule."""
        lr = self.lr_schedule.at(progress)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.progress = float(progress)
        return lr

    # -- update --------------------------------------------------------------------------
    def update(self, chunks: Sequence[RolloutChunk]) -> PPOStats:
        t0 = time.perf_counter()
        if self.cfg.values_from == "learner":
            chunks = [self.with_critic_values(c) for c in chunks]
        batch = build_batch(chunks, self.cfg, self.net_cfg.action_dim, self.device)
        return self.update_batch(batch, t0)

    @torch.no_grad()
    def with_critic_values(self, chunk: RolloutChunk) -> RolloutChunk:
        """ppo.values_from='learner': `chunk` with its values V(s_t) (de-normalised, spec 8)
        from this learner's critic, before the update touches the weights or the normalisers,
        i.e. the critic of the version that sampled it; the sampler ran the actor alone. In
        blocks of `minibatch_size` agents (memory); a chunk of another version is refused."""
        if chunk.policy_version != self.policy_version:
            raise ValueError(
                f"ppo.values_from='learner': a chunk of policy version {chunk.policy_version} reached the learner "
                f"at version {self.policy_version}; its values need the critic that sampled it (max_policy_lag 0)"
            )
        inp = flatten_agent_obs(
            chunk.obs_proprio, chunk.obs_object, chunk.obs_goal, chunk.obs_teammates, device=self.device
        )
        rows = torch.arange(inp.batch_size, device=self.device)
        values = torch.cat([self.model.value(inp.index(idx)) for idx in torch.split(rows, self.cfg.minibatch_size)])
        return replace(chunk, values=values.cpu().numpy().reshape(chunk.log_probs.shape))

    def update_batch(self, batch: PPOBatch, t0: float | None = None) -> PPOStats:
        """One update on `batch`. A single learner is a learner group of one: with a group
        (`reducer`, issue 27) `batch` is this replica's shard and the shards, concatenated in
        rank order, are the update's batch; alone, it is the whole batch.

        Every replica draws the same permutation of ALL samples (same generator state) and
        splits it into the same minibatches as one learner would; each evaluates the rows
        of a minibatch it holds and scales its loss by (its rows / the minibatch's rows), so
        the gradient sum over replicas is the gradient of the minibatch mean (spec 8's
        losses are means over rows). Advantage statistics per team size, the explained
        variance and both normalisers' moments are reduced over the group (spec 8). For a
        group of one every reduction is the identity and the statistics are the single
        learner's own (`_team_stats`, `_normalized_advantages`), bit for bit."""
        t0 = time.perf_counter() if t0 is None else t0
        R = self.reducer if self.reducer is not None else LOCAL
        group = is_group(R)
        cfg, model = self.cfg, self.model
        model.train()
        labels = int(self.net_cfg.max_team_size) + 1
        if group and batch.size and int(batch.team_sizes.max()) >= labels:
            raise ValueError(
                f"PPOLearner: team size {int(batch.team_sizes.max())} > NetworkConfig.max_team_size "
                f"{self.net_cfg.max_team_size}"
            )
        row_sizes = batch.row_sizes if batch.row_sizes is not None else torch.ones(batch.size, dtype=torch.int64)
        all_row_sizes = gather_cat(R, row_sizes.to(torch.int64))[0] if group else row_sizes.to(torch.int64)
        N = int(all_row_sizes.sum())
        offset = int(sum_rows_before(R, batch.size)) if group else 0

        before = _team_stats(R, batch.advantages, batch.team_sizes, labels)
        adv = _normalized_advantages(R, batch.advantages, batch.team_sizes, labels, cfg.advantage_norm)
        after = _team_stats(R, adv, batch.team_sizes, labels)
        ret_stats = _team_stats(R, batch.returns, batch.team_sizes, labels)
        ev = _explained_variance(R, batch.old_values, batch.returns)

        if model.value_normalizer is not None:
            if cfg.value_norm_update == "values_and_returns":
                model.value_normalizer.update(batch.old_values, reducer=R)
            model.value_normalizer.update(batch.returns, reducer=R)
        returns_n = model.normalize_value(batch.returns)
        obs = model.prepare(batch.obs)  # pad once for "zero" mode
        prox_log_probs, weights, stale_local = self._proximal(batch, obs)

        by_rows = cfg.minibatch_unit == "env_rows" and batch.row_sizes is not None
        num_mb = minibatches_per_epoch(int(all_row_sizes.shape[0]), N, cfg.step_minibatch(), cfg.minibatch_unit)
        per_minibatch_norm = cfg.obs_norm_update == "per_minibatch"
        all_row_starts = torch.cumsum(all_row_sizes, 0) - all_row_sizes
        clip = self.clip
        keys = ("policy", "value", "bounds", "total", "kl", "clipfrac")
        # Accumulated on the device (no host synchronisation per minibatch); a group sums
        # partial sums over its replicas, in float64, once at the end.
        sums = torch.zeros(len(keys) + 1, dtype=torch.float64 if group else torch.float32, device=self.device)
        grad_sum = torch.zeros((), device=self.device)
        steps = 0
        for _ in range(cfg.epochs):
            if by_rows:
                splits = row_minibatches(all_row_starts, all_row_sizes, num_mb, self.generator)
            else:
                splits = torch.tensor_split(torch.randperm(N, generator=self.generator), num_mb)
            for global_idx in splits:
                mine = global_idx[(global_idx >= offset) & (global_idx < offset + batch.size)] if group else global_idx
                idx = (mine - offset).to(self.device)
                share = idx.numel() / max(1, global_idx.numel())  # this replica's rows / the minibatch's
                if per_minibatch_norm:  # every replica takes part, with its rows of the minibatch
                    mb = obs.index(idx)
                    model.obs_normalizer.update(
                        mb.proprio, mb.object, mb.goal, mb.teammates, mb.teammate_mask, reducer=R
                    )
                self.optimizer.zero_grad(set_to_none=True)
                if idx.numel():
                    with autocast_context(self.device, cfg.autocast):
                        logp, v, mean = model.evaluate(obs.index(idx), batch.actions[idx])
                        old = prox_log_probs[idx]
                        losses = ppo_loss(
                            logp,
                            old,
                            adv[idx],
                            v,
                            returns_n[idx],
                            mean,
                            cfg,
                            None if weights is None else weights[idx],
                            clip,
                        )
                    (losses.total * share).backward()
                    with torch.no_grad():
                        part = torch.stack(
                            [
                                losses.policy,
                                losses.value,
                                losses.bounds,
                                losses.total,
                                approx_kl(logp, old),
                                clip_fraction(logp, old, clip),
                            ]
                        ).detach()
                        sums[: len(keys)] += part.to(sums.dtype) * share
                if group:
                    sum_gradients(R, model.parameters())
                grad = clip_gradients(model.parameters(), cfg.max_grad_norm)
                self.optimizer.step()
                grad_sum += grad.detach().to(self.device)
                steps += 1

        sums[len(keys)] = stale_local * batch.size
        R.sum_(sums)
        if not per_minibatch_norm:
            inp = batch.obs
            model.obs_normalizer.update(inp.proprio, inp.object, inp.goal, inp.teammates, inp.teammate_mask, reducer=R)
        self.policy_version += 1
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        dt = time.perf_counter() - t0
        m = {k: float(sums[i]) / steps for i, k in enumerate(keys)}
        m["grad"] = float(grad_sum) / steps
        stale_fraction = float(sums[len(keys)]) / max(1, N) if group else stale_local
        return _update_stats(
            self.policy_version, m, ev, before, after, ret_stats, N, stale_fraction, steps, dt, cfg.epochs
        )

    def _proximal(self, batch: PPOBatch, obs: PolicyInput) -> tuple[torch.Tensor, torch.Tensor | None, float]:
        """Log-probs the clipped ratio is taken against, and behaviour-correction weights.

        On-policy samples (collected by this learner's current version): the behaviour
        log-probs themselves, no weights: spec 8's loss unchanged. Stale samples (a chunk of
        an older version, max_policy_lag >= 1): the decoupled PPO objective of Hilton et al.
        2021 ("Batch size-invariance for policy optimization", eq. 2): the trust region is
        centred on the CURRENT policy (proximal log-probs recomputed here, no grad), and the
        sample is weighted by pi_prox / pi_behaviour, truncated at STALE_WEIGHT_MAX. Clipping
        against the behaviour policy instead let the clip fraction oscillate with lagged
        samples (docs/results/README.md, mover-formation design choices)."""
        pv = batch.policy_versions
        if pv is None:
            return batch.old_log_probs, None, 0.0
        stale = pv != self.policy_version
        n_stale = int(stale.sum())
        if n_stale == 0:
            return batch.old_log_probs, None, 0.0
        prox = batch.old_log_probs.clone()
        idx_all = torch.nonzero(stale).squeeze(1)
        with torch.no_grad():
            for idx in torch.split(idx_all, self.cfg.minibatch_size):
                logp, _, _ = self.model.evaluate(obs.index(idx), batch.actions[idx])
                prox[idx] = logp
        log_w = (prox - batch.old_log_probs).clamp(-MAX_LOG_RATIO, math.log(STALE_WEIGHT_MAX))
        return prox, torch.exp(log_w), n_stale / batch.size

    # -- weights -------------------------------------------------------------------------
    def inference_state_dict(self) -> dict[str, torch.Tensor]:
        """Actor, critic and normalisers (CPU tensors): what samplers load into an
        `ActorCritic(net_cfg)` with `load_inference_state_dict`."""
        return self.model.inference_state_dict()

    def evaluation_state_dict(self) -> dict[str, torch.Tensor]:
        """The weights to evaluate: the Polyak average when one is kept (`average`, and
        at least one update ran), else the current weights. Same layout as
        `inference_state_dict`."""
        if self.average is None:
            return self.inference_state_dict()
        return self._average_copy()

    def _average_copy(self) -> dict[str, torch.Tensor] | None:
        """Detached CPU copies of the average (None before it starts)."""
        if self.average is None:
            return None
        return {k: v.detach().cpu().clone() for k, v in self.average.items()}

    def state_dict(self) -> dict[str, Any]:
        """Everything for a bit-exact resume: networks + normalisers, optimiser, shuffling
        generator, policy_version, and the configs (checked on load)."""
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "policy_version": self.policy_version,
            "network_config": self.net_cfg.to_dict(),
            "average": self._average_copy(),
        }

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        saved = sd.get("network_config")
        if saved is not None:
            saved_cfg = NetworkConfig.from_dict(saved)
            if saved_cfg != self.net_cfg:
                diff = {
                    k: (v, getattr(self.net_cfg, k))
                    for k, v in asdict(saved_cfg).items()
                    if getattr(self.net_cfg, k) != v
                }
                # goal_multiplier is a stage setting, not an architectural one.
                diff.pop("goal_multiplier", None)
                if diff:
                    raise ValueError(f"PPOLearner.load_state_dict: network config differs (saved, current): {diff}")
        self.model.load_state_dict(sd["model"])
        self.optimizer.load_state_dict(sd["optimizer"])
        self.generator.set_state(sd["generator"])
        self.policy_version = int(sd["policy_version"])
        avg = sd.get("average")
        self.average = None if avg is None else {k: v.detach().clone().to(self.device) for k, v in avg.items()}
