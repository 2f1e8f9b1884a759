"""The mover test/warm-up body (teamhoi/sim/mover.py): commanded motion, collisions,
lifting, and stability under random actions."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from teamhoi.sim.mover import HAND_HEIGHT_DEFAULT, HAND_HEIGHT_RANGE, MAX_SPEED, MOVER_PHYSICS


def _run(m, b, d, raw, a, steps):
    for _ in range(steps):
        b.apply_actions([d], a, raw)
        mujoco.mj_step(m, d, nstep=MOVER_PHYSICS.substeps)
        mujoco.mj_kinematics(m, d)
        raw.read([d])
    return b.kinematics(raw)


def test_moves_in_its_heading_frame_at_commanded_speed(mover_scene):
    m, b, d, raw = mover_scene(1, "round", [[6.0, 0.0]], [np.pi / 2])  # facing +y
    a = np.array([[[1.0, 0.0, 0.0, 0.0]]])
    _run(m, b, d, raw, a, 15)  # 0.5 s: accelerates at <= 350 N / 52 kg (~7 m/s^2) to full speed
    k0 = b.kinematics(raw).root_pos.copy()
    k = _run(m, b, d, raw, a, 30)  # then 1 s at full speed
    moved = k.root_pos[0, 0] - k0[0, 0]
    assert moved[1] == pytest.approx(MAX_SPEED, rel=0.1) and abs(moved[0]) < 0.05
    assert k.root_pos[0, 0, 2] == pytest.approx(0.89)
    # proprio: local forward velocity first
    assert k.proprio[0, 0, 0] == pytest.approx(MAX_SPEED, rel=0.05)
    # hands 0.3 m in front, left hand (index 0) on the left (-x when facing +y)
    rel = k.hand_pos[0, 0] - k.root_pos[0, 0]
    np.testing.assert_allclose(rel[:, 1], 0.3, atol=1e-3)
    assert rel[0, 0] < 0 < rel[1, 0]


def _hand_action(height: float) -> float:
    return (height - HAND_HEIGHT_DEFAULT) / HAND_HEIGHT_RANGE


def test_blocked_by_the_table_and_lifts_it_together(mover_scene):
    dirs = np.array([[1.0, 0], [0, 1], [-1, 0], [0, -1]])
    m, b, d, raw = mover_scene(4, "square", dirs * 1.3, np.arctan2(-dirs[:, 1], -dirs[:, 0]))
    tq = b.layout.table_qpos
    a = np.zeros((1, 4, 4))
    a[..., 3] = -0.3  # hands below the rim
    _run(m, b, d, raw, a, 15)
    a[..., 0] = 0.3
    k = _run(m, b, d, raw, a, 30)
    # the disc (r 0.2) stops at the table edge (half size 0.8)
    np.testing.assert_allclose(np.linalg.norm(k.root_pos[0, :, :2], axis=-1), 1.0, atol=0.02)
    a[..., 0], a[..., 3] = 0.05, _hand_action(1.0)
    _run(m, b, d, raw, a, 30)
    assert d.qpos[tq + 2] > 0.90, "four movers pushing up under the rim lift the table"


def test_random_actions_stay_finite_n8(mover_scene):
    th = 2 * np.pi * np.arange(8) / 8
    m, b, d, raw = mover_scene(8, "rectangle", 2.0 * np.stack([np.cos(th), np.sin(th)], -1), th + np.pi)
    rng = np.random.default_rng(0)
    for _ in range(20):
        k = _run(m, b, d, raw, rng.uniform(-1, 1, (1, 8, 4)), 30)
        assert np.isfinite(d.qpos).all()
    assert np.all(np.abs(k.root_pos[..., :2]) < 30)
    assert d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0


def _table_yaw(d, tq):
    w, x, y, z = d.qpos[tq + 3 : tq + 7]
    return np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


@pytest.mark.parametrize("hand_action, turns_table", [(0.0, False), (_hand_action(0.85), True)])
def test_walking_along_the_rim_with_neutral_hands_leaves_the_table(hand_action, turns_table, mover_scene):
    # Two movers at the standing gap (0.3 m) outside opposite edges of the square table,
    # facing it, both stepping left at 1 m/s: a joint turn round the table. With the neutral
    # hand height the hands pass under the top and the table stays put; hands at the top's
    # height rub its edge and drag it round with the pair (why the neutral is 0.65 m).
    m, b, d, raw = mover_scene(2, "square", [[1.1, 0.0], [-1.1, 0.0]], [np.pi, 0.0])
    tq = b.layout.table_qpos
    a = np.zeros((1, 2, 4))
    a[..., 3] = hand_action
    _run(m, b, d, raw, a, 15)
    a[..., 1] = 1.0 / MAX_SPEED
    y0 = _table_yaw(d, tq)
    k = _run(m, b, d, raw, a, 15)  # 0.5 s
    turned = abs(_table_yaw(d, tq) - y0)
    assert np.all(np.abs(k.root_pos[0, :, 1]) > 0.3), "both movers walked along their edges"
    if turns_table:
        assert turned > 5.0
    else:
        assert turned < 1.0


def _heavy_table_mover(**body_options):
    """A reset CarryEnv of one mover (hand gain 2, `body_options`) and a heavy square table,
    too heavy for one mover to lift: it stays level while the hands press under it."""
    from teamhoi.task.env import CarryEnv
    from teamhoi.task.env_config import EnvConfig

    env = CarryEnv(
        EnvConfig(
            body="mover",
            stage="finetune",
            team_size=1,
            table="heavy_square",
            num_envs=1,
            mover_hand_gain=2.0,
            fall_grace_steps=100,
            **body_options,
        )
    )
    env.reset()
    return env


def _pressing_hand_dist(grip: float, normal_offset: float, steps: int = 45) -> tuple[np.ndarray, np.ndarray]:
    """(hand_dist (2,), qpos) of one mover pressing up under the -x side of a heavy square table
    (too heavy for one mover: it stays level), its root `normal_offset` m out from the spot
    0.30 m from the perimeter points (hands over them), its left hand over a point."""
    from teamhoi.sim.tables import load_table
    from teamhoi.task import geometry as geo

    env = _heavy_table_mover(mover_grip_height=grip)
    tab = load_table("heavy_square")
    pts, _, _ = geo.perimeter_points_batch(np.array([0]), np.array([tab.size]))
    hx = tab.size[0] / 2 - geo.PERIMETER_INSET
    side = pts[0][np.abs(pts[0][:, 0] + hx) < 1e-9]
    y0 = side[np.argmin(np.abs(side[:, 1] - 0.25)), 1]
    d, tq = env.datas[0], env.agents.layout.table_qpos
    tp = d.qpos[tq : tq + 3].copy()
    env.agents.write_reset(d, np.array([[tp[0] - hx - 0.30 - normal_offset, tp[1] + y0 - 0.25]]), np.zeros(1), tp)
    a = np.zeros((1, 1, 4))
    a[..., 3] = _hand_action(HAND_HEIGHT_DEFAULT + 0.25)  # up against the underside
    for _ in range(steps):
        out = env.step(a)
    return out.rewards.hand_dist[0, 0], d.qpos.copy()


def test_grip_point_level_with_the_rim_widens_the_contact_window_and_moves_nothing():
    from teamhoi.sim.mover import GRIP_HEIGHT_LEVEL

    centre, q0 = _pressing_hand_dist(0.0, 0.0)
    level, q1 = _pressing_hand_dist(GRIP_HEIGHT_LEVEL, 0.0)
    # the same physics (the spheres did not move), only the reported hand position
    np.testing.assert_allclose(q0, q1, atol=1e-9)
    assert centre[0] == pytest.approx(GRIP_HEIGHT_LEVEL, abs=0.005)  # the centre is 3 cm below the point
    assert level[0] < 0.01  # the grip point is on it
    # 3 cm too close to the table: in spec 5's contact (e < 0.04) only with the grip point
    assert (_pressing_hand_dist(0.0, -0.03)[0][0] >= 0.04) and (
        _pressing_hand_dist(GRIP_HEIGHT_LEVEL, -0.03)[0][0] < 0.04
    )


def test_grip_height_is_refused_for_the_humanoid_and_outside_the_sphere():
    from teamhoi.task.env import CarryEnv
    from teamhoi.task.env_config import EnvConfig

    with pytest.raises(ValueError, match="mover_grip_height"):
        CarryEnv(EnvConfig(body="humanoid", team_size=1, table="square", num_envs=1, mover_grip_height=0.03))
    with pytest.raises(Exception, match="mover_grip_height"):
        EnvConfig(body="mover", team_size=1, table="square", num_envs=1, mover_grip_height=0.05)


def _walked_into_the_table(hand_forward: float) -> np.ndarray:
    """Hand distances e_k (2,) of a mover that walked straight into a square table's side and
    raised its hands under the top (grip point level, hand gain 2)."""
    env = _heavy_table_mover(mover_hand_forward=hand_forward, mover_grip_height=0.03)
    d, tq = env.datas[0], env.agents.layout.table_qpos
    tp = d.qpos[tq : tq + 3].copy()
    env.agents.write_reset(d, np.array([[tp[0] - 1.6, tp[1] + 0.01]]), np.zeros(1), tp)
    a = np.zeros((1, 1, 4))
    a[..., 0], a[..., 3] = 0.3, -0.2  # walk in, hands low
    for _ in range(40):
        out = env.step(a)
    assert out.np_dist[0, 0] == pytest.approx(0.22, abs=0.01)  # resting with its disc on the edge
    a[..., 0], a[..., 3] = 0.0, _hand_action(HAND_HEIGHT_DEFAULT + 0.25)
    for _ in range(30):
        out = env.step(a)
    return out.rewards.hand_dist[0, 0]


def test_hands_nearer_the_root_reach_the_rim_where_a_mover_rests_against_the_table():
    # as built (0.30) the resting hands are 0.08 m inside the points: beyond r_contact's 0.06
    assert (_walked_into_the_table(0.30) > 0.06).all()
    # 0.25: within r_contact's slope (e < 0.06), a step or a slide from spec 5's contact (e < 0.04)
    assert (_walked_into_the_table(0.25) < 0.055).all()
    with pytest.raises(Exception, match="mover_hand_forward"):
        from teamhoi.task.env_config import EnvConfig

        EnvConfig(body="mover", team_size=1, table="square", num_envs=1, mover_hand_forward=0.35)
