"""Re-run the evaluation of `teamhoi bench mover-formation` on a finished run folder, with more
episodes or other seeds (the bench's figure is a mean over 16 episodes per (team size,
table) by default; this measures how much of a difference between runs is evaluation noise).

Uses the bench's own evaluation and scoring (`evaluate`, `summarise`), the run's newest
checkpoint and its trained weights (the selected snapshot when the run kept one, else the average of the
iterates when kept, else the last weights; `--weights` picks).

    .venv/bin/python scripts/reevaluate_mover_run.py RUN_DIR [--eval-envs 64] [--seeds 0,1]
        [--stochastic [--log-std X]]
"""

from __future__ import annotations

import argparse
import json


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--eval-envs", type=int, default=64, help="episodes per (team size, table) (default 64)")
    ap.add_argument("--seeds", default="0", help="comma-separated evaluation seeds (default 0)")
    ap.add_argument("--weights", choices=["trained", "average", "last"], default="trained",
                    help="trained (default: the selected snapshot, else the average, else the last weights), "
                         "average, or last")
    ap.add_argument("--stochastic", action="store_true",
                    help="sample actions from the policy's Gaussian (as in training) instead of its mean")
    ap.add_argument("--log-std", type=float, default=None,
                    help="with --stochastic: sample with this log-std instead of the weights' own")
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args()

    import torch

    from teamhoi.commands.bench_mover import TRAINED_SIZES, ZERO_SHOT, evaluate, summarise
    from teamhoi.config import TrainConfig
    from teamhoi.train.checkpoint import evaluation_weights, load_latest

    torch.set_num_threads(1)
    state = load_latest(args.run_dir)
    if state is None:
        raise SystemExit(f"no checkpoint in {args.run_dir}")
    cfg = TrainConfig.from_dict(state["config"])
    weights, kind = evaluation_weights(state, args.weights)
    if args.log_std is not None:
        if not args.stochastic:
            raise SystemExit("--log-std needs --stochastic (the mean action has no std)")
        weights = dict(weights, action_log_std=torch.tensor(float(args.log_std)))
    label = f"{kind} weights" + (", stochastic" if args.stochastic else "")
    if args.log_std is not None:
        label += f", log-std {args.log_std:g}"

    out = []
    for seed in (int(s) for s in args.seeds.split(",")):
        rows, by_n = summarise(evaluate(cfg, weights, list(TRAINED_SIZES) + [ZERO_SHOT], args.eval_envs, seed=seed,
                                        deterministic=not args.stochastic),
                               cfg.envs.tables)
        min_trained = min(by_n[n] for n in TRAINED_SIZES)
        print(f"{args.run_dir} ({label}, {args.eval_envs} episodes per (n, table), eval seed {seed}): "
              + ", ".join(f"n={n}: {v:.3f}" for n, v in by_n.items())
              + f" | min trained {min_trained:.3f}, zero-shot 8 {by_n[ZERO_SHOT]:.3f}")
        out.append({"seed": seed, "eval_envs": args.eval_envs, "weights": label, "mean_ratio_by_team_size": by_n,
                    "min_trained": min_trained})
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
