"""Shared by the diagnosis scripts: a Sampler driven by a run folder's newest checkpoint."""

from __future__ import annotations


def sampler_from_run(run_dir: str, team_sizes: list[int], num_envs: int, seed: int,
                     tables: list[str] | None = None):  # fmt: skip
    """(cfg, sampler): the run's config (tables overridden if given) and an evaluation Sampler
    from spec-3 spawns (8 m circle) holding the checkpoint's policy."""
    import torch

    from teamhoi.config import TrainConfig
    from teamhoi.rl.rollout import Sampler, build_actor_critic
    from teamhoi.task.env import SPAWN_RADIUS
    from teamhoi.train.checkpoint import evaluation_weights, load_latest

    torch.set_num_threads(1)
    state = load_latest(run_dir)
    if state is None:
        raise SystemExit(f"no checkpoint in {run_dir}")
    cfg = TrainConfig.from_dict(state["config"])
    if tables is not None:
        cfg.envs.tables = list(tables)
    # Every environment starts its episode at t = 0, as in the benchmark's evaluation: with the
    # training sampler's staggered first episodes some would reset mid-print (fresh spawns).
    cfg.envs.stagger_episodes = False
    sampler = Sampler(cfg, team_sizes=list(team_sizes), num_envs=num_envs, seed=seed,
                      spawn_radius=(SPAWN_RADIUS, SPAWN_RADIUS))
    model = build_actor_critic(cfg, sampler.obs_dims.proprio, sampler.action_dim)
    # The run's trained weights (selected snapshot, else averaged, else last), as
    # `bench mover-formation` and `teamhoi eval`.
    weights, kind = evaluation_weights(state)
    print(f"{run_dir}: using the checkpoint's {kind} weights")
    model.load_state_dict(weights)
    sampler.set_policy(model.inference_state_dict(), 0)
    return cfg, sampler
