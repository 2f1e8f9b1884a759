"""Evaluation episodes and their summary with the paper's metrics (spec 10, Table 1).

`run_episodes` steps one CarryEnv of E environments with a policy until it has exactly the
requested number of episodes. To keep the sample unbiased, every environment contributes
the same number of consecutive episodes (its first m), and environments keep running until
they have them: taking "the first N episodes to finish" would over-represent short episodes,
i.e. early falls. The per-episode metrics come from the environment's EpisodeTracker
(teamhoi.task.metrics), filled at episode end.

`summarize` gives, per (table, team size): SR with a 95% Wilson score interval, the mean
final distance d (0.03 m for successes), the mean cooperative-time ratio t_coop and the mean
absolute jerk |J| over the episodes that had a transport window (the others are left out,
spec 10), each with a 95% percentile-bootstrap interval of the mean (`mean_interval`), which
stays inside the quantity's range (d, |J| >= 0; t_coop in [0, 1]).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from teamhoi.task.env_config import BodyOptions

SPEC_EPISODE_LENGTH = 600  # spec 10: metrics are defined on 600-step episodes
Z_95 = 1.959963984540054  # two-sided 95% normal quantile


@dataclass(frozen=True)
class EvalSettings:
    team_size: int
    table: str
    episodes: int
    stage: str = "finetune"
    body: str = "humanoid"
    task_variant: str = "teamhoi"
    episode_length: int = SPEC_EPISODE_LENGTH
    num_envs: int = 16
    seed: int = 0
    body_options: BodyOptions = field(default_factory=BodyOptions)

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {self.num_envs}")


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (well behaved near 0 and 1, where SR
    values of 97-99% sit; the normal approximation would exceed 100%)."""
    if n <= 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)  # exact at the ends (no rounding)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return (lo, hi)


def episode_quota(episodes: int, num_envs: int) -> np.ndarray:
    """(E,) episodes each environment contributes: E = min(num_envs, episodes) environments,
    m = ceil(episodes / E) each, the last round trimmed from the highest indices (the index is
    independent of the outcome, so trimming there keeps the sample unbiased)."""
    e = min(num_envs, episodes)
    m = -(-episodes // e)
    quota = np.full(e, m, dtype=np.int64)
    quota[episodes - e * (m - 1) :] = m - 1
    return quota


def make_env(s: EvalSettings, num_envs: int, auto_reset: bool = True, env_class=None):
    # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
    from teamhoi.task.env import NO_TERMINATION_STEPS, CarryEnv, EnvConfig

    cls = CarryEnv if env_class is None else env_class
    return cls(
        EnvConfig(
            team_size=s.team_size,
            table=s.table,
            stage=s.stage,
            num_envs=num_envs,
            body=s.body,
            seed=s.seed,
            episode_length=s.episode_length,
            task_variant=s.task_variant,
            auto_reset=auto_reset,
            fall_grace_steps=NO_TERMINATION_STEPS,
            grace_table_height=True,
            **s.body_options.as_dict(),
        )
    )


@dataclass
class EpisodeResult:
    """One evaluated episode: its metrics, which episode of its environment it was (0, 1, ...),
    the reward terms of its last step (team means, e.g. `r_form`: the end-of-episode formation
    of spec 5) and, when recorded, its motion (teamhoi.evaluation.export.SceneRecording)."""

    metrics: Any  # teamhoi.task.metrics.EpisodeMetrics
    ordinal: int
    recording: Any = None
    final_terms: dict[str, float] = field(default_factory=dict)


def run_env_episodes(
    policy: Any, env: Any, quota: np.ndarray, progress=None, record: bool = False
) -> list[EpisodeResult]:
    """The evaluation loop: step `env` (a CarryEnv of len(quota) environments, auto-reset,
    its team size `env.cfg.team_size`) with `policy` from a fresh reset until environment i
    has finished quota[i] episodes, keeping exactly those (its first ones), by environment,
    then by episode of that environment. `record`: `env` records every episode's motion
    (teamhoi.evaluation.export.RecordingCarryEnv); each kept episode then carries its recording."""
    team_size = int(env.cfg.team_size)
    policy.check_compatible(team_size, env.obs_dims.proprio, env.action_dim)
    step = env.reset()
    got = np.zeros(len(quota), dtype=np.int64)
    kept: list[EpisodeResult] = []
    total = int(quota.sum())
    max_steps = int(quota.max()) * int(env.episode_length) + 1  # every episode ends by truncation
    for _ in range(max_steps):
        if (got >= quota).all():
            break
        step = env.step(policy.actions(step.obs, team_size))
        for m in step.episode_metrics:
            i = int(m.env_index)
            if got[i] < quota[i]:
                rec = env.take_recording(i) if record else None
                if rec is not None:
                    rec.metrics = asdict(m)
                terms = {name: float(np.mean(getattr(step.rewards, name)[i])) for name in step.rewards.computed}
                kept.append(EpisodeResult(m, int(got[i]), rec, terms))
            got[i] += 1
        if record:
            env.discard_finished()  # episodes beyond an environment's quota
        if progress is not None and step.episode_metrics:
            progress(int(np.minimum(got, quota).sum()), total)
    if len(kept) != total:
        raise RuntimeError(f"evaluation collected {len(kept)} episodes, expected {total}")
    kept.sort(key=lambda r: (int(r.metrics.env_index), r.ordinal))
    return kept


def run_episode_results(policy: Any, s: EvalSettings, progress=None, recording_env=None) -> list[EpisodeResult]:
    """Exactly `s.episodes` episodes of `policy` on `s` (see the module docstring), in a fixed
    order that does not depend on which episode ended first (`run_env_episodes`).
    `recording_env`: an environment class that records every episode's motion
    (teamhoi.evaluation.export.RecordingCarryEnv, which steps exactly as CarryEnv)."""
    quota = episode_quota(s.episodes, s.num_envs)
    env = make_env(s, len(quota), env_class=recording_env)
    return run_env_episodes(policy, env, quota, progress, record=recording_env is not None)


def run_episodes(policy: Any, s: EvalSettings, progress=None) -> list[Any]:
    """Exactly `s.episodes` EpisodeMetrics of `policy` on `s` (see the module docstring)."""
    return [r.metrics for r in run_episode_results(policy, s, progress)]


def _nanmean(x: list[float]) -> float:
    v = np.asarray(x, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0
_BOOTSTRAP_CHUNK = 2_000_000  # resampled values per numpy call (bounded memory at 30,000 episodes)


def mean_interval(x: list[float]) -> list[float]:
    """95% percentile-bootstrap interval of the mean of the finite values, [lo, hi]: the 2.5th
    and 97.5th percentiles of the means of BOOTSTRAP_RESAMPLES resamples (with replacement,
    of the same size). Every resample mean lies between the smallest and largest value, so
    the interval stays inside the quantity's range: d and |J| are never negative and t_coop
    stays in [0, 1] (a Student-t interval, mean +- t s / sqrt(m), went below zero for skewed
    small samples, e.g. d `6.33 [-10.74, 23.40]`). Deterministic: a fixed seed and the values
    sorted first, so the same episodes give the same interval whatever order they arrive in
    (shards merged from Ray workers). [nan, nan] with fewer than 2 values."""
    v = np.sort(np.asarray(x, dtype=np.float64))
    v = v[np.isfinite(v)]
    if v.size < 2:
        return [float("nan"), float("nan")]
    if v[0] == v[-1]:
        return [float(v[0]), float(v[0])]
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    per_call = max(1, _BOOTSTRAP_CHUNK // v.size)
    means = np.empty(BOOTSTRAP_RESAMPLES)
    for start in range(0, BOOTSTRAP_RESAMPLES, per_call):
        k = min(per_call, BOOTSTRAP_RESAMPLES - start)
        means[start : start + k] = v[rng.integers(0, v.size, size=(k, v.size))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return [float(lo), float(hi)]


def summarize(episodes: list[Any], team_size: int, table: str) -> dict[str, Any]:
    """Spec 10 metrics of one configuration (rates as fractions in [0, 1])."""
    n = len(episodes)
    succ = int(sum(bool(m.success) for m in episodes))
    windows = [m for m in episodes if np.isfinite(m.mean_abs_jerk)]
    lo, hi = wilson_interval(succ, n)
    return {
        "table": table,
        "team_size": team_size,
        "episodes": n,
        "success_rate": succ / n if n else float("nan"),
        "success_ci95": [lo, hi],
        "distance_mean": _nanmean([m.distance for m in episodes]),
        "distance_ci95": mean_interval([m.distance for m in episodes]),
        "coop_ratio_mean": _nanmean([m.coop_ratio for m in windows]),
        "coop_ratio_ci95": mean_interval([m.coop_ratio for m in windows]),
        "mean_abs_jerk": _nanmean([m.mean_abs_jerk for m in windows]),
        "mean_abs_jerk_ci95": mean_interval([m.mean_abs_jerk for m in windows]),
        "episodes_with_window": len(windows),
        "length_mean": _nanmean([m.length for m in episodes]),
        "return_mean": _nanmean([m.return_mean for m in episodes]),
    }


def json_safe(x: Any) -> Any:
    """x with non-finite floats as None and numpy scalars as Python numbers (strict JSON)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.generic):
        return json_safe(x.item())
    return x


def episode_records(episodes: list[Any]) -> list[dict[str, Any]]:
    """JSON-ready per-episode metrics (nan -> None)."""
    out = []
    for m in episodes:
        d = asdict(m)
        out.append({k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()})
    return out


def _fmt(v: float, scale: float = 1.0, digits: int = 2) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v * scale:.{digits}f}"


def format_table(rows: list[dict[str, Any]]) -> str:
    """Rows in the layout of the paper's Table 1 (SR % / d m, t_coop %, |J| m/s^3) plus the SR
    interval and the number of episodes with a transport window (those that enter t_coop, |J|)."""
    head = (
        f"{'table':<12} {'n':>2} {'episodes':>8} {'SR %':>6} {'SR 95% CI':>15} {'d m':>6} "
        f"{'t_coop %':>8} {'|J| m/s^3':>10} {'windows':>7} {'length':>7}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        lo, hi = r["success_ci95"]
        ci = f"[{_fmt(lo, 100, 1)}, {_fmt(hi, 100, 1)}]"
        lines.append(
            f"{r['table']:<12} {r['team_size']:>2} {r['episodes']:>8} {_fmt(r['success_rate'], 100, 1):>6} {ci:>15} "
            f"{_fmt(r['distance_mean']):>6} {_fmt(r['coop_ratio_mean'], 100, 1):>8} "
            f"{_fmt(r['mean_abs_jerk'], 1, 1):>10} {r['episodes_with_window']:>7} {_fmt(r['length_mean'], 1, 0):>7}"
        )
    return "\n".join(lines)
