"""Evaluation split into shards, and the exact merge of shard results.

The episodes of every (policy, cell) are cut into shards of at most `shard_episodes`
episodes. A shard's environments are seeded from (run seed, cell, shard number) only, and the
policy's action stream is restarted from the same seed at the start of the shard, so a
shard's episodes are the same wherever and whenever it runs: one process, or any number of
Ray workers in any order (services/evaluation). The policy does not enter the seed, so every
policy (the evaluated one and each --baseline) meets the same start states and targets: the
comparison is paired.

`merge` checks that every planned shard came back exactly once (none missing, none twice,
none unplanned) with its planned number of episodes, and orders the episodes by their index
in the cell (shard, then environment, then episode of that environment), so the merged
figures are bit-identical for any worker count.
"""

from __future__ import annotations

import json
import time
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from teamhoi.constants import body_kind
from teamhoi.evaluation.grid import Cell
from teamhoi.evaluation.runner import EpisodeResult, EvalSettings, run_episode_results
from teamhoi.sim.tables import table_label
from teamhoi.task.env_config import BodyOptions
from teamhoi.task.metrics import EpisodeMetrics

DEFAULT_SHARD_EPISODES = 64


@dataclass(frozen=True)
class EnvChoice:
    """The environment a policy is evaluated in (from its checkpoint or the command line)."""

    stage: str = "finetune"
    body: str = "humanoid"
    task_variant: str = "teamhoi"
    episode_length: int = 600
    num_envs: int = 16
    body_options: BodyOptions = field(default_factory=BodyOptions)  # the policy's (teamhoi.task.env_config)


@dataclass(frozen=True)
class Shard:
    policy: int  # index of the policy in the run (0: the evaluated one, 1..: baselines)
    cell: Cell
    index: int  # shard number within the (policy, cell)
    first_episode: int  # index in the cell of the shard's first episode
    episodes: int
    seed: int
    record: int = 0  # how many of the shard's first episodes keep their motion (export, video)

    @property
    def key(self) -> tuple[int, Cell, int]:
        return (self.policy, self.cell, self.index)


@dataclass
class ShardResult:
    shard: Shard
    episodes: list[EpisodeResult]
    seconds: float = 0.0
    worker: str = ""
    error: str | None = None  # why the policy cannot be evaluated on this cell (then no episodes)


def shard_seed(seed: int, cell: Cell, index: int) -> int:
    """A 32-bit seed from (run seed, cell, shard number), the same in every process (no
    Python hash(), which is salted per process)."""
    ss = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, zlib.crc32(cell.table.encode()), cell.team_size, index])
    return int(ss.generate_state(1)[0])


def plan_shards(
    num_policies: int,
    cells: list[Cell],
    episodes: int,
    shard_episodes: int = DEFAULT_SHARD_EPISODES,
    seed: int = 0,
    record: dict[Cell, int] | None = None,
) -> list[Shard]:
    """Every shard of every (policy, cell); `record[cell]`: episodes of the cell (its first, in
    cell order) whose motion is kept, for the evaluated policy (index 0) only."""
    if episodes < 1 or shard_episodes < 1:
        raise ValueError(f"episodes and shard_episodes must be >= 1, got {episodes}, {shard_episodes}")
    record = record or {}
    out = []
    for p in range(num_policies):
        for cell in cells:
            for k, first in enumerate(range(0, episodes, shard_episodes)):
                n = min(shard_episodes, episodes - first)
                keep = 0 if p else max(0, min(n, record.get(cell, 0) - first))
                out.append(Shard(p, cell, k, first, n, shard_seed(seed, cell, k), keep))
    return out


def shard_settings(shard: Shard, env: EnvChoice) -> EvalSettings:
    return EvalSettings(
        team_size=shard.cell.team_size,
        table=shard.cell.table,
        episodes=shard.episodes,
        stage=env.stage,
        body=env.body,
        task_variant=env.task_variant,
        episode_length=env.episode_length,
        num_envs=env.num_envs,
        seed=shard.seed,
        body_options=env.body_options,
    )


def run_shard(
    policy: Any, shard: Shard, env: EnvChoice, progress: Callable[[int], None] | None = None, worker: str = ""
) -> ShardResult:
    """Run one shard with `policy` (restarted from the shard's seed). A policy that cannot run
    this cell (e.g. more agents than a zero-padded checkpoint's max_team_size) gives a result
    with `error` set and no episodes, so the other cells still complete."""

    t0 = time.perf_counter()
    s = shard_settings(shard, env)
    policy.reseed(shard.seed)
    try:
        policy.check_compatible(s.team_size, *_env_dims(s))
    except ValueError as e:
        return ShardResult(shard, [], time.perf_counter() - t0, worker, error=str(e))
    done = [0]

    def tick(n_done: int, _total: int) -> None:
        if progress is not None:
            progress(n_done - done[0])
        done[0] = n_done

    recording_env = None
    if shard.record > 0:
        # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
        from teamhoi.evaluation.export import RecordingCarryEnv

        recording_env = RecordingCarryEnv
    eps = run_episode_results(policy, s, tick, recording_env=recording_env)
    for r in eps[shard.record :]:
        r.recording = None
    return ShardResult(shard, eps, time.perf_counter() - t0, worker)


def _env_dims(s: EvalSettings) -> tuple[int, int]:
    """(proprio, action) dims of the body, without building an environment."""

    kind = body_kind(s.body)
    return kind.proprio_dim, kind.action_dim


@dataclass
class CellEpisodes:
    """The merged episodes of one (policy, cell), in cell order, or why there are none."""

    policy: int
    cell: Cell
    episodes: list[EpisodeResult] = field(default_factory=list)
    error: str | None = None
    seconds: float = 0.0
    workers: set[str] = field(default_factory=set)


def merge(plan: list[Shard], results: list[ShardResult]) -> dict[tuple[int, Cell], CellEpisodes]:
    """Exact merge (module docstring); raises ValueError naming the offending shards."""
    planned = {s.key: s for s in plan}
    seen: dict[tuple, ShardResult] = {}
    for r in results:
        k = r.shard.key
        if k not in planned or planned[k] != r.shard:
            raise ValueError(f"merge: shard {k} was not planned (or differs from its plan)")
        if k in seen:
            raise ValueError(f"merge: shard {k} came back twice (workers {seen[k].worker!r}, {r.worker!r})")
        if r.error is None and len(r.episodes) != r.shard.episodes:
            raise ValueError(f"merge: shard {k} has {len(r.episodes)} episodes, planned {r.shard.episodes}")
        seen[k] = r
    missing = [k for k in planned if k not in seen]
    if missing:
        raise ValueError(f"merge: {len(missing)} planned shard(s) missing, e.g. {missing[:3]}")
    out: dict[tuple[int, Cell], CellEpisodes] = {}
    for s in sorted(plan, key=lambda s: (s.policy, s.cell, s.index)):
        r = seen[s.key]
        c = out.setdefault((s.policy, s.cell), CellEpisodes(s.policy, s.cell))
        c.seconds += r.seconds
        c.workers.add(r.worker)
        if r.error is not None:
            c.error, c.episodes = r.error, []
        elif c.error is None:
            c.episodes.extend(r.episodes)
    return out


def run_local(
    plan: list[Shard],
    policies: list[Any],
    envs: list[EnvChoice],
    on_result: Callable[[ShardResult], None] | None = None,
    progress: Callable[[int], None] | None = None,
) -> list[ShardResult]:
    """Every shard of `plan` in this process, in plan order (the reference the Ray pool of
    services/evaluation must match exactly). `progress(k)`: k more episodes finished."""
    results = []
    for shard in plan:
        r = run_shard(policies[shard.policy], shard, envs[shard.policy], progress=progress, worker="local")
        results.append(r)
        if on_result is not None:
            on_result(r)
    return results


# ---- finished shards on disk (resuming a long evaluation) ---------------------------------------


def shard_path(folder: str | Path, shard: Shard) -> Path:

    return (
        Path(folder)
        / f"p{shard.policy}_{table_label(shard.cell.table)}_n{shard.cell.team_size}_s{shard.index:05d}.json"
    )


def save_shard(folder: str | Path, result: ShardResult, run_key: dict[str, Any]) -> Path:
    """One finished shard's episode metrics (not its recordings) as JSON, written atomically.
    `run_key`: what else the episodes depend on (policies, environments); a resumed run with
    another key refuses the file."""
    p = shard_path(folder, result.shard)
    p.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "run": run_key,
        "shard": {**asdict(result.shard), "cell": asdict(result.shard.cell)},
        "error": result.error,
        "seconds": result.seconds,
        "worker": result.worker,
        "episodes": [{"ordinal": r.ordinal, **asdict(r.metrics)} for r in result.episodes],
    }
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(doc))  # NaN (no transport window) is written as NaN and read back as such
    tmp.replace(p)
    return p


def load_shards(folder: str | Path, plan: list[Shard], run_key: dict[str, Any]) -> list[ShardResult]:
    """The finished shards of `plan` found in `folder` (see save_shard). Shards that keep
    their motion (record > 0) are never taken from disk: recordings are not stored. A file of
    another run (other key or shard plan) is an error, never silently mixed in."""

    out = []
    for s in plan:
        p = shard_path(folder, s)
        if s.record or not p.is_file():
            continue
        doc = json.loads(p.read_text())
        saved = doc["shard"]
        if doc["run"] != json.loads(json.dumps(run_key)) or Shard(**{**saved, "cell": Cell(**saved["cell"])}) != s:
            raise ValueError(
                f"{p}: a shard of another evaluation (other policy, settings or seed); resume with the "
                "same command line, or write to a new --out folder"
            )
        eps = [
            EpisodeResult(EpisodeMetrics(**{k: v for k, v in e.items() if k != "ordinal"}), e["ordinal"])
            for e in doc["episodes"]
        ]
        out.append(ShardResult(s, eps, float(doc["seconds"]), str(doc["worker"]), doc["error"]))
    return out
