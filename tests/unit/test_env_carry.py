"""CarryEnv (teamhoi/task/env.py): shapes and finiteness of every EnvStep field across
configurations, the reset distribution of spec 3, auto-reset, stage settings, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from teamhoi.sim.tables import DEFAULT_TABLES
from teamhoi.task.env import NO_TERMINATION_STEPS, CarryEnv, EnvConfig
from teamhoi.task.rewards import TERM_NAMES


def _check_step(env: CarryEnv, s, E: int, n: int) -> None:
    d = env.obs_dims
    assert s.obs.proprio.shape == (E, n, d.proprio)
    assert s.obs.object.shape == (E, n, 201)
    assert s.obs.goal.shape == (E, n, 3)
    assert s.obs.teammates.shape == (E, n, n - 1, 9)
    for a in (s.obs.proprio, s.obs.object, s.obs.goal, s.obs.teammates):
        assert a.dtype == np.float32 and np.isfinite(a).all()
    for name in TERM_NAMES + ("total",):
        r = getattr(s.rewards, name)
        assert r.shape == (E, n) and np.isfinite(r).all(), name
    assert s.task_reward.shape == (E, n) and np.isfinite(s.task_reward).all()
    for f in ("terminated", "truncated", "done"):
        assert getattr(s, f).shape == (E,) and getattr(s, f).dtype == bool
    np.testing.assert_array_equal(s.done, s.terminated | s.truncated)
    assert s.np_dist.shape == (E, n) and np.isfinite(s.np_dist).all()
    assert s.np_dist_window.shape == (E, n, 5) and np.isfinite(s.np_dist_window).all()
    if env.cfg.body == "humanoid":
        assert s.amp_window.shape == (E, n, 5, 125) and s.amp_window.dtype == np.float32
        assert np.isfinite(s.amp_window).all()
    else:
        assert s.amp_window is None


@pytest.mark.parametrize("body", ["humanoid", "mover"])
def test_every_configuration_steps_with_valid_shapes(body):
    E = 2
    for stage in ("stage1", "stage2", "finetune"):
        for n in (1, 3, 8):
            for table in DEFAULT_TABLES:
                env = CarryEnv(EnvConfig(team_size=n, table=table, stage=stage, num_envs=E, body=body, seed=3))
                _check_step(env, env.reset(), E, n)
                for _ in range(3):
                    s = env.step(env.random_actions())
                    _check_step(env, s, E, n)
                assert env.action_dim == (28 if body == "humanoid" else 4)


def test_reset_distribution_spec3():
    n, E = 8, 16
    env = CarryEnv(EnvConfig(team_size=n, table="rectangle", stage="stage2", num_envs=E, body="mover", seed=5))
    s = env.reset()
    root = env.state.agents.root_pos.astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(root[..., :2], axis=-1), 8.0, atol=1e-4)
    np.testing.assert_allclose(root[..., 2], 0.89, atol=1e-6)
    pair = np.linalg.norm(root[:, :, None, :2] - root[:, None, :, :2], axis=-1)
    pair[:, np.arange(n), np.arange(n)] = np.inf
    assert pair.min() >= 0.4 - 1e-6
    goal_dist = np.linalg.norm(env.target[:, :2], axis=-1)
    assert np.all((goal_dist >= 3.0) & (goal_dist <= 10.0))
    np.testing.assert_allclose(env.target[:, 2], 0.94)
    np.testing.assert_allclose(env.state.table.pos, np.tile([0, 0, 0.85], (E, 1)), atol=1e-6)
    # random angles and yaws: not all the same across envs / agents
    ang = np.arctan2(root[..., 1], root[..., 0])
    assert np.std(ang) > 1.0
    yaw = np.arctan2(env.state.agents.root_quat[..., 2], env.state.agents.root_quat[..., 3]) * 2
    assert np.std(np.sin(yaw)) > 0.3
    # stage2 goal multiplier 1: goal token is target - centre rotated into the heading frame
    np.testing.assert_allclose(
        np.linalg.norm(s.obs.goal[..., :2], axis=-1), np.repeat(goal_dist[:, None], n, 1), rtol=1e-4
    )
    np.testing.assert_allclose(s.np_dist_window, np.repeat(s.np_dist[..., None], 5, axis=-1))


def test_humanoid_reset_state_and_amp_window_copies():
    env = CarryEnv(EnvConfig(team_size=2, table="square", stage="stage1", num_envs=2, seed=0))
    s = env.reset()
    np.testing.assert_allclose(env.state.agents.root_pos[..., 2], 0.89, atol=1e-6)
    np.testing.assert_allclose(env.state.agents.body.dof_pos, 0.0, atol=1e-7)
    for k in range(1, 5):
        np.testing.assert_array_equal(s.amp_window[:, :, k], s.amp_window[:, :, 0])
    # stage 1: the goal multiplier 0 scales the goal TOKEN (the network); the observation is the
    # real goal, 3..10 m away (issue 33: the goal normaliser learns real goals in stage 1 too)
    assert np.all(
        (np.linalg.norm(s.obs.goal[..., :2], axis=-1) > 2.9) & (np.linalg.norm(s.obs.goal[..., :2], axis=-1) < 10.1)
    )
    s1 = env.step(np.zeros((2, 2, 28), np.float32))
    np.testing.assert_array_equal(s1.amp_window[:, :, 1], s.amp_window[:, :, 0])  # newest first
    assert not s1.amp_window[:, :, 0].tolist() == s.amp_window[:, :, 0].tolist()
    assert np.all(np.linalg.norm(s1.obs.goal[..., :2], axis=-1) > 2.9)
    # stage 1 weights: transport, align and putdown terms not computed
    assert "r_transport" not in s1.rewards.computed and "r_putdown" not in s1.rewards.computed


def test_truncation_auto_reset_and_episode_metrics():
    E, L = 3, 5
    env = CarryEnv(
        EnvConfig(team_size=2, table="round", stage="stage2", num_envs=E, body="mover", seed=1, episode_length=L)
    )
    env.reset()
    for _t in range(L - 1):
        s = env.step(env.random_actions())
        assert not s.done.any()
    s = env.step(env.random_actions())
    assert s.truncated.all() and not s.terminated.any()
    assert sorted(m.env_index for m in s.episode_metrics) == list(range(E))
    for m in s.episode_metrics:
        assert m.length == L and m.team_size == 2 and m.table == "round" and not m.success
        assert m.distance >= 3.0 - 0.5 and np.isnan(m.coop_ratio) and np.isnan(m.mean_abs_jerk)
        assert np.isfinite(m.return_mean)
    # observations are the first of the new episode: agents back on the 8 m circle
    np.testing.assert_allclose(np.linalg.norm(env.state.agents.root_pos[..., :2], axis=-1), 8.0, atol=1e-4)
    assert (env.step_count == 0).all()


# Spec 3's older text: two grace steps, the table test included (the default is the
# reference's one step, table tested from the first; tests/unit/test_recipe_reference.py).
OLDER_GRACE = dict(fall_grace_steps=NO_TERMINATION_STEPS, grace_table_height=True)


def test_table_drop_terminates_after_two_steps():
    env = CarryEnv(
        EnvConfig(team_size=1, table="round", stage="stage2", num_envs=2, body="mover", seed=0, **OLDER_GRACE)
    )
    env.reset()
    tq = env.agents.layout.table_qpos
    env.datas[0].qpos[tq + 2] = 0.5  # table centre below 0.70 m in env 0
    s = env.step(env.random_actions())
    assert not s.terminated.any(), "no termination in the first 2 steps"
    env.reset()
    for _ in range(2):
        env.step(env.random_actions())
    env.datas[0].qpos[tq + 2] = 0.5
    s = env.step(env.random_actions())
    assert s.terminated.tolist() == [True, False]
    assert len(s.episode_metrics) == 1 and s.episode_metrics[0].env_index == 0


def test_same_seed_same_episode():
    def rollout(seed):
        env = CarryEnv(EnvConfig(team_size=3, table="square", stage="stage2", num_envs=2, seed=seed, episode_length=20))
        out = [env.reset().obs.object]
        rng = np.random.default_rng(0)
        for _ in range(25):
            s = env.step(rng.uniform(-1, 1, (2, 3, 28)).astype(np.float32))
            out += [s.obs.proprio, s.task_reward, s.amp_window]
        return out

    a, b, c = rollout(7), rollout(7), rollout(8)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])


def test_bad_actions_rejected():
    env = CarryEnv(EnvConfig(team_size=2, table="round", stage="stage1", num_envs=1, body="mover"))
    env.reset()
    with pytest.raises(ValueError, match=r"actions must have shape \(E, n, action_dim\) = \(1, 2, 4\)"):
        env.step(np.zeros((1, 2, 28)))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full((1, 2, 4), np.nan))


def test_humanoid_fall_terminates_and_standing_does_not():
    env = CarryEnv(EnvConfig(team_size=2, table="round", stage="stage2", num_envs=2, seed=4, **OLDER_GRACE))
    env.reset()
    # env 0, agent 1: lying on its back on the floor (rotated 90 deg about y, root 0.12 m up)
    d = env.datas[0]
    q = env.agents.layout.root_qpos[1]
    d.qpos[q + 2] = 0.12
    d.qpos[q + 3 : q + 7] = (np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0)
    hold = np.zeros((2, 2, 28), np.float32)
    scale, offset = env.agents.scale, env.agents.offset
    hold[:] = (-offset / scale).astype(np.float32)  # PD targets of zero angles: the default pose
    terminated = []
    for _ in range(4):
        s = env.step(hold)
        terminated.append(s.terminated.tolist())
    assert terminated[:2] == [[False, False], [False, False]], "no termination in the first 2 steps"
    assert terminated[2] == [True, False]
    assert env.step_count[0] == 1 and env.step_count[1] == 4  # env 0 auto-reset, env 1 standing


@pytest.mark.parametrize("body", ["humanoid", "mover"])
def test_auto_reset_outputs_match_a_fresh_read(body):
    """After an auto-reset of some environments, the returned observations and windows equal
    those computed from scratch from the simulator state (the subset re-read is exact)."""
    from teamhoi.motion.amp import amp_frames_from_body_state

    E = 3
    env = CarryEnv(
        EnvConfig(team_size=2, table="rectangle", stage="stage2", num_envs=E, body=body, seed=2, episode_length=6)
    )
    env.reset()
    for _ in range(3):
        env.step(env.random_actions())
    env.step_count[1] = 5  # env 1 ends at the next step, the others continue
    s = env.step(env.random_actions())
    assert s.done.tolist() == [False, True, False]
    now = env.read_state()
    fresh = env.observe(now)
    for f in ("proprio", "object", "goal", "teammates"):
        np.testing.assert_allclose(getattr(s.obs, f), getattr(fresh, f), atol=1e-6, err_msg=f)
    kin, rim = now.agents, now.rim
    d_np = np.min(np.linalg.norm(kin.root_pos[:, :, None, :2] - rim[:, None, :, :2], axis=-1), axis=-1)
    np.testing.assert_allclose(env.np_window[1], np.repeat(d_np[1][:, None], 5, 1), atol=1e-5)
    np.testing.assert_allclose(env.np_window[0, :, 0], d_np[0], atol=1e-5)
    if body == "humanoid":
        frames = amp_frames_from_body_state(kin.body)
        for k in range(5):
            np.testing.assert_allclose(env.amp_window[1, :, k], frames[1], atol=1e-6)
        np.testing.assert_allclose(env.amp_window[0, :, 0], frames[0], atol=1e-6)
        # the returned window is the pre-reset one of the finished episode
        assert not np.allclose(s.amp_window[1, :, 0], frames[1])


def test_diverged_physics_terminates_the_episode():
    env = CarryEnv(EnvConfig(team_size=1, table="round", stage="stage2", num_envs=2, seed=0))
    env.reset()
    env.datas[1].qvel[:] = 1e12  # beyond MuJoCo's limit: it resets that MjData itself
    s = env.step(env.random_actions())
    assert s.terminated.tolist() == [False, True], "divergence ends the episode even in step 1"
    assert env.diverged == 1
    for f in ("proprio", "object", "teammates"):
        assert np.isfinite(getattr(s.obs, f)).all()
    s = env.step(env.random_actions())
    assert not s.terminated.any() and env.diverged == 1
