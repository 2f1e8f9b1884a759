"""EnvConfig validation: bad values raise errors naming the field and the allowed values."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from teamhoi.schema import ConfigError
from teamhoi.task.env import EnvConfig


def _cfg(**kw):
    base = dict(team_size=2, table="round", stage="stage1", num_envs=1)
    base.update(kw)
    return EnvConfig(**base)


@pytest.mark.parametrize(
    "kw, pattern",
    [
        (dict(team_size=0), r"EnvConfig.team_size: 0 is out of range; allowed range \[1, 16\]"),
        (dict(team_size=17), r"EnvConfig.team_size: 17 is out of range; allowed range \[1, 16\]"),
        (dict(team_size=2.0), r"EnvConfig.team_size"),
        (
            dict(table="kitchen"),
            r"EnvConfig.table: 'kitchen' is not allowed; allowed values .*rectangle.*round.*square",
        ),
        (
            dict(stage="stage3"),
            r"EnvConfig.stage: 'stage3' is not allowed; allowed values: 'stage1', 'stage2', 'finetune'",
        ),
        (dict(num_envs=0), r"EnvConfig.num_envs: 0 is out of range"),
        (dict(body="robot"), r"EnvConfig.body: 'robot' is not allowed; allowed values: 'humanoid', 'mover'"),
        (dict(episode_length=2), r"EnvConfig.episode_length: 2 is out of range"),
        (dict(seed="x"), r"EnvConfig.seed: expected int, got 'x'"),
    ],
)
def test_bad_values_raise_clear_errors(kw, pattern):
    with pytest.raises(ValueError, match=pattern):
        _cfg(**kw)


def test_episode_length_defaults_per_stage():
    assert _cfg(stage="stage1").resolved_episode_length == 400
    assert _cfg(stage="stage2").resolved_episode_length == 600
    assert _cfg(stage="finetune").resolved_episode_length == 600
    assert _cfg(episode_length=50).resolved_episode_length == 50


def test_spawns_lie_on_the_spec3_circle():
    """Every reset spawns the agents on spec 3's 8 m circle about the table, at least 0.4 m apart."""
    import numpy as np

    from teamhoi.task.env import SPAWN_MIN_SEPARATION, SPAWN_RADIUS, CarryEnv, EnvConfig, sample_spawn_positions

    rng = np.random.default_rng(0)
    xy = sample_spawn_positions(rng, 4)
    np.testing.assert_allclose(np.linalg.norm(xy, axis=-1), SPAWN_RADIUS)
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(4) * 1e9
    assert d.min() >= SPAWN_MIN_SEPARATION
    env = CarryEnv(EnvConfig(team_size=2, table="square", stage="stage1", num_envs=3, body="mover"))
    env.reset()
    r = np.linalg.norm(env.state.agents.root_pos[..., :2], axis=-1)
    np.testing.assert_allclose(r, SPAWN_RADIUS, atol=1e-5)


def test_every_shared_setting_reaches_each_group_environment():
    """EnvGroupsConfig and EnvConfig extend one EnvSettings: each of its fields, set to a
    non-default value in the run config, arrives unchanged in every group's EnvConfig."""

    from teamhoi.config import load_config
    from teamhoi.task.env_config import EnvSettings

    cfg = load_config(
        "smoke",
        overrides=[
            "envs.stage=stage2",
            "envs.episode_length=77",
            "envs.table_mass_scale=0.5",
            "envs.table_leg_friction=0.0",
            "envs.fall_grace_steps=3",
        ],
    )
    env = cfg.envs.env_config(2, "square", 4, seed=11)
    for f in dataclasses.fields(EnvSettings):
        assert getattr(env, f.name) == getattr(cfg.envs, f.name), f.name
    assert (env.team_size, env.table, env.num_envs, env.seed) == (2, "square", 4, 11)
    assert cfg.envs.env_config(2, "square", 4, seed=11, episode_length=9).episode_length == 9


def test_the_table_height_grace_reaches_the_environments_from_the_shaping_section():
    """`shaping.grace_table_height` (not in the method, so not an `envs` key) is what every
    group's CarryEnv of a run gets as EnvConfig.grace_table_height."""
    from teamhoi.config import load_config
    from teamhoi.rl.rollout import carry_envs, group_specs

    for overrides, grace in (([], True), (["shaping.grace_table_height=false"], False)):
        cfg = load_config("mover_formation", overrides=overrides)
        (env,) = carry_envs(cfg, group_specs(cfg, num_envs=1)[:1], base_seed=0)
        assert env.cfg.grace_table_height is grace
    assert load_config("smoke").envs.env_config(2, "square", 4, seed=0).grace_table_height is False


def test_the_goal_distance_curriculum_reaches_the_training_environments_and_not_the_evaluation():
    """`shaping.goal_distance_range` (not in the method) is the training environments' goal draw:
    the mover stages that pay the carry draw nearer goals (MOVER_STAGE_GOAL_DISTANCE), every
    other preset and the evaluation's environments keep spec 3's 3..10 m."""
    from teamhoi.config import MOVER_STAGE_GOAL_DISTANCE, load_config
    from teamhoi.evaluation.runner import EvalSettings, make_env
    from teamhoi.rl.rollout import carry_envs, group_specs

    assert MOVER_STAGE_GOAL_DISTANCE == {"stage1": None, "stage2": [0.5, 3.0], "finetune": [0.5, 10.0]}
    for preset, expected in (("mover_stage2", [0.5, 3.0]), ("mover_formation", None), ("smoke", None)):
        cfg = load_config(preset)
        (env,) = carry_envs(cfg, group_specs(cfg, num_envs=1)[:1], base_seed=0)
        assert env.cfg.goal_distance_range == expected, preset
    cfg = load_config("mover_stage2", overrides=["shaping.goal_distance_range=[1.0,1.5]"])
    (env,) = carry_envs(cfg, group_specs(cfg, num_envs=8)[:1], base_seed=3)
    env.reset()
    dist = np.linalg.norm(env.target[:, :2] - env.state.table.pos[:, :2], axis=-1)
    assert np.all((dist >= 1.0) & (dist <= 1.5)), dist
    evaluation_env = make_env(EvalSettings(team_size=2, table="square", episodes=2, body="mover"), num_envs=2)
    assert evaluation_env.cfg.goal_distance_range is None and evaluation_env.goal_distance_range == (3.0, 10.0)


@pytest.mark.parametrize("value", ["[3.0,1.0]", "[1.0]", "[0.5,11.0]", "[-1.0,2.0]"])
def test_a_goal_distance_range_that_is_not_low_high_within_spec_3s_bound_is_one_error_line(value):
    from teamhoi.config import load_config

    with pytest.raises(ConfigError, match=r"shaping\.goal_distance_range"):
        load_config("mover_stage2", overrides=[f"shaping.goal_distance_range={value}"])
