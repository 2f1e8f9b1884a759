"""Does a trained team hold its formation? (diagnosis for `bench mover-formation`)

Loads the newest checkpoint of a run folder and runs `--envs` environments per (team size,
table) from spec-3 spawns (8 m circle), then prints per team size:
- r_form / best (mean over the tables) at several steps of the episode, so a formation that
  is reached and then lost shows as a peak before the last step, the one the bench scores;
- the median |mean angle change| of the team about the table centre, in the TABLE's frame,
  over the 60 steps before the last one (degrees): a team that stands still scores ~0, one that orbits the
  table in formation scores tens of degrees.

    .venv/bin/python scripts/formation_over_time.py RUN_DIR [--stochastic] [--team-sizes 2,3,4,5,6]
"""

from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--team-sizes", default="2,3,4,5,6")
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--seed", type=int, default=4242)
    ap.add_argument("--stochastic", action="store_true", help="sample actions (default: the policy mean)")
    args = ap.parse_args()

    from _run_policy import sampler_from_run

    from teamhoi.commands.bench_mover import best_achievable
    from teamhoi.rotations import heading_angle

    sizes = [int(x) for x in args.team_sizes.split(",")]
    cfg, sampler = sampler_from_run(args.run_dir, sizes, args.envs, args.seed)
    sampler._pending = [env.reset() for env in sampler.envs]
    length = cfg.envs.episode_length
    marks = sorted({min(100, length - 1), int(0.6 * length), int(0.75 * length), int(0.9 * length), length - 1})
    # The last step truncates and auto-resets (the env then holds the new spawn), so angles are
    # read at the step before it.
    window_end = length - 2
    window_start = max(0, window_end - 60)
    ratio: dict[tuple[int, int], list[float]] = {}
    start_angle: dict[int, np.ndarray] = {}
    rotation: dict[int, list[float]] = {}
    for t in range(length):
        actions, _, _, spans = sampler._infer(not args.stochastic)
        steps = []
        for gi, (g, env, (a, b)) in enumerate(zip(sampler.groups, sampler.envs, spans)):
            act = np.clip(actions[a:b].reshape(g.num_envs, g.team_size, -1), -1, 1).astype(np.float32)
            step = env.step(act)
            steps.append(step)
            if t in marks:
                r = float(np.asarray(step.rewards.r_form).mean()) / best_achievable(g.table, g.team_size)
                ratio.setdefault((g.team_size, t), []).append(r)
            if t in (window_start, window_end):
                kin, tab = env._kin, env._table_state
                rel = kin.root_pos[..., :2] - tab.pos[:, None, :2]
                ang = np.arctan2(rel[..., 1], rel[..., 0]) - heading_angle(tab.quat)[:, None]
                if t == window_start:
                    start_angle[gi] = ang
                else:
                    d = (ang - start_angle[gi] + np.pi) % (2 * np.pi) - np.pi
                    rotation.setdefault(g.team_size, []).append(float(np.degrees(np.median(np.abs(d.mean(1))))))
        sampler._pending = steps
    mode = "stochastic" if args.stochastic else "deterministic"
    print(f"{args.run_dir} ({mode}; r_form / best, mean over {', '.join(cfg.envs.tables)})")
    for n in sizes:
        cells = " ".join(f"t{t}: {np.mean(ratio[(n, t)]):.3f}" for t in marks)
        print(f"n={n}: {cells} | team rotation over the last 60 steps: {np.mean(rotation[n]):.1f} deg")


if __name__ == "__main__":
    main()
