"""`teamhoi bench env`: full environment step vs raw mj_step, agent-steps/s per team size.

For each team size n it builds one CarryEnv (E environments, random actions drawn before
the timed loop, so the policy and the RNG are excluded) and times S calls of `env.step`
(physics + state extraction + observations + rewards + termination + AMP window + metrics +
auto-reset). Two raw-physics figures for the same scene, substeps and core:

- raw: the wall time of the bare `mj_step(model, data, nstep=substeps)` calls made inside
  those same env steps (CarryEnv.physics_seconds), i.e. raw physics on exactly the states
  the environment visited. This is the baseline of the ratio.
- raw(copies): bare `mj_step` loops on copies of the environments' MjData taken before each
  timed run (a cross-check; its states drift from the env's, since fallen humanoids are
  never reset there and piles of fallen bodies cost more contacts).

Repeats alternate raw(copies) and env runs and the medians are reported, because the
machine may be shared. env/raw is the fraction of the physics speed the full step keeps
(1.0 = the task costs nothing beyond physics). Last line: `env/raw min ratio: X` over the
team sizes.

`--sampling` (issue 36, "actors nearer the physics") adds what a rollout actor's core keeps
of the physics: per team size, the sampler of a rollout actor (`teamhoi.rl.rollout.Sampler`,
`--sampling-preset`'s settings, default finetune with AMP on, one group of E environments
at this table, one torch thread) collects `--steps` control steps `--repeats` times, and
the figures are CPU time of this one process (time.process_time: not spoiled by a shared
machine): sampling = agent-steps / CPU seconds of `collect`, physics = agent-steps / CPU
seconds inside its mj_step calls (CarryEnv.physics_cpu_seconds, the same states), ratio =
sampling / physics. A second table splits the CPU per 1000 agent-steps into physics, the
rest of the env step, the actor and critic forwards, the discriminators' style rewards
(`Sampler._horizon_style_rewards`), chunk assembly (`Sampler._chunks`) and the rest (noise,
buffers, Python). Last line then: `sampling: X agent-steps/s per core at n=N, physics Y, ratio R`
for the largest team size.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from teamhoi.commands.argtypes import add_overrides_argument, positive_int, team_sizes
from teamhoi.config import load_config
from teamhoi.constants import BODY_KINDS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--team-sizes", type=team_sizes, default=[1, 2, 4, 8], help="comma-separated n (default 1,2,4,8)"
    )
    parser.add_argument(
        "--num-envs",
        type=positive_int,
        default=64,
        help="environments per CarryEnv (default 64, envs_per_group of the stage presets)",
    )
    parser.add_argument("--steps", type=positive_int, default=30, help="control steps per timed run (default 30)")
    parser.add_argument("--repeats", type=positive_int, default=3, help="alternating raw/env repeats; medians reported")
    parser.add_argument("--table", default="round", help="table name (assets/tables), default round")
    parser.add_argument("--body", default="humanoid", choices=list(BODY_KINDS), help="agent body (default humanoid)")
    parser.add_argument("--stage", default="stage2", choices=["stage1", "stage2", "finetune"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--profile", action="store_true", help="print a cProfile summary of the env step for the largest n"
    )
    parser.add_argument(
        "--sampling",
        action="store_true",
        help="also measure a rollout actor's Sampler per team size by CPU time (sampling / physics, issue 36)",
    )
    parser.add_argument(
        "--sampling-preset", default="finetune", help="config preset of the sampler (default finetune: AMP on)"
    )
    add_overrides_argument(parser, "config override of the sampler (repeatable), e.g. amp.enabled=false")


def _time_raw(model, datas, substeps: int, steps: int) -> float:
    # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
    import mujoco

    t0 = time.perf_counter()
    for _ in range(steps):
        for d in datas:
            mujoco.mj_step(model, d, nstep=substeps)
    return time.perf_counter() - t0


def _time_env(env, actions: np.ndarray) -> float:
    t0 = time.perf_counter()
    for a in actions:
        env.step(a)
    return time.perf_counter() - t0


def bench_team_size(n: int, args: argparse.Namespace) -> dict:
    # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
    import mujoco

    from teamhoi.task.env import NO_TERMINATION_STEPS, CarryEnv, EnvConfig

    env = CarryEnv(
        EnvConfig(
            team_size=n,
            table=args.table,
            stage=args.stage,
            num_envs=args.num_envs,
            body=args.body,
            seed=args.seed,
            fall_grace_steps=NO_TERMINATION_STEPS,
            grace_table_height=True,
        )
    )
    env.reset()
    rng = np.random.default_rng(args.seed)
    E, S = args.num_envs, args.steps
    actions = rng.uniform(-1, 1, size=(S, E, n, env.action_dim)).astype(np.float32)
    for a in actions[:5]:  # warm-up (first-call allocations)
        env.step(a)
    copy_times, env_times, phys_times = [], [], []
    for _ in range(args.repeats):
        copies = []
        for d in env.datas:  # raw physics from the same states and controls as the env
            c = mujoco.MjData(env.model)
            mujoco.mj_copyData(c, env.model, d)
            copies.append(c)
        copy_times.append(_time_raw(env.model, copies, env.physics.substeps, S))
        before = env.physics_seconds
        env_times.append(_time_env(env, actions))
        phys_times.append(env.physics_seconds - before)
    agent_steps = S * E * n
    ratios = [p / t for p, t in zip(phys_times, env_times)]  # per run: env rate / raw rate
    return {
        "n": n,
        "E": E,
        "substeps": env.physics.substeps,
        "raw": agent_steps / statistics.median(phys_times),
        "raw_copies": agent_steps / statistics.median(copy_times),
        "env": agent_steps / statistics.median(env_times),
        "ratio": statistics.median(ratios),
        "env_obj": env,
        "actions": actions,
    }


# The sections of a sampler's CPU time (`SamplingSections`), in the printed order.
SECTIONS = ("physics", "env rest", "actor", "critic", "style", "chunks", "other")


@dataclass
class SamplingSections:
    """CPU seconds of one `collect` by section (see the module docstring)."""

    total: float = 0.0
    physics: float = 0.0
    env: float = 0.0  # the whole env step, physics included
    actor: float = 0.0
    critic: float = 0.0
    style: float = 0.0
    chunks: float = 0.0

    def split(self) -> tuple[float, ...]:
        """The seconds of `SECTIONS`, in that order (they sum to `total`)."""
        inner = self.physics, self.env - self.physics, self.actor, self.critic, self.style, self.chunks
        return (*inner, self.total - sum(inner))


def _cpu_timed(fn: Callable[..., Any], sections: SamplingSections, name: str) -> Callable[..., Any]:
    """`fn` with its CPU time (this thread's) added to `sections.<name>` at every call."""

    def wrapper(*a: Any, **k: Any) -> Any:
        c0 = time.thread_time()
        try:
            return fn(*a, **k)
        finally:
            setattr(sections, name, getattr(sections, name) + time.thread_time() - c0)

    return wrapper


def sampling_config(args: argparse.Namespace, n: int):
    """The preset's sampler settings for one group: team size n at `--table`, E environments."""
    over = [
        "train.torch_threads=1",
        f"envs.body={args.body}",
        f"envs.tables=[{args.table}]",
        f"envs.team_sizes=[{n}]",
        "envs.team_size_share=null",
        "envs.agents_per_group=null",
        "envs.eval_team_sizes=[]",
        f"envs.envs_per_group={args.num_envs}",
        f"network.max_team_size={max(args.team_sizes)}",
        f"train.seed={args.seed}",
    ] + list(args.overrides)
    return load_config(args.sampling_preset, overrides=over)


def bench_sampling(n: int, args: argparse.Namespace) -> dict:
    """A rollout actor's Sampler at team size n: median (over repeats) CPU rates and the
    sections of the median run (module docstring)."""
    # deferred: torch, mujoco: heavy, loaded only where this runs (the module imports without it)
    import torch

    from teamhoi.rl.rollout import Sampler

    torch.set_num_threads(1)
    sampler = Sampler(sampling_config(args, n), team_sizes=[n])
    sections = SamplingSections()
    for env in sampler.envs:  # instance attributes shadow the methods: only the timers are added
        env.step = _cpu_timed(env.step, sections, "env")
    sampler.policy.actor.forward = _cpu_timed(sampler.policy.actor.forward, sections, "actor")
    sampler.policy.critic.forward = _cpu_timed(sampler.policy.critic.forward, sections, "critic")
    sampler.policy.values_by_block = _cpu_timed(sampler.policy.values_by_block, sections, "critic")
    sampler._horizon_style_rewards = _cpu_timed(sampler._horizon_style_rewards, sections, "style")
    sampler._chunks = _cpu_timed(sampler._chunks, sections, "chunks")
    sampler.collect(horizon=2)  # warm-up: first-call allocations
    runs = []
    for _ in range(args.repeats):
        for f in fields(sections):
            setattr(sections, f.name, 0.0)
        p0, c0 = sum(e.physics_cpu_seconds for e in sampler.envs), time.process_time()
        result = sampler.collect(horizon=args.steps)
        sections.total = time.process_time() - c0
        sections.physics = sum(e.physics_cpu_seconds for e in sampler.envs) - p0
        runs.append((result.agent_steps, replace(sections)))  # a copy of the run's figures
    steps, median = sorted(runs, key=lambda r: r[1].total)[(len(runs) - 1) // 2]
    return {
        "n": n,
        "E": args.num_envs,
        "amp": sampler.use_amp,
        "sampling": steps / median.total,
        "physics": steps / median.physics,
        "ratio": median.physics / median.total,
        "per_kilo_step": [1e6 * s / steps for s in median.split()],
    }


def print_sampling(rows: list[dict], args: argparse.Namespace) -> None:
    print(
        f"sampling (CPU time of this process): preset={args.sampling_preset} amp={'on' if rows[0]['amp'] else 'off'} "
        f"one group of E={args.num_envs}, {args.steps} steps per collect, median of {args.repeats}"
        + (f", overrides {' '.join(args.overrides)}" if args.overrides else "")
    )
    print(
        f"{'n':>3} {'sampling':>10} {'physics':>10} {'ratio':>7}   CPU ms per 1000 agent-steps: " + " / ".join(SECTIONS)
    )
    for r in rows:
        split = " ".join(f"{ms:>6.0f}" for ms in r["per_kilo_step"])
        print(f"{r['n']:>3} {r['sampling']:>10.0f} {r['physics']:>10.0f} {r['ratio']:>7.3f}   {split}")


def run(args: argparse.Namespace) -> int:
    # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
    import mujoco

    print(
        f"bench env: body={args.body} table={args.table} stage={args.stage} E={args.num_envs} steps={args.steps} "
        f"repeats={args.repeats} (medians; one process, one core; MuJoCo {mujoco.__version__})"
    )
    rows = []
    for n in args.team_sizes:
        r = bench_team_size(n, args)
        rows.append(r)
    print(
        f"{'n':>3} {'E':>4} {'substeps':>8} {'raw':>10} {'raw(copies)':>12} {'env':>10} {'env/raw':>8}   (agent-steps/s)"
    )
    for r in rows:
        print(
            f"{r['n']:>3} {r['E']:>4} {r['substeps']:>8} {r['raw']:>10.0f} {r['raw_copies']:>12.0f} {r['env']:>10.0f} {r['ratio']:>8.3f}"
        )
    if args.profile:
        big = max(rows, key=lambda r: r["n"])
        prof = cProfile.Profile()
        prof.enable()
        _time_env(big["env_obj"], big["actions"])
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(25)
    print(f"env/raw min ratio: {min(r['ratio'] for r in rows):.3f}")
    if args.sampling:
        sampling = [bench_sampling(n, args) for n in args.team_sizes]
        print_sampling(sampling, args)
        big = max(sampling, key=lambda r: r["n"])
        print(
            f"sampling: {big['sampling']:.0f} agent-steps/s per core at n={big['n']}, "
            f"physics {big['physics']:.0f}, ratio {big['ratio']:.3f}"
        )
    return 0
