"""Generalised advantage estimation and advantage normalisation (spec 8).

Pure functions on numpy or torch arrays; no learner state. The PPO learner calls
`compute_gae` once per `RolloutChunk` and `normalize_advantages` once per update over all
agent samples of the update.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch

from teamhoi.rl.ppo_config import ADVANTAGE_NORMS

AdvantageNorm = Literal["team_size", "global", "none"]
ADV_EPS = 1e-8  # spec 8: A' = (A - mean_n) / (std_n + 1e-8)


def compute_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    dones: np.ndarray,
    bootstrap_values: np.ndarray,
    gamma: float = 0.99,
    lam: float = 0.95,
) -> tuple[np.ndarray, np.ndarray]:
    """GAE(gamma, lambda) over a horizon (spec 8: gamma 0.99, lambda 0.95).

    rewards, values: (T, ...) with values de-normalised (reward units); dones: (T, ...) or
    (T, E) broadcastable against rewards' leading dims (an environment's done applies to all
    its agents): dones[t] = the episode ended with step t, so nothing of the next observation
    is bootstrapped into step t; bootstrap_values: (...) value of the observation after step
    T-1. Returns (advantages, returns) float32 shaped like rewards, returns = A + V.

        delta_t = r_t + gamma * (1 - d_t) * V_{t+1} - V_t
        A_t     = delta_t + gamma * lam * (1 - d_t) * A_{t+1}
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    if rewards.shape != values.shape:
        raise ValueError(f"compute_gae: rewards {rewards.shape} and values {values.shape} differ")
    T = rewards.shape[0]
    d = np.asarray(dones, dtype=np.float64)
    while d.ndim < rewards.ndim:  # (T, E) -> (T, E, 1) against (T, E, n)
        d = d[..., None]
    not_done = 1.0 - np.broadcast_to(d, rewards.shape)
    next_value = np.asarray(bootstrap_values, dtype=np.float64)
    if next_value.shape != rewards.shape[1:]:
        raise ValueError(f"compute_gae: bootstrap_values {next_value.shape} != rewards[0] {rewards.shape[1:]}")
    adv = np.zeros_like(rewards)
    last = np.zeros(rewards.shape[1:], dtype=np.float64)
    for t in range(T - 1, -1, -1):
        delta = rewards[t] + gamma * not_done[t] * next_value - values[t]
        last = delta + gamma * lam * not_done[t] * last
        adv[t] = last
        next_value = values[t]
    return adv.astype(np.float32), (adv + values).astype(np.float32)


def group_mean_std(x: torch.Tensor, labels: torch.Tensor) -> dict[int, tuple[float, float, int]]:
    """Per label value: (mean, std, count) of x[labels == value]. std is the unbiased sample
    standard deviation (ddof = 1, as torch.std), 0 for a group of one sample."""
    out: dict[int, tuple[float, float, int]] = {}
    for v in torch.unique(labels).tolist():
        xs = x[labels == v]
        std = float(xs.std()) if xs.numel() > 1 else 0.0
        out[int(v)] = (float(xs.mean()), std, int(xs.numel()))
    return out


def normalize_per_team_size(advantages: torch.Tensor, team_sizes: torch.Tensor) -> torch.Tensor:
    """Spec 8: A' = (A - mean_n) / (std_n + 1e-8), with mean_n, std_n over the samples whose
    environment had team size n. advantages and team_sizes are 1-D of equal length."""
    if advantages.shape != team_sizes.shape or advantages.dim() != 1:
        raise ValueError(
            f"normalize_per_team_size: advantages {tuple(advantages.shape)} and team_sizes "
            f"{tuple(team_sizes.shape)} must be equal 1-D shapes"
        )
    out = torch.empty_like(advantages)
    for v in torch.unique(team_sizes):
        sel = team_sizes == v
        out[sel] = _standardize(advantages[sel])
    return out


def normalize_global(advantages: torch.Tensor) -> torch.Tensor:
    """The ablation: one mean / std over every sample of the update (rl_games' default)."""
    return _standardize(advantages)


def _standardize(a: torch.Tensor) -> torch.Tensor:
    std = a.std() if a.numel() > 1 else torch.zeros((), dtype=a.dtype, device=a.device)
    return (a - a.mean()) / (std + ADV_EPS)


def normalize_advantages(advantages: torch.Tensor, team_sizes: torch.Tensor, mode: str) -> torch.Tensor:
    """Dispatch on `advantage_norm` (config field): 'team_size' (spec 8, the method),
    'global' (ablation) or 'none'."""
    if mode == "team_size":
        return normalize_per_team_size(advantages, team_sizes)
    if mode == "global":
        return normalize_global(advantages)
    if mode == "none":
        return advantages
    raise ValueError(f"advantage_norm must be one of {list(ADVANTAGE_NORMS)}, got {mode!r}")
