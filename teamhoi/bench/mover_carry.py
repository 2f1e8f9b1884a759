"""`teamhoi bench mover-carry`: the whole task learned once, on movers (issue 35).

Trains the curriculum on movers (`teamhoi train --curriculum mover`: mover_stage1 ->
mover_stage2 -> mover_finetune, spec 9's stages with mover bodies, teamhoi.config
`_mover_stage`) within a budget in AGENT-STEPS, so that the figure does not depend on how fast
a shared machine runs that day, then evaluates the final policy through `teamhoi eval --tables
paper` (the same code, run twice with different episode counts):

- the Table 1 cells of the headline (2, 4, 8 agents, normal tables) with `--table1-episodes`
  per shape (default 48: 144 pooled over the three shapes, enough for a 95% Wilson interval of
  about +-5 points at SR 0.9);
- every other cell of the grid with `--episodes` each (default 20): Table 1 / 3's heavy
  tables at 2..8, Table 3's normal tables at 3, 5, 6, 7, and zero-shot 12 and 16 agents on
  Table 4's large tables (the paper's setting for those sizes).

A stage's iterations are its share of the budget (`--stage-shares`) divided by its
agent-steps per iteration (environments x agents x horizon, fixed by its config), so every
machine trains the same samples; the learning rate anneals over each stage's iterations.

Prints per stage the last iterations' reward terms (which phase the training reaches:
approach r_pos / r_vel, formation r_form, hands r_hand / r_contact, lift r_lift, carry r_tr /
r_al, put-down r_put), per evaluated cell SR, d, the share of episodes with a transport window
(table lifted above 0.86 m and moved 0.2 m: spec 10) and of falls; last line
`mover carry: SR n=2 A, n=4 B, n=8 C; zero-shot 12 D, 16 E; minutes M`.

Outputs under --output: one run folder per stage (metrics, learning curves, checkpoints),
eval_table1/ and eval_grid/ (tables.md / tables.json / results.json of `teamhoi eval`),
carry.json (the summary).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

from teamhoi.bench.mover import bench_threads
from teamhoi.commands import eval as eval_cmd

# 8 M agent-steps: about 55 minutes of training on the 2-core box at the mover_formation
# preset's ~2,400 agent-steps/s (16512 per iteration, ~6.9 s each: docs/results/README.md);
# the evaluation grid takes most of the rest of the 90 minutes (a 10 M budget was
# estimated at 100-110 minutes in all).
DEFAULT_BUDGET = 8_000_000
# Shares of the budget per stage. Stage 1 (approach, formation, hands, lift) is where the
# humanoid curriculum spends most; fine-tune sees every size 2..8 and the carry of stage 2.
# Not tuned (issue 35: the tuning is the next step's).
DEFAULT_SHARES = (0.4, 0.3, 0.3)
TABLE1_SIZES = (2, 4, 8)
SHAPES = ("square", "rectangle", "round")
ZERO_SHOT = (12, 16)
# Reward terms printed per stage, in the order of the task's phases (spec 5).
PHASE_TERMS = ("pos", "vel", "form", "hand", "contact", "lift", "transport", "align", "putdown")
# (the sampler logs each as reward/r_<term>)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--budget-agent-steps",
        type=int,
        default=DEFAULT_BUDGET,
        help="training budget over the three stages, in agent-steps (default 8M, ~55 min of training here)",
    )
    parser.add_argument(
        "--stage-shares",
        default=",".join(map(str, DEFAULT_SHARES)),
        metavar="A,B,C",
        help="shares of the budget of stage 1, stage 2 and fine-tune",
    )
    parser.add_argument("--output", default=None, help="folder of the run (default runs/bench_mover_carry_s<seed>)")
    parser.add_argument(
        "--table1-episodes",
        type=int,
        default=48,
        help="episodes per shape of the Table 1 cells (2, 4, 8 agents, normal tables; default 48, 144 pooled)",
    )
    parser.add_argument("--episodes", type=int, default=20, help="episodes of every other cell (default 20)")
    parser.add_argument("--episode-length", type=int, default=600, help="evaluation episode length (spec 10: 600)")
    parser.add_argument(
        "--eval-sizes",
        default=None,
        metavar="N,..",
        help="evaluate only these team sizes (a small run; default the whole grid)",
    )
    parser.add_argument("--eval-envs", type=int, default=16, help="parallel environments per evaluation shard")
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch threads (default: every core this process may use; 1 when sharing the box)",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a field of every stage's preset (repeatable), e.g. envs.agents_per_group=8",
    )


def _shares(text: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        vals = []
    if len(vals) != 3 or min(vals) <= 0:
        raise SystemExit(
            f"teamhoi bench mover-carry: --stage-shares must be three positive numbers, e.g. 0.4,0.3,0.3; got {text!r}"
        )
    total = sum(vals)
    return [v / total for v in vals]


def agent_steps_per_iteration(cfg) -> int:
    """Agent-steps one iteration of `cfg` collects: every group's environments x agents x horizon."""
    return sum(n * e for n, _, e in cfg.envs.group_envs()) * cfg.ppo.horizon


def stage_iterations(cfgs, budget: int, shares: list[float]) -> list[int]:
    """Each stage's iterations: its share of the agent-step budget (at least one)."""
    return [max(1, round(budget * s / agent_steps_per_iteration(c))) for c, s in zip(cfgs, shares)]


def eval_cells(sizes: list[int] | None) -> tuple[list[str], list[str]]:
    """(--cells patterns of the Table 1 headline cells, of every other cell of the grid)."""
    keep = (lambda n: True) if sizes is None else (lambda n: n in sizes)
    table1 = [f"{s}:{n}" for n in TABLE1_SIZES if keep(n) for s in SHAPES]
    others = [f"heavy_*:{n}" for n in range(2, 9) if keep(n)]
    others += [f"{s}:{n}" for n in (3, 5, 6, 7) if keep(n) for s in SHAPES]
    others += [f"large_*:{n}" for n in ZERO_SHOT if keep(n)]
    return table1, others


def run_eval(
    checkpoint: Path, cells: list[str], episodes: int, out: Path, args: argparse.Namespace, threads: int
) -> list[dict]:
    """`teamhoi eval --tables paper` on these cells; its result rows (one per table and size)."""

    parser = argparse.ArgumentParser()
    eval_cmd.add_arguments(parser)
    argv = [
        "--checkpoint",
        str(checkpoint),
        "--tables",
        "paper",
        "--paper-tables",
        "1,3,4",
        "--cells",
        ",".join(cells),
        "--episodes",
        str(episodes),
        "--episode-length",
        str(args.episode_length),
        "--num-envs",
        str(args.eval_envs),
        "--seed",
        str(args.seed + 12345),
        "--threads",
        str(threads),
        "--out",
        str(out),
        "--force",
        "--json",
        str(out / "results.json"),
        "--no-progress",
    ]
    rc = eval_cmd.run(parser.parse_args(argv))
    if rc != 0:
        raise SystemExit(f"teamhoi bench mover-carry: the evaluation of {cells} failed (exit {rc})")
    return json.loads((out / "results.json").read_text())["results"]


def pooled(rows: list[dict], n: int, tables) -> float:
    """Success rate at n agents pooled over `tables` (successes / episodes), nan if none."""
    sel = [r for r in rows if r["team_size"] == n and r["table"] in tables]
    eps = sum(r["episodes"] for r in sel)
    return sum(r["success_rate"] * r["episodes"] for r in sel) / eps if eps else math.nan


def stage_phase_summary(run_dir: Path, last: int = 10) -> dict[str, float]:
    """Mean of the last `last` iterations' reward terms and success of one stage's metrics.jsonl."""
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        return {}
    recs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    recs = recs[-last:]
    out = {}
    for key in [f"reward/r_{t}" for t in PHASE_TERMS] + ["reward/task"]:
        vals = [r[key] for r in recs if isinstance(r.get(key), (int, float))]
        if vals:
            out[key] = sum(vals) / len(vals)
    for r in recs:
        for k, v in r.items():
            if k.startswith("success/") and isinstance(v, (int, float)):
                out.setdefault(k, []).append(v)
    return {k: (sum(v) / len(v) if isinstance(v, list) else v) for k, v in out.items()}


def _fmt(x: float) -> str:
    return "nan" if not math.isfinite(x) else f"{x:.3f}"


def run(args: argparse.Namespace) -> int:
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    import torch

    from teamhoi.train.curriculum import CURRICULA, plan
    from teamhoi.train.loop import train_local

    if args.budget_agent_steps < 1 or args.table1_episodes < 1 or args.episodes < 1:
        raise SystemExit(
            "teamhoi bench mover-carry: --budget-agent-steps, --table1-episodes and --episodes must be >= 1"
        )
    shares = _shares(args.stage_shares)
    sizes = None if args.eval_sizes is None else [int(x) for x in args.eval_sizes.split(",") if x.strip()]
    threads = bench_threads(args.threads, "single")
    torch.set_num_threads(threads)
    out = Path(args.output or f"runs/bench_mover_carry_s{args.seed}")
    overrides = [f"seed={args.seed}", f"torch_threads={threads}"] + list(args.overrides)
    cfgs = [st.cfg for st in plan("mover", str(out), overrides)]
    iterations = stage_iterations(cfgs, args.budget_agent_steps, shares)
    stages = plan("mover", str(out), overrides, iterations=iterations)
    print(
        f"bench mover-carry: budget {args.budget_agent_steps} agent-steps, shares "
        + "/".join(f"{s:.2f}" for s in shares)
        + ", iterations per stage "
        + ", ".join(
            f"{st.name} {st.cfg.iterations} ({agent_steps_per_iteration(st.cfg)} agent-steps each)" for st in stages
        )
        + f", threads {threads}, output {out}",
        flush=True,
    )
    t0 = time.perf_counter()
    stage_s = {}
    for st in stages:
        ts = time.perf_counter()
        rc = train_local(st.cfg)
        stage_s[st.name] = time.perf_counter() - ts
        if rc != 0:
            print(f"bench mover-carry: stage {st.name} stopped (exit {rc})")
            return rc
    train_s = time.perf_counter() - t0
    phases = {st.name: stage_phase_summary(Path(st.cfg.output_dir)) for st in stages}

    final = Path(stages[-1].cfg.output_dir)
    table1, others = eval_cells(sizes)
    rows = []
    if table1:
        rows += run_eval(final, table1, args.table1_episodes, out / "eval_table1", args, threads)
    if others:
        rows += run_eval(final, others, args.episodes, out / "eval_grid", args, threads)
    minutes = (time.perf_counter() - t0) / 60.0

    print(
        f"\ntrained {CURRICULA['mover']} in {train_s / 60:.1f} min ("
        + ", ".join(f"{k} {v / 60:.1f}" for k, v in stage_s.items())
        + ")"
    )
    print(
        "reward terms of each stage's last 10 iterations (phases: approach pos/vel, formation form, "
        "hands hand/contact, lift, carry transport/align, put-down putdown):"
    )
    print(f"{'stage':>15} " + " ".join(f"{t:>9}" for t in PHASE_TERMS) + "   success by n")
    for name, p in phases.items():
        succ = ", ".join(f"{k.split('/')[1]} {v:.2f}" for k, v in sorted(p.items()) if k.startswith("success/"))
        print(
            f"{name:>15} " + " ".join(f"{p.get('reward/r_' + t, math.nan):>9.3f}" for t in PHASE_TERMS) + f"   {succ}"
        )
    print(
        "\nevaluation (SR; d: final distance to the goal, m; carried: share of episodes with a transport window, "
        "i.e. the table lifted above 0.86 m and moved 0.2 m, spec 10; length: mean steps):"
    )
    print(f"{'table':>16} {'n':>3} {'episodes':>8} {'SR':>6} {'d':>7} {'carried':>8} {'length':>7}")
    for r in sorted(rows, key=lambda r: (r["team_size"], r["table"])):
        carried = r["episodes_with_window"] / r["episodes"] if r["episodes"] else math.nan
        d = r["distance_mean"] if r["distance_mean"] is not None else math.nan
        length = r["length_mean"] if r["length_mean"] is not None else math.nan
        print(
            f"{r['table']:>16} {r['team_size']:>3} {r['episodes']:>8} {r['success_rate']:>6.3f} {d:>7.3f} "
            f"{carried:>8.3f} {length:>7.1f}"
        )
    sr = {n: pooled(rows, n, SHAPES) for n in TABLE1_SIZES}
    zs = {n: pooled(rows, n, tuple(f"large_{s}" for s in SHAPES)) for n in ZERO_SHOT}
    summary = {
        "seed": args.seed,
        "budget_agent_steps": args.budget_agent_steps,
        "shares": shares,
        "iterations": {st.name: st.cfg.iterations for st in stages},
        "stage_seconds": stage_s,
        "train_seconds": train_s,
        "minutes": minutes,
        "phases": phases,
        "sr_table1": sr,
        "sr_zero_shot": zs,
        "rows": rows,
    }
    (out / "carry.json").write_text(json.dumps(summary, indent=1, default=lambda x: None))
    print(
        f"summary: {out / 'carry.json'}; tables: {out / 'eval_table1' / 'tables.md'}, {out / 'eval_grid' / 'tables.md'}"
    )
    print(
        f"mover carry: SR n=2 {_fmt(sr[2])}, n=4 {_fmt(sr[4])}, n=8 {_fmt(sr[8])}; "
        f"zero-shot 12 {_fmt(zs[12])}, 16 {_fmt(zs[16])}; minutes {minutes:.1f}"
    )
    return 0
