"""Where do trained teams stand round the table? (diagnosis for `bench mover-formation`)

Loads the newest checkpoint of a run folder, runs `--envs` environments of one team size on
one table from spec-3 spawns (8 m circle) with the deterministic policy, and prints at a few
steps each environment's agent angles about the table centre in the TABLE's frame (degrees;
box-table edge midpoints at 0 / 90 / 180 / 270) plus the team-mean r_form.

    .venv/bin/python scripts/pair_angles.py RUN_DIR [--table square] [--team-size 2]
"""

from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--table", default="square", choices=("square", "rectangle", "round"))
    ap.add_argument("--team-size", type=int, default=2)
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--seed", type=int, default=777)
    args = ap.parse_args()

    from _run_policy import sampler_from_run

    from teamhoi.rotations import heading_angle

    cfg, sampler = sampler_from_run(args.run_dir, [args.team_size], args.envs, args.seed, tables=[args.table])
    env = sampler.envs[0]
    marks = {60, 100, 140, 180, 220, cfg.envs.episode_length - 2}
    for t in range(cfg.envs.episode_length - 1):
        actions, _, _, _ = sampler._infer(True)
        step = env.step(np.clip(actions.reshape(args.envs, args.team_size, -1), -1, 1).astype(np.float32))
        sampler._pending = [step]
        if t in marks:
            kin, tab = env._kin, env._table_state
            rel = kin.root_pos[..., :2] - tab.pos[:, None, :2]
            ang = np.degrees(np.arctan2(rel[..., 1], rel[..., 0]) - heading_angle(tab.quat)[:, None]) % 360
            cells = ["/".join(f"{a:3.0f}" for a in sorted(row)) for row in ang]
            print(f"t={t:3d} r_form {np.asarray(step.rewards.r_form).mean():.3f} | " + "  ".join(cells))


if __name__ == "__main__":
    main()
