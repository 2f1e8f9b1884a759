"""Every registered agent body (teamhoi.constants.BODIES, simulated by teamhoi.sim.bodies.body_class) through the whole AgentBody
interface: scene, layout, reset write, state read, actions, physics, fall test, touch geoms,
AMP frames or none; and through CarryEnv, which drives it only by that interface."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from teamhoi import rotations as rot
from teamhoi.constants import BODIES, BODY_KINDS
from teamhoi.motion.amp import AMP_FRAME_DIM, amp_frames_from_body_state
from teamhoi.sim.bodies import body_class, build_scene
from teamhoi.sim.body import AgentBody
from teamhoi.sim.raw_state import RawStateBuffers, refresh_kinematics
from teamhoi.sim.scene import CONTROL_DT, agent_prefix
from teamhoi.sim.state import BodyState
from teamhoi.task import observations as obs_mod
from teamhoi.task.env import CarryEnv, EnvConfig

N, E = 3, 2
TABLE_POS = np.array([0.0, 0.0, 0.85])


def _reset_all(body: AgentBody, datas: list[mujoco.MjData]) -> tuple[np.ndarray, np.ndarray]:
    th = 2 * np.pi * np.arange(N) / N
    root_xy = 4.0 * np.stack([np.cos(th), np.sin(th)], axis=-1)
    yaw = th + np.pi  # facing the table
    for d in datas:
        body.write_reset(d, root_xy, yaw, TABLE_POS)
    return root_xy, yaw


def test_registry_names_its_bodies_and_rejects_others():
    assert BODY_KINDS == ("humanoid", "mover")
    for name, kind in BODIES.items():
        cls = body_class(name)
        assert issubclass(cls, AgentBody) and cls.kind is kind and cls.name == name
        assert (cls.action_dim, cls.proprio_dim, cls.has_amp) == (kind.action_dim, kind.proprio_dim, kind.has_amp)
    with pytest.raises(ValueError, match=r"body must be one of \('humanoid', 'mover'\), got 'robot'"):
        body_class("robot")
    with pytest.raises(ValueError, match="EnvConfig.body: 'robot' is not allowed; allowed values"):
        EnvConfig(team_size=2, table="square", stage="stage1", num_envs=1, body="robot")


@pytest.mark.parametrize("kind", BODY_KINDS)
def test_body_answers_the_whole_interface(kind):
    cls = body_class(kind)
    assert isinstance(cls.agent_spec(), mujoco.MjSpec)
    assert abs(cls.physics.control_dt - CONTROL_DT) < 1e-12  # spec 1: 30 Hz control
    model = build_scene(N, "square", kind)
    body = cls.create(model, N, E)
    assert body.team_size == N and body.num_envs == E
    lay = body.layout
    assert model.body(lay.table_body).name == "table"
    assert model.jnt_qposadr[model.joint("table_root").id] == lay.table_qpos
    assert model.jnt_dofadr[model.joint("table_root").id] == lay.table_dof

    datas = [mujoco.MjData(model) for _ in range(E)]
    raw = RawStateBuffers(model, E)
    root_xy, yaw = _reset_all(body, datas)
    raw.read(datas)

    kin = body.kinematics(raw)
    assert kin.root_pos.shape == (E, N, 3) and kin.root_pos.dtype == np.float32
    assert kin.root_quat.shape == (E, N, 4) and kin.hand_pos.shape == (E, N, 2, 3)
    np.testing.assert_allclose(kin.root_pos[..., :2], np.broadcast_to(root_xy, (E, N, 2)), atol=1e-5)
    heading = rot.heading_angle(kin.root_quat.astype(np.float64))
    np.testing.assert_allclose(np.cos(heading - yaw), 1.0, atol=1e-5)
    # hand 0 is the LEFT hand: to the left of the heading (docs/INTERFACES.md)
    side = rot.rotate_2d((kin.hand_pos[..., 0, :2] - kin.hand_pos[..., 1, :2]).astype(np.float64), -heading)
    assert (side[..., 1] > 0).all()

    # AMP frames or none; the proprioception the body hands over or the task computes
    assert (kin.body is not None) == cls.has_amp
    if cls.has_amp:
        assert isinstance(kin.body, BodyState)
        assert amp_frames_from_body_state(kin.body).shape == (E, N, AMP_FRAME_DIM)
    proprio = kin.proprio if kin.proprio is not None else obs_mod.proprio(kin.body)
    assert proprio.shape == (E, N, cls.proprio_dim)

    table = body.table_state(raw)
    np.testing.assert_allclose(table.pos, np.tile(TABLE_POS, (E, 1)), atol=1e-6)
    assert table.quat.shape == (E, 4) and table.lin_vel.shape == (E, 3) and table.ang_vel.shape == (E, 3)

    fallen = body.fallen(datas, kin)
    assert fallen.shape == (E,) and fallen.dtype == bool and not fallen.any()  # standing at reset

    table_geoms = body.table_geoms()
    assert len(table_geoms) and (model.geom_bodyid[table_geoms] == lay.table_body).all()
    touch = body.touch_geoms()
    assert list(touch) == sorted(touch)
    touch_bodies = {model.body(b).name for b in model.geom_bodyid[touch]}
    assert touch_bodies == {agent_prefix(i) + b for i in range(N) for b in cls.touch_body_names}

    # actions move the agents; the state stays finite
    rng = np.random.default_rng(0)
    before = kin.root_pos.copy()
    for _ in range(10):
        actions = rng.uniform(-1, 1, (E, N, cls.action_dim))
        body.apply_actions(datas, actions, raw)
        for d in datas:
            mujoco.mj_step(model, d, nstep=cls.physics.substeps)
            refresh_kinematics(model, d)
        raw.read(datas)
    kin = body.kinematics(raw)
    assert np.isfinite(kin.root_pos).all() and np.isfinite(kin.hand_pos).all()
    assert np.abs(kin.root_pos - before).max() > 1e-3
    assert body.fallen(datas, kin).shape == (E,)

    # a reset subset reads only its rows
    sub = body.kinematics(raw.subset(np.array([1])))
    np.testing.assert_array_equal(sub.root_pos, kin.root_pos[1:2])


@pytest.mark.parametrize("kind", BODY_KINDS)
def test_env_drives_every_body_through_the_interface(kind):
    cls = body_class(kind)
    env = CarryEnv(EnvConfig(team_size=2, table="round", stage="stage2", num_envs=2, body=kind, episode_length=4))
    assert isinstance(env.agents, cls)
    assert env.action_dim == cls.action_dim and env.obs_dims.proprio == cls.proprio_dim
    step = env.reset()
    for t in range(6):  # past the 4-step limit: truncation and auto-reset included
        assert step.obs.proprio.shape == (2, 2, cls.proprio_dim)
        assert (step.amp_window is not None) == cls.has_amp
        if cls.has_amp:
            assert step.amp_window.shape == (2, 2, 5, AMP_FRAME_DIM)
        step = env.step(env.random_actions())
        assert step.task_reward.shape == (2, 2) and np.isfinite(step.task_reward).all()
        if t == 3:
            assert step.truncated.all() and step.final_obs is not None


@pytest.mark.parametrize("kind", BODY_KINDS)
def test_pickled_env_steps_on_identically_and_keeps_its_class_paths(kind):
    """Checkpoints pickle the environments whole (teamhoi.rl.rollout): a copy steps on bit
    for bit, and the classes keep the module paths that checkpoints written before the
    AgentBody interface refer to."""
    import pickle

    from teamhoi.sim.scene import HumanoidLayout
    from teamhoi.sim.state import AgentKinematics
    from teamhoi.task.env import _Kinematics

    assert _Kinematics is AgentKinematics and HumanoidLayout.__module__ == "teamhoi.sim.scene"
    env = CarryEnv(EnvConfig(team_size=2, table="square", stage="stage1", num_envs=2, body=kind, episode_length=5))
    env.reset()
    env.step(env.random_actions())
    copy = pickle.loads(pickle.dumps(env))
    for _ in range(6):
        a = env.random_actions()
        s, c = env.step(a), copy.step(a)
        np.testing.assert_array_equal(s.obs.proprio, c.obs.proprio)
        np.testing.assert_array_equal(s.task_reward, c.task_reward)
        np.testing.assert_array_equal(s.done, c.done)
