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

`--baseline coohoi` also trains spec 11's CooHOI*-2, -4 and -8 on movers (curricula
`mover_coohoi_star_<n>`: the same three stages, stage 1 a single agent with frictionless legs
and half the table mass, then team size n only), EACH on the same agent-step budget and stage
shares as TeamHOI's one model (so the baseline costs three times TeamHOI's training), and
evaluates each on the same cells, episodes and seeds (the shards' seeds depend on the seed,
cell and shard only, teamhoi.evaluation.shards). `--no-formation` adds the paper's ablation,
TeamHOI's curriculum without the formation reward (`envs.reward_weights.form=0` in every
stage). The comparison (`comparison.md`, printed before the last line) has Table 1's shape:
one row per model, SR at n = 2, 4, 8 (normal tables, shapes pooled) with the 95% Wilson
interval, and zero-shot 12 and 16; beside it the paper's humanoid figures (spec 12).
`--resume` continues an interrupted bench: stages whose folder holds their final checkpoint
are not trained again (an interrupted one is resumed) and finished evaluation shards are
taken from disk, so `--resume --baseline coohoi` on a finished TeamHOI bench trains and
evaluates the baselines only.

Outputs under --output: one run folder per stage (metrics, learning curves, checkpoints),
eval_table1/ and eval_grid/ (tables.md / tables.json / results.json of `teamhoi eval`),
carry.json (the summary), comparison.md; each baseline and the ablation in its own folder
(coohoi_star_<n>/, no_formation/) with the same layout.
`teamhoi bench mover-carry-report RUN` turns a finished folder into docs/results/
(teamhoi.bench.carry_report).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from teamhoi.bench.mover import bench_threads
from teamhoi.commands import eval as eval_cmd
from teamhoi.commands.argtypes import add_overrides_argument

# 8 M agent-steps: about 55 minutes of training on the 2-core box at the mover_formation
# preset's ~2,400 agent-steps/s (16512 per iteration, ~6.9 s each: docs/results/README.md);
# the evaluation grid takes most of the rest of the 90 minutes (a 10 M budget was
# estimated at 100-110 minutes in all).
DEFAULT_BUDGET = 8_000_000
# Shares of the budget per stage. In the second tuning run (0.4, 0.3, 0.3 of 8 M) stage 1's
# terms stood still after its first ~1 M agent-steps (r_form 0.72-0.76, r_hand 0.19), while
# stage 2's r_hand, r_contact and r_lift still rose at its end and fine-tune's too
# (docs/results/mover_carry.md, its curves): the lift and the carry are learnt in the two
# stages that see them, so they get 0.4 each.
DEFAULT_SHARES = (0.2, 0.4, 0.4)
TABLE1_SIZES = (2, 4, 8)
SHAPES = ("square", "rectangle", "round")
ZERO_SHOT = (12, 16)
# Reward terms printed per stage, in the order of the task's phases (spec 5).
PHASE_TERMS = ("pos", "vel", "form", "hand", "contact", "lift", "transport", "align", "putdown")
# (the sampler logs each as reward/r_<term>)
BASELINES = ("coohoi",)
# The paper's ablation "w/o formation reward": r_form's weight 0 in every stage (spec 5 / 9).
NO_FORMATION = ("envs.reward_weights.form=0",)
TEAMHOI = "TeamHOI"


@dataclass(frozen=True)
class Model:
    """One trained policy of the comparison: its row label, curriculum
    (teamhoi.train.curriculum.CURRICULA), folder and overrides on top of the run's."""

    label: str
    curriculum: str
    folder: Path
    overrides: tuple[str, ...] = ()


def models(out: Path, baseline: str | None, no_formation: bool) -> list[Model]:
    """TeamHOI's model (its stages directly under `out`), then the chosen baseline's and the ablation."""
    from teamhoi.config import COOHOI_TEAM_SIZES

    ms = [Model(TEAMHOI, "mover", out)]
    if baseline == "coohoi":
        ms += [Model(f"CooHOI*-{n}", f"mover_coohoi_star_{n}", out / f"coohoi_star_{n}") for n in COOHOI_TEAM_SIZES]
    if no_formation:
        ms.append(Model("TeamHOI w/o r_form", "mover", out / "no_formation", NO_FORMATION))
    return ms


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
        "--baseline",
        choices=BASELINES,
        default=None,
        help="also train and evaluate spec 11's CooHOI*-2, -4 and -8 on movers, each on the same budget "
        "(Table 1: one model per team size against TeamHOI's one model)",
    )
    parser.add_argument(
        "--no-formation",
        action="store_true",
        help="also train and evaluate TeamHOI without the formation reward (the paper's ablation; "
        "envs.reward_weights.form=0 in every stage)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the bench in --output: finished stages are not trained again, the interrupted one is "
        "resumed, finished evaluation shards are read back",
    )
    add_overrides_argument(
        parser, "override a field of every stage's preset (repeatable), e.g. envs.agents_per_group=8"
    )


def _shares(text: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        vals = []
    if len(vals) != 3 or min(vals) <= 0:
        raise SystemExit(
            f"teamhoi bench mover-carry: --stage-shares must be three positive numbers, e.g. 0.2,0.4,0.4; got {text!r}"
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
    """`teamhoi eval --tables paper` on these cells; its result rows (one per table and size).
    The seed is the bench's for every model, so every model plays the same episodes. Mean
    actions (`--deterministic`): the reference evaluates with its rl_games player, whose
    default is the mean action (`determenistic` True; its configs set no player section),
    and the spec (10) is silent; a sampled evaluation adds the training std to every action
    against the 0.03 m success and 0.04 m contact (docs/results/README.md, "exploration noise
    against the contact tolerance")."""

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
        "--resume" if args.resume else "--force",
        "--json",
        str(out / "results.json"),
        "--no-progress",
        "--deterministic",
    ]
    rc = eval_cmd.run(parser.parse_args(argv))
    if rc != 0:
        raise SystemExit(f"teamhoi bench mover-carry: the evaluation of {cells} failed (exit {rc})")
    return json.loads((out / "results.json").read_text())["results"]


def pooled_counts(rows: list[dict], n: int, tables) -> tuple[int, int]:
    """(successes, episodes) at n agents pooled over `tables`."""
    sel = [r for r in rows if r["team_size"] == n and r["table"] in tables]
    return round(sum(r["success_rate"] * r["episodes"] for r in sel)), sum(r["episodes"] for r in sel)


def pooled(rows: list[dict], n: int, tables) -> float:
    """Success rate at n agents pooled over `tables` (successes / episodes), nan if none."""
    succ, eps = pooled_counts(rows, n, tables)
    return succ / eps if eps else math.nan


LARGE = tuple(f"large_{s}" for s in SHAPES)
# The comparison's columns: (heading, team size, tables pooled, (paper table, condition) of the
# paper's figure): Table 1's normal tables at 2, 4, 8, and zero-shot 12 and 16 on Table 4's large ones.
COMPARISON_COLUMNS: tuple[tuple[str, int, tuple[str, ...], tuple[int, str]], ...] = (
    *((f"n={n}", n, SHAPES, (1, "normal")) for n in TABLE1_SIZES),
    *((f"zero-shot {n}", n, LARGE, (4, "large")) for n in ZERO_SHOT),
)


def sr_cell(rows: list[dict], n: int, tables) -> str:
    """'SR % [lo, hi] (episodes)' pooled over `tables` (95% Wilson interval), or '-' if none ran."""
    from teamhoi.evaluation.runner import wilson_interval

    succ, eps = pooled_counts(rows, n, tables)
    if not eps:
        return "-"
    lo, hi = wilson_interval(succ, eps)
    return f"{100 * succ / eps:.1f} [{100 * lo:.0f}, {100 * hi:.0f}] ({eps})"


def paper_method(label: str) -> str | None:
    """The paper's method whose figures go beside this model ('TeamHOI', 'CooHOI*-4'); the
    ablation has none in spec 12."""
    return label if label == TEAMHOI or label.startswith("CooHOI*-") else None


def comparison_markdown(entries: list[dict[str, Any]], body: str = "mover") -> str:
    """Table 1's shape: a row per model of this run ({label, rows}), then the paper's rows of the
    same methods (spec 12, humanoids; `n.r.` where the paper reports none)."""
    from teamhoi.evaluation.grid import paper_source, reported

    head = "| model | " + " | ".join(c[0] for c in COMPARISON_COLUMNS) + " |"
    lines = [head, "|" + " --- |" * (len(COMPARISON_COLUMNS) + 1)]
    for e in entries:
        cells = [sr_cell(e["rows"], n, tables) for _, n, tables, _ in COMPARISON_COLUMNS]
        lines.append(f"| {e['label']} ({body}, this run) | " + " | ".join(cells) + " |")
    for e in entries:
        method = paper_method(e["label"])
        if method is None:
            continue
        figs = [reported(t, method, cond, n).get("success_rate") for _, n, _, (t, cond) in COMPARISON_COLUMNS]
        lines.append(
            f"| {method} (humanoid, paper) | " + " | ".join("n.r." if v is None else f"{v:.1f}" for v in figs) + " |"
        )
    lines.append("")
    lines.append(
        f"SR in %, [95% Wilson interval] (episodes); n=2/4/8: normal tables, the three shapes pooled (Table 1); "
        f"zero-shot: Table 4's large tables. This run's bodies: {body}s; the paper's rows are its humanoid "
        f"figures ({paper_source()}), a reference for the shape of the result, not the same task."
    )
    return "\n".join(lines) + "\n"


def model_entries(doc: dict[str, Any]) -> list[dict[str, Any]]:
    """Every model of a carry.json: TeamHOI's summary (its top level; label added for a
    summary written before the baselines existed), then the others."""
    return [{"label": TEAMHOI, **doc}] + list(doc.get("others", []))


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


def refuse_held_output(ms: list[Model]) -> None:
    """A run is never overwritten (as `teamhoi train`): without --resume, a stage folder that
    holds a run stops the bench before anything is trained."""
    from teamhoi.train.curriculum import CURRICULA
    from teamhoi.train.run_folder import run_contents

    for m in ms:
        for stage in CURRICULA[m.curriculum]:
            held = run_contents(m.folder / stage)
            if held:
                raise SystemExit(
                    f"teamhoi bench mover-carry: {m.folder / stage} already holds a run ({', '.join(held[:2])}); "
                    "pass --resume to continue that bench (finished stages are kept), or choose another --output"
                )


def train_model(model: Model, base: list[str], args: argparse.Namespace, shares: list[float]) -> dict[str, Any]:
    """Train one model's curriculum within the budget (finished stages skipped with --resume);
    {iterations, stage_seconds, final, phases} or {"rc"} when a stage stopped."""
    from teamhoi.train.curriculum import plan
    from teamhoi.train.loop import train_local

    overrides = base + list(model.overrides)
    cfgs = [st.cfg for st in plan(model.curriculum, str(model.folder), overrides)]
    iterations = stage_iterations(cfgs, args.budget_agent_steps, shares)
    stages = plan(model.curriculum, str(model.folder), overrides, iterations=iterations)
    todo = {
        st.name: st
        for st in plan(model.curriculum, str(model.folder), overrides, iterations=iterations, resume=args.resume)
    }
    print(
        f"bench mover-carry: {model.label} (curriculum {model.curriculum}"
        + (f", {' '.join(model.overrides)}" if model.overrides else "")
        + "): "
        + ", ".join(
            f"{st.name} {st.cfg.iterations} it x {agent_steps_per_iteration(st.cfg)} agent-steps"
            + ("" if st.name in todo else " (finished)")
            for st in stages
        ),
        flush=True,
    )
    stage_s = {}
    for name, st in todo.items():
        ts = time.perf_counter()
        rc = train_local(st.cfg, argparse.Namespace(resume=st.resume))
        stage_s[name] = time.perf_counter() - ts
        if rc != 0:
            print(f"bench mover-carry: {model.label}: stage {name} stopped (exit {rc})")
            return {"rc": rc}
    return {
        "iterations": {st.name: st.cfg.iterations for st in stages},
        "stage_seconds": stage_s,
        "final": Path(stages[-1].cfg.output_dir),
        "phases": {st.name: stage_phase_summary(Path(st.cfg.output_dir)) for st in stages},
    }


def evaluate_model(
    model: Model, final: Path, sizes: list[int] | None, args: argparse.Namespace, threads: int
) -> list[dict]:
    """The grid's rows of one model: the Table 1 cells with --table1-episodes, the rest with
    --episodes, each evaluation in the model's folder."""
    table1, others = eval_cells(sizes)
    rows = []
    if table1:
        rows += run_eval(final, table1, args.table1_episodes, model.folder / "eval_table1", args, threads)
    if others:
        rows += run_eval(final, others, args.episodes, model.folder / "eval_grid", args, threads)
    return rows


def print_model(label: str, phases: dict[str, dict], rows: list[dict]) -> None:
    """The reward terms per stage and the evaluated cells of one model."""
    print(
        f"\n{label}: reward terms of each stage's last 10 iterations (phases: approach pos/vel, formation form, "
        "hands hand/contact, lift, carry transport/align, put-down putdown):"
    )
    print(f"{'stage':>28} " + " ".join(f"{t:>9}" for t in PHASE_TERMS) + "   success by n")
    for name, p in phases.items():
        succ = ", ".join(f"{k.split('/')[1]} {v:.2f}" for k, v in sorted(p.items()) if k.startswith("success/"))
        print(
            f"{name:>28} " + " ".join(f"{p.get('reward/r_' + t, math.nan):>9.3f}" for t in PHASE_TERMS) + f"   {succ}"
        )
    print(
        f"\n{label}: evaluation (SR; d: final distance to the goal, m; carried: share of episodes with a transport "
        "window, i.e. the table lifted above 0.86 m and moved 0.2 m, spec 10; length: mean steps):"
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


def run(args: argparse.Namespace) -> int:
    import torch

    if args.budget_agent_steps < 1 or args.table1_episodes < 1 or args.episodes < 1:
        raise SystemExit(
            "teamhoi bench mover-carry: --budget-agent-steps, --table1-episodes and --episodes must be >= 1"
        )
    shares = _shares(args.stage_shares)
    sizes = None if args.eval_sizes is None else [int(x) for x in args.eval_sizes.split(",") if x.strip()]
    threads = bench_threads(args.threads, "single")
    torch.set_num_threads(threads)
    out = Path(args.output or f"runs/bench_mover_carry_s{args.seed}")
    base = [f"seed={args.seed}", f"torch_threads={threads}"] + list(args.overrides)
    ms = models(out, args.baseline, args.no_formation)
    if not args.resume:
        refuse_held_output(ms)
    print(
        f"bench mover-carry: budget {args.budget_agent_steps} agent-steps per model, shares "
        + "/".join(f"{s:.2f}" for s in shares)
        + f", models {', '.join(m.label for m in ms)}, threads {threads}, output {out}",
        flush=True,
    )
    t0 = time.perf_counter()
    trained = []
    for m in ms:
        got = train_model(m, base, args, shares)
        if "rc" in got:
            return int(got["rc"])
        trained.append(got)
    train_s = time.perf_counter() - t0
    entries = []
    for m, got in zip(ms, trained):
        rows = evaluate_model(m, got["final"], sizes, args, threads)
        entries.append(
            {
                "label": m.label,
                "curriculum": m.curriculum,
                "folder": str(m.folder),
                "overrides": list(m.overrides),
                "iterations": got["iterations"],
                "stage_seconds": got["stage_seconds"],
                "final": str(got["final"]),
                "phases": got["phases"],
                "rows": rows,
                "sr_table1": {n: pooled(rows, n, SHAPES) for n in TABLE1_SIZES},
                "sr_zero_shot": {n: pooled(rows, n, LARGE) for n in ZERO_SHOT},
            }
        )
    minutes = (time.perf_counter() - t0) / 60.0

    print(
        f"\ntrained {', '.join(m.label for m in ms)} in {train_s / 60:.1f} min ("
        + ", ".join(f"{k} {v / 60:.1f}" for e in entries for k, v in e["stage_seconds"].items())
        + ")"
    )
    for e in entries:
        print_model(e["label"], e["phases"], e["rows"])
    teamhoi, others = entries[0], entries[1:]
    summary = {
        "seed": args.seed,
        "budget_agent_steps": args.budget_agent_steps,
        "shares": shares,
        "train_seconds": train_s,
        "minutes": minutes,
        **teamhoi,
        "others": others,
    }
    (out / "carry.json").write_text(json.dumps(summary, indent=1, default=lambda x: None))
    table = comparison_markdown(entries)
    (out / "comparison.md").write_text(table)
    print("\n" + table)
    print(
        f"summary: {out / 'carry.json'}, {out / 'comparison.md'}; tables: {out / 'eval_table1' / 'tables.md'}, "
        f"{out / 'eval_grid' / 'tables.md'}"
    )
    sr, zs = teamhoi["sr_table1"], teamhoi["sr_zero_shot"]
    print(
        f"mover carry: SR n=2 {_fmt(sr[2])}, n=4 {_fmt(sr[4])}, n=8 {_fmt(sr[8])}; "
        f"zero-shot 12 {_fmt(zs[12])}, 16 {_fmt(zs[16])}; minutes {minutes:.1f}"
    )
    return 0
