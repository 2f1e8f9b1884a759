"""`teamhoi bench mover-formation`: does the trainer LEARN? (issue #4 acceptance)

Trains ONE policy with point-mass `mover` bodies on team sizes 2..6 over the three default
tables (preset `mover_formation`, stage-1 rewards: walking + formation matter) for a budget
in agent-steps (`--budget-agent-steps`, default 2.85 M = 173 iterations of 16512: the median
of the 20-minute runs in docs/results/README.md, 164-199 iterations; a budget in samples, so
the figure does not depend on how fast a shared machine runs that day), then evaluates the end-of-episode formation reward r_form (spec 5) of every
(team size, table) with the deterministic policy, also zero-shot at 8 agents, and divides
each by the best achievable r_form of that table and team size (agents 0.3 m outside their
perimeter points, best over the 64 points; recomputed here with the task package's search).

`--trainer single` (default) runs everything in one process (synchronous PPO, spec 8).
`--trainer pipelined` (`teamhoi.train.pipelined`) runs the sampler in a second process that
collects the next batch while the learner updates (max_policy_lag 1; stale samples use the
decoupled PPO objective, `PPOLearner._proximal`): more samples in the same budget, the
figure within seed noise of single (docs/results/README.md).

The evaluated policy is the run's product (`teamhoi.train.core.TrainerCore.trained_weights`):
the snapshot the preset's `shaping.select_best_window` kept, judged on training episodes only
(`teamhoi.train.selection`), else the Polyak average of the iterates, else the last weights.
The final average and the last iterate are evaluated on the same episodes beside it (printed
and in eval.json as `final_average_mean_ratio_by_team_size`, `last_iterate_...`).

The same weights are also evaluated on the same spawns with actions sampled from the policy's
Gaussian (printed and in eval.json as `sampled_mean_ratio_by_team_size`); the pass figure stays
the deterministic one.

Pass criteria (issue #4): min over trained sizes of mean-over-tables ratio >= 0.85, and the
zero-shot-8 ratio >= 0.8. The last line is
`mover formation: min trained X, zero-shot 8 Y`.

Outputs in the run folder: metrics.jsonl / .csv, learning_curves.png (training curves,
incl. end-of-episode r_form per team size), eval.json, formation_ratio.png.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from teamhoi.commands.argtypes import add_overrides_argument
from teamhoi.config import load_config
from teamhoi.evaluation.policy import ModelPolicy
from teamhoi.evaluation.runner import run_group_episodes
from teamhoi.train.logging import TrainLogger
from teamhoi.train.tracking import open_tracker

TRAINED_SIZES = (2, 3, 4, 5, 6)
ZERO_SHOT = 8
# What 20 minutes gave on the 2-core box before the budget was counted in agent-steps: the
# ten runs of docs/results/README.md's table trained 164-199 iterations (2.7-3.3 M agent-steps,
# 16512 per iteration), median 173; 2.85 M is 173 iterations (rounded up), the median run.
DEFAULT_BUDGET_AGENT_STEPS = 2_850_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--budget-agent-steps",
        type=int,
        default=DEFAULT_BUDGET_AGENT_STEPS,
        help="training budget in agent-steps, rounded up to whole iterations (default 2.85 M: "
        "173 iterations, what 20 minutes gave on the 2-core box)",
    )
    parser.add_argument(
        "--minutes",
        type=float,
        default=None,
        help="also stop after this many minutes of wall clock (default: no time limit)",
    )
    parser.add_argument(
        "--advantage-norm",
        choices=("team_size", "global"),
        default="team_size",
        help="advantage normalisation: per team size (spec 8) or global (ablation)",
    )
    parser.add_argument("--output", default=None, help="run folder (default runs/bench_mover_<norm>)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-envs", type=int, default=16, help="evaluation environments per (team size, table)")
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch intra-op threads per process (default: with --trainer single every core this "
        "process may use, i.e. the issue's 2 cores, which shortens the update; with --trainer "
        "pipelined 1 per process, as its two processes use the two cores). Give 1 when two "
        "benchmarks share a 2-core machine",
    )
    parser.add_argument(
        "--trainer",
        choices=("single", "pipelined"),
        default="single",
        help="single (default): everything in one process, synchronous PPO; pipelined: the sampler "
        "in a second process collects the next batch while the learner updates "
        "(max_policy_lag 1, both cores busy; within seed noise of single, measured)",
    )
    parser.add_argument("--max-iterations", type=int, default=None, help="also stop after this many iterations")
    add_overrides_argument(parser, "override a field of the mover_formation preset (repeatable)")


def best_achievable(table: str, team_size: int) -> float:
    """Best r_form for this table and team size (search over the 64 perimeter points, agents
    0.3 m outside their points): the task package's function."""
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    from teamhoi.train.selection import formation_best_of

    return formation_best_of(team_size, table)


def evaluate(cfg, policy_state, team_sizes, num_envs: int, seed: int, deterministic: bool = True) -> list[dict]:
    """The first episode of each of `num_envs` environments per (team size, table) of the run's
    environment settings (spec 3 spawns, seeded as a sampler's), run by the evaluation loop
    (`teamhoi.evaluation.runner.run_group_episodes`: one forward a step for every group). Per group: team_size, table, num_episodes,
    length, `final/<term>` (the reward terms of the episodes' last steps, e.g. `final/r_form`)
    and success. Sampled actions draw the run's exploration noise (`deterministic` False)."""
    # deferred: mujoco, torch: heavy, loaded only where this runs (the module imports without it)
    from teamhoi.rl.exploration import exploration_noise
    from teamhoi.rl.rollout import build_inference_policy, carry_envs, env_seed, group_specs

    groups = group_specs(cfg, list(team_sizes), num_envs)
    envs = carry_envs(cfg, groups, seed)
    model = build_inference_policy(cfg, envs[0].obs_dims, envs[0].action_dim)
    model.load_inference_state_dict(policy_state)
    noise = exploration_noise(cfg.shaping)
    policy = ModelPolicy(model, cfg.envs.body, deterministic, env_seed(seed, 0, 999_983), noise)
    out = []
    for g, results in zip(groups, run_group_episodes(policy, envs, [np.ones(g.num_envs, np.int64) for g in groups])):
        rec = {
            "team_size": g.team_size,
            "table": g.table,
            "num_episodes": len(results),
            "length": float(np.mean([r.metrics.length for r in results])),
        }
        for name in results[0].final_terms:
            rec[f"final/{name}"] = float(np.mean([r.final_terms[name] for r in results]))
        rec["success"] = float(np.mean([bool(r.metrics.success) for r in results]))
        out.append(rec)
    return out


def summarise(results: list[dict], tables: list[str]) -> tuple[list[dict], dict[int, float]]:
    rows, by_n = [], {}
    for r in results:
        best = best_achievable(r["table"], r["team_size"])
        ratio = r["final/r_form"] / best if best > 0 else float("nan")
        rows.append({**r, "best_r_form": best, "ratio": ratio})
    for n in sorted({r["team_size"] for r in rows}):
        vals = [r["ratio"] for r in rows if r["team_size"] == n and r["table"] in tables]
        by_n[n] = float(sum(vals) / len(vals))
    return rows, by_n


def plot_ratios(rows: list[dict], path: Path, title: str) -> None:
    # deferred: matplotlib: heavy, loaded only where this runs (the module imports without it)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tables = sorted({r["table"] for r in rows})
    sizes = sorted({r["team_size"] for r in rows})
    fig, ax = plt.subplots(figsize=(7, 3.8))
    w = 0.8 / len(tables)
    for i, t in enumerate(tables):
        ys = [next((r["ratio"] for r in rows if r["table"] == t and r["team_size"] == n), np.nan) for n in sizes]
        ax.bar(np.arange(len(sizes)) + i * w - 0.4 + w / 2, ys, w, label=t)
    ax.axhline(0.85, color="k", ls="--", lw=1, label="0.85 (trained)")
    ax.axhline(0.80, color="gray", ls=":", lw=1, label="0.80 (zero-shot 8)")
    ax.set_xticks(range(len(sizes)), [f"n={n}" + (" (0-shot)" if n == ZERO_SHOT else "") for n in sizes])
    ax.set_ylabel("end-of-episode r_form / best")
    ax.set_ylim(0, 1.1)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def bench_threads(requested: int | None, trainer: str) -> int:
    """Torch threads per process: `requested`, else every usable core for the single-process
    trainer and 1 for the pipelined one (sampler and learner each hold a core)."""
    if requested is not None:
        if requested < 1:
            raise SystemExit(f"--threads must be >= 1, got {requested}")
        return int(requested)
    if trainer == "pipelined":
        return 1
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


@dataclass
class _Figures:
    """The formation ratios of the trained policy and of the weights compared with it."""

    weights_kind: str  # which weights the run's product is (TrainerCore.trained_weights)
    averaged: bool  # the learner kept a Polyak average of the iterates
    rows: list[dict]  # one per (team size, table), deterministic actions
    by_n: dict[int, float]  # mean ratio over the tables, per team size: the pass figure
    final_by_n: dict[int, float] | None  # the final averaged weights (when a snapshot was selected)
    last_by_n: dict[int, float] | None  # the last iterate's weights (when it is not the product)
    sampled_by_n: dict[int, float]  # the product's weights with sampled actions


def run(args: argparse.Namespace) -> int:
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    import torch

    threads = bench_threads(args.threads, args.trainer)
    torch.set_num_threads(threads)
    out = Path(args.output or f"runs/bench_mover_{args.advantage_norm}")
    cfg = load_config("mover_formation", overrides=_overrides(args, out, threads))
    trainer, train_s = _train(args, cfg, out)
    figures = _evaluate_trained(args, cfg, trainer)
    _print_figures(args, cfg, trainer, train_s, figures)
    _write_eval_json(out / "eval.json", cfg, trainer, train_s, figures)
    plot_ratios(figures.rows, out / "formation_ratio.png", f"mover formation, advantage_norm={cfg.advantage_norm}")
    print(f"learning curves: {out / 'learning_curves.png'}; ratios: {out / 'formation_ratio.png'}")
    by_n = figures.by_n
    min_trained = min(by_n[n] for n in TRAINED_SIZES)
    print(f"mover formation: min trained {min_trained:.3f}, zero-shot 8 {by_n[ZERO_SHOT]:.3f}")
    return 0


def _overrides(args: argparse.Namespace, out: Path, threads: int) -> list[str]:
    """The bench's settings over the mover_formation preset, then the user's --set."""
    return [
        f"advantage_norm={args.advantage_norm}",
        f"seed={args.seed}",
        f"output_dir={out}",
        f"envs.team_sizes={list(TRAINED_SIZES)}",
        f"max_policy_lag={1 if args.trainer == 'pipelined' else 0}",
        # the trainer sets its threads from the config: without this the preset's
        # torch_threads=1 silently overrode --threads
        f"torch_threads={threads}",
    ] + list(args.overrides)


def _train(args: argparse.Namespace, cfg, out: Path):
    """(the closed trainer, its training seconds) after training within the budget."""
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    import torch

    from teamhoi.train.loop import build_trainer, run_iterations, write_config

    if args.budget_agent_steps < 1:
        raise SystemExit(f"--budget-agent-steps must be >= 1, got {args.budget_agent_steps}")
    per_iteration = sum(n * e for n, _, e in cfg.envs.group_envs()) * cfg.ppo.horizon
    max_it = min(-(-args.budget_agent_steps // per_iteration), args.max_iterations or cfg.iterations)
    budget = float(args.minutes) * 60.0 if args.minutes else float("inf")
    write_config(cfg, out)
    # A fresh run folder's history: the logger keeps records up to iteration 0 only.
    logger = TrainLogger(out, max_it, start_iteration=0, tracker=open_tracker(cfg, out))
    t0 = time.perf_counter()
    trainer = build_trainer(cfg, pipelined=args.trainer == "pipelined")
    logger.print(
        f"bench mover-formation: budget {args.budget_agent_steps} agent-steps ({max_it} iterations of "
        f"{per_iteration})" + (f" or {args.minutes} min" if args.minutes else "") + f", trainer {args.trainer} "
        f"(max_policy_lag {cfg.max_policy_lag}), advantage_norm={cfg.advantage_norm}, groups {trainer.groups}, "
        f"threads {torch.get_num_threads()} per process, output {out}"
    )
    try:
        # The training loop of `teamhoi train`, within the time budget: the run's progress for
        # a scheduled learning rate is its share of the budget (or of --max-iterations,
        # whichever is further); the final checkpoint once the budget is spent.
        run_iterations(trainer, logger, out, max_it, cfg.checkpoint_interval, budget_s=budget, started=t0)
        train_s = time.perf_counter() - t0
    finally:
        logger.close(plot=True)
        trainer.close()
    return trainer, train_s


def _evaluate_trained(args: argparse.Namespace, cfg, trainer) -> _Figures:
    """The trained policy's ratios at every size (zero-shot 8 included), and those of the weights
    compared with it, all on the same spawns (same seed)."""
    eval_sizes = list(TRAINED_SIZES) + [ZERO_SHOT]
    seed = cfg.seed + 12345
    averaged = trainer.learner.average is not None
    # The figure is the trained policy's, what a checkpoint's user evaluates: the snapshot
    # `select_best_window` kept (judged on training episodes only, teamhoi.train.selection),
    # else the Polyak average of the iterates when shaping.policy_average_decay > 0, else the
    # last weights.
    weights, weights_kind = trainer.trained_weights()
    rows, by_n = summarise(evaluate(cfg, weights, eval_sizes, args.eval_envs, seed=seed), cfg.envs.tables)
    final_by_n = last_by_n = None
    if weights_kind == "selected" and averaged:
        # The same episodes with the run's final averaged weights, for the comparison.
        _, final_by_n = summarise(
            evaluate(cfg, trainer.learner.evaluation_state_dict(), eval_sizes, args.eval_envs, seed=seed),
            cfg.envs.tables,
        )
    if averaged or weights_kind == "selected":
        # The same episodes (same seed) with the last iterate's weights, for the comparison.
        _, last_by_n = summarise(
            evaluate(cfg, trainer.learner.inference_state_dict(), eval_sizes, args.eval_envs, seed=seed),
            cfg.envs.tables,
        )
    # The same spawns with actions SAMPLED from the evaluated policy's Gaussian (the policy PPO
    # optimised). With the mover preset's large std (log-std -1) the mean action is a different
    # policy, one that can settle where sampling keeps improving the formation (measured,
    # docs/results/README.md), so both figures are reported.
    _, sampled_by_n = summarise(
        evaluate(cfg, weights, eval_sizes, args.eval_envs, seed=seed, deterministic=False), cfg.envs.tables
    )
    return _Figures(weights_kind, averaged, rows, by_n, final_by_n, last_by_n, sampled_by_n)


def _print_figures(args: argparse.Namespace, cfg, trainer, train_s: float, figures: _Figures) -> None:
    selector = trainer.selector
    print(
        f"\ntrained {trainer.iteration_count} iterations, {trainer.samples} agent-steps in {train_s / 60:.1f} min "
        f"(trainer {args.trainer}); evaluation: {args.eval_envs} envs per (n, table), deterministic policy"
        + (f", weights averaged over iterations (decay {cfg.shaping.policy_average_decay})" if figures.averaged else "")
        + (
            f"; selected snapshot of iteration {selector.best_iteration} (training-window score "
            f"{selector.best_score:.3f}, window {selector.window})"
            if figures.weights_kind == "selected"
            else ""
        )
    )
    print(f"{'n':>3} {'table':>10} {'r_form_end':>10} {'best':>6} {'ratio':>6} {'episodes':>8}")
    for r in figures.rows:
        print(
            f"{r['team_size']:>3} {r['table']:>10} {r['final/r_form']:>10.3f} {r['best_r_form']:>6.3f} "
            f"{r['ratio']:>6.3f} {r['num_episodes']:>8}"
        )
    print("mean ratio over tables: " + ", ".join(f"n={n}: {v:.3f}" for n, v in figures.by_n.items()))
    if figures.final_by_n is not None:
        final_by_n = figures.final_by_n
        print(
            "final averaged weights instead (same episodes): "
            + ", ".join(f"n={n}: {v:.3f}" for n, v in final_by_n.items())
            + f" | min trained {min(final_by_n[n] for n in TRAINED_SIZES):.3f}"
        )
    if figures.last_by_n is not None:
        print(
            "last iterate's weights instead (same episodes): "
            + ", ".join(f"n={n}: {v:.3f}" for n, v in figures.last_by_n.items())
        )
    print(
        "sampled actions instead (the policy as trained, same spawns): "
        + ", ".join(f"n={n}: {v:.3f}" for n, v in figures.sampled_by_n.items())
    )


def _write_eval_json(path: Path, cfg, trainer, train_s: float, figures: _Figures) -> None:
    selector = trainer.selector
    with open(path, "w") as fh:
        json.dump(
            {
                "rows": figures.rows,
                "mean_ratio_by_team_size": figures.by_n,
                "iterations": trainer.iteration_count,
                "samples": trainer.samples,
                "train_seconds": train_s,
                "advantage_norm": cfg.advantage_norm,
                "policy_average_decay": cfg.shaping.policy_average_decay,
                "weights": figures.weights_kind,
                "select_best_window": cfg.shaping.select_best_window,
                "selected_iteration": selector.best_iteration if selector is not None else None,
                "selected_score": selector.best_score if selector is not None else None,
                "final_average_mean_ratio_by_team_size": figures.final_by_n,
                "last_iterate_mean_ratio_by_team_size": figures.last_by_n,
                "sampled_mean_ratio_by_team_size": figures.sampled_by_n,
            },
            fh,
            indent=1,
        )
