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
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import time

import numpy as np

from teamhoi.commands.argtypes import positive_int, team_sizes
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
    return 0
