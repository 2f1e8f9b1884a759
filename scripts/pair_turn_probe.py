"""Is a trained pair stuck where it stands? (diagnosis for `bench mover-formation`, n = 2)

Loads the newest checkpoint of a run folder and runs `--envs` two-agent environments on one
box table from spec-3 spawns with the deterministic policy, three times:
- `none`: the policy alone;
- `joint`: from step `--from-step` on, BOTH agents get an extra tangential velocity of
  `--speed` m/s towards their nearest edge midpoint (the n = 2 optimum of r_cov on the
  square), added to the policy's action in each agent's heading frame;
- `solo`: the same push for agent 0 only.
It prints end-of-episode r_form / best for each. `joint` >> `none` means a better formation is
one simple move away; `solo` ~ `joint` means the partner follows (it keeps the pair
opposite), so a single agent's exploration already sees the gain.

    .venv/bin/python scripts/pair_turn_probe.py RUN_DIR [--table square] [--speed 0.4]
"""

from __future__ import annotations

import argparse

import numpy as np

MAX_SPEED = 2.5  # m/s per action unit (teamhoi.sim.mover.MAX_SPEED)


def run(run_dir: str, table: str, mode: str, envs: int, seed: int, speed: float, from_step: int) -> float:
    from _run_policy import sampler_from_run

    from teamhoi.commands.bench_mover import best_achievable
    from teamhoi.rotations import heading_angle

    cfg, sampler = sampler_from_run(run_dir, [2], envs, seed, tables=[table])
    sampler._pending = [env.reset() for env in sampler.envs]  # every episode starts at step 0
    (env,) = sampler.envs
    last = None
    for t in range(cfg.envs.episode_length - 1):  # the step before the truncation's auto-reset
        actions, _, _, _ = sampler._infer(True)
        act = np.clip(actions.reshape(envs, 2, -1), -1, 1).astype(np.float64)
        if mode != "none" and t >= from_step:
            kin, tab = env._kin, env._table_state
            rel = kin.root_pos[..., :2] - tab.pos[:, None, :2]
            table_yaw = heading_angle(tab.quat)[:, None]
            ang = np.arctan2(rel[..., 1], rel[..., 0]) - table_yaw
            quarter = np.pi / 2
            off = (ang + quarter / 2) % quarter - quarter / 2  # from the nearest edge midpoint
            world_ang = ang + table_yaw
            tangent = np.stack([-np.sin(world_ang), np.cos(world_ang)], -1)  # counter-clockwise
            v = -np.sign(off)[..., None] * tangent * speed * (np.abs(off) > np.radians(3))[..., None]
            if mode == "solo":
                v[:, 1] = 0.0
            yaw = heading_angle(kin.root_quat)
            c, s = np.cos(-yaw), np.sin(-yaw)
            act[..., 0] += (c * v[..., 0] - s * v[..., 1]) / MAX_SPEED
            act[..., 1] += (s * v[..., 0] + c * v[..., 1]) / MAX_SPEED
        last = env.step(np.clip(act, -1, 1).astype(np.float32))
        sampler._pending = [last]
    return float(np.asarray(last.rewards.r_form).mean()) / best_achievable(table, 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--table", default="square", choices=("square", "rectangle"))
    ap.add_argument("--envs", type=int, default=32)
    ap.add_argument("--seed", type=int, default=99)
    ap.add_argument("--speed", type=float, default=0.4, help="m/s of the tangential push")
    ap.add_argument("--from-step", type=int, default=120)
    args = ap.parse_args()
    for mode in ("none", "joint", "solo"):
        r = run(args.run_dir, args.table, mode, args.envs, args.seed, args.speed, args.from_step)
        print(f"{args.run_dir} {args.table} n=2 {mode:5s}: end-of-episode r_form / best {r:.3f}")


if __name__ == "__main__":
    main()
