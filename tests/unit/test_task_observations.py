"""Observation layouts of spec 4 (teamhoi.task.observations), on hand-built states."""

from __future__ import annotations

import numpy as np
import pytest

from teamhoi import rotations as rot
from teamhoi.sim.state import BodyState
from teamhoi.task import geometry as geo
from teamhoi.task import observations as O


def _body_state(rng: np.random.Generator, e: int, n: int) -> BodyState:
    q = rng.normal(size=(e, n, 15, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return BodyState(
        body_pos=rng.normal(size=(e, n, 15, 3)),
        body_quat=q,
        body_lin_vel=rng.normal(size=(e, n, 15, 3)),
        body_ang_vel=rng.normal(size=(e, n, 15, 3)),
        dof_pos=np.zeros((e, n, 28)),
        dof_vel=np.zeros((e, n, 28)),
    )


def test_proprio_layout_hand_worked():
    rng = np.random.default_rng(0)
    s = _body_state(rng, 1, 1)
    yaw = np.pi / 2  # root faces +y: world +y is local +x, world -x is local +y
    s.body_quat[0, 0, 0] = rot.quat_about_axis(np.array(yaw), rot.Z_AXIS)
    s.body_pos[0, 0, 0] = [1.0, 2.0, 0.9]
    s.body_pos[0, 0, 1] = [1.0, 3.0, 1.1]  # body 1: 1 m along world +y, 0.2 m up
    s.body_quat[0, 0, 1] = rot.quat_about_axis(np.array(yaw + 0.3), rot.Z_AXIS)
    s.body_lin_vel[0, 0, 0] = [-2.0, 0.0, 0.5]
    s.body_ang_vel[0, 0, 14] = [0.0, 0.0, 1.5]
    p = O.proprio(s)[0, 0]
    assert p.shape == (O.PROPRIO_DIM,) and p.dtype == np.float32
    np.testing.assert_allclose(p[0], 0.9, atol=1e-6)  # root height
    np.testing.assert_allclose(p[1:4], [1.0, 0.0, 0.2], atol=1e-6)  # body 1 relative to root
    rot6 = p[43:133].reshape(15, 6)
    np.testing.assert_allclose(rot6[0], rot.quat_to_tan_norm(s.body_quat[0, 0, 0]), atol=1e-6)  # global root
    np.testing.assert_allclose(rot6[1], rot.quat_to_tan_norm(rot.quat_about_axis(np.array(0.3), rot.Z_AXIS)), atol=1e-6)
    np.testing.assert_allclose(p[133:136], [0.0, 2.0, 0.5], atol=1e-6)  # root velocity, local
    np.testing.assert_allclose(p[178 + 14 * 3 : 178 + 15 * 3], [0.0, 0.0, 1.5], atol=1e-6)


def test_proprio_is_invariant_to_yaw_and_position_except_the_root_rotation():
    rng = np.random.default_rng(1)
    s = _body_state(rng, 2, 3)
    p0 = O.proprio(s)
    turn = rot.quat_about_axis(np.array(1.1), rot.Z_AXIS)
    moved = BodyState(
        body_pos=rot.quat_rotate(turn, s.body_pos) + np.array([3.0, -1.0, 0.0]),
        body_quat=rot.quat_mul(np.broadcast_to(turn, s.body_quat.shape), s.body_quat),
        body_lin_vel=rot.quat_rotate(turn, s.body_lin_vel),
        body_ang_vel=rot.quat_rotate(turn, s.body_ang_vel),
        dof_pos=s.dof_pos,
        dof_vel=s.dof_vel,
    )
    p1 = O.proprio(moved)
    keep = np.ones(223, dtype=bool)
    keep[43:49] = False  # the root's global rotation changes
    np.testing.assert_allclose(p1[..., keep], p0[..., keep], atol=1e-5)


def _table_scene(n: int, rng: np.random.Generator):
    pts, nrm, _ = geo.perimeter_points("box", (2.0, 1.2))
    table_pos = np.array([[0.5, -0.3, 0.85]])
    table_quat = rot.quat_about_axis(np.array([0.4]), rot.Z_AXIS)
    rim, _ = geo.perimeter_to_world(pts[None], nrm[None], table_pos, table_quat)
    root = np.concatenate([rng.uniform(-3, 3, size=(1, n, 2)), np.full((1, n, 1), 0.9)], -1)
    quat = rot.quat_about_axis(rng.uniform(-np.pi, np.pi, size=(1, n)), rot.Z_AXIS)
    hands = root[:, :, None, :] + rng.normal(scale=0.3, size=(1, n, 2, 3))
    return table_pos, rim, root, quat, hands


def test_object_obs_rolls_nearest_point_first_then_counter_clockwise():
    rng = np.random.default_rng(2)
    table_pos, rim, root, quat, hands = _table_scene(3, rng)
    obj = O.object_obs(table_pos, rim, root, quat, hands)
    assert obj.shape == (1, 3, O.OBJECT_DIM)
    yaw = rot.heading_angle(quat)
    for i in range(3):
        local = geo.to_heading_frame(np.full(64, yaw[0, i]), rim[0] - root[0, i])
        near = int(np.argmin(np.linalg.norm(rim[0] - root[0, i], axis=-1)))
        np.testing.assert_allclose(obj[0, i, 3:195].reshape(64, 3), np.roll(local, -near, axis=0), atol=1e-5)
        centre = table_pos[0].copy()
        centre[2] = 1.0
        np.testing.assert_allclose(obj[0, i, :3], geo.to_heading_frame(yaw[0, i], centre - root[0, i]), atol=1e-5)
        # hand vectors: from each hand's nearest perimeter point to the hand, left first (world axes)
        for h in range(2):
            k = int(np.argmin(np.linalg.norm(rim[0] - hands[0, i, h], axis=-1)))
            np.testing.assert_allclose(obj[0, i, 195 + 3 * h : 198 + 3 * h], hands[0, i, h] - rim[0, k], atol=1e-5)


def test_goal_obs_before_and_during_putdown():
    table_pos = np.array([[1.0, 1.0, 0.85]] * 2)
    target = np.array([[4.0, 5.0, 0.94]] * 2)
    quat = rot.quat_about_axis(np.array([[np.pi / 2], [np.pi / 2]]), rot.Z_AXIS)
    hands = np.array([[[[0, 0, 0.7], [0, 0, 0.9]]]] * 2)
    g = O.goal_obs(table_pos, target, np.array([False, True]), quat, hands)
    # (3, 4) in world -> heading pi/2: local x = world y, local y = -world x
    np.testing.assert_allclose(g[0, 0], [4.0, -3.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(g[1, 0], [4.0, -3.0, 0.78 - 0.9], atol=1e-6)


def test_teammate_obs_blocks_and_layouts():
    # two agents on opposite sides of the table, facing it
    table_pos = np.array([[0.0, 0.0, 0.85]])
    root = np.array([[[2.0, 0.0, 0.9], [-2.0, 0.0, 0.9], [0.0, 2.0, 0.9]]])
    quat = rot.quat_about_axis(np.array([[np.pi, 0.0, -np.pi / 2]]), rot.Z_AXIS)
    tm = O.teammate_obs(table_pos, root, quat)
    assert tm.shape == (1, 3, 3, O.TEAMMATE_DIM)
    identity = [0, 0, 0, 1, 0, 0, 0, 0, 1]
    for i in range(3):
        np.testing.assert_allclose(tm[0, i, i], identity, atol=1e-6)  # own block
    np.testing.assert_allclose(abs(tm[0, 0, 1, 0]), np.pi, atol=1e-6)  # opposite: angle pi
    np.testing.assert_allclose(tm[0, 0, 2, 0], np.pi / 2, atol=1e-6)  # agent 2 is 90 deg ccw of 0
    np.testing.assert_allclose(tm[0, 0, 1, 1:3], [4.0, 0.0], atol=1e-5)  # 4 m straight ahead of agent 0
    np.testing.assert_allclose(
        tm[0, 0, 1, 3:9], rot.quat_to_tan_norm(rot.quat_about_axis(np.array(-np.pi), rot.Z_AXIS)), atol=1e-6
    )
    dropped = O.drop_self(tm)
    assert dropped.shape == (1, 3, 2, 9)
    np.testing.assert_array_equal(dropped[0, 1], tm[0, 1, [0, 2]])
    first = O.observer_first(tm)
    np.testing.assert_array_equal(first[0, 2], tm[0, 2, [2, 0, 1]])
    np.testing.assert_array_equal(first[:, :, 1:], dropped)  # observer-first minus self = drop_self


def test_task_obs_flat_layout_and_single_agent():
    rng = np.random.default_rng(3)
    for n in (1, 4):
        table_pos, rim, root, quat, hands = _table_scene(n, rng)
        t = O.task_obs(table_pos, rim, root, quat, hands, np.array([[3.0, 0.0, 0.94]]), np.array([False]))
        flat = t.flat()
        assert flat.shape == (1, n, 204 + 9 * n)
        np.testing.assert_array_equal(flat[..., :201], t.object)
        np.testing.assert_array_equal(flat[..., 201:204], t.goal)
        np.testing.assert_array_equal(flat[..., 204:213], np.broadcast_to([0, 0, 0, 1, 0, 0, 0, 0, 1], (1, n, 9)))
        assert O.drop_self(t.teammates).shape == (1, n, n - 1, 9)


def test_drop_self_rejects_bad_shapes():
    with pytest.raises(ValueError, match="teammates must be"):
        O.drop_self(np.zeros((1, 3, 2, 9)))


def _plain_object_obs(state, rim_world):
    """The object token as spec 4.2 states it, written plainly (the form before issue 36):
    the fast `object_obs_from_state` must give these bits."""
    rim, root, yaw = geo.as_f64(rim_world), geo.as_f64(state.root_pos), geo.as_f64(state.yaw)
    e, n = root.shape[:2]
    k = rim.shape[1]
    centre = np.broadcast_to(geo.as_f64(state.table_pos)[:, None, :], (e, n, 3)).copy()
    centre[..., 2] = O.OBJECT_CENTRE_HEIGHT
    centre_local = geo.to_heading_frame(yaw, centre - root)
    order = (np.asarray(state.roll_start, dtype=np.int64)[..., None] + np.arange(k)) % k
    rolled = geo.gather_points(rim, order)
    rim_local = geo.to_heading_frame(yaw[..., None], rolled - root[:, :, None])
    out = np.concatenate([centre_local, rim_local.reshape(e, n, 3 * k), geo.as_f64(state.hand_vectors)], axis=-1)
    return out.astype(np.float32)


@pytest.mark.parametrize("e,n", [(1, 1), (5, 3), (7, 8), (33, 2)])
def test_object_obs_from_state_equals_the_plain_form_bit_for_bit(e, n):
    rng = np.random.default_rng(e * 10 + n)
    k = 64
    rim = rng.normal(0, 1.5, (e, k, 3))
    state = O.ObjectState(
        table_pos=rng.normal(0, 2, (e, 3)),
        root_pos=rng.normal(0, 2, (e, n, 3)),
        yaw=rng.uniform(-7, 7, (e, n)),
        roll_start=rng.integers(0, k, (e, n)),
        hand_vectors=rng.normal(0, 0.3, (e, n, 6)).astype(np.float32),
    )
    got, want = O.object_obs_from_state(state, rim), _plain_object_obs(state, rim)
    assert got.dtype == np.float32 and got.shape == want.shape == (e, n, 201)
    assert np.array_equal(got.view(np.uint32), want.view(np.uint32))


def _plain_teammate_obs(table_pos, root_pos, yaw):
    """The teammate cues as spec 4.4 states them, written plainly (the form before issue 36's
    second pass): the fast `teammate_obs_from_state` must give these bits."""
    table_pos, root, yaw = geo.as_f64(table_pos), geo.as_f64(root_pos), geo.as_f64(yaw)
    rel = root[..., :2] - table_pos[:, None, :2]
    u = rel / np.maximum(np.linalg.norm(rel, axis=-1, keepdims=True), 1e-9)
    ui, uj = u[:, :, None, :], u[:, None, :, :]
    cross = ui[..., 0] * uj[..., 1] - ui[..., 1] * uj[..., 0]
    angle = np.arctan2(cross, np.sum(ui * uj, axis=-1))
    diff = root[:, None, :, :] - root[:, :, None, :]
    offset = geo.to_heading_frame(yaw[:, :, None], diff)[..., :2]
    rel_rot = rot.quat_to_tan_norm(rot.quat_about_axis(yaw[:, None, :] - yaw[:, :, None], rot.Z_AXIS))
    return np.concatenate([angle[..., None], offset, rel_rot], axis=-1).astype(np.float32)


@pytest.mark.parametrize("e,n", [(1, 1), (5, 3), (7, 8), (33, 2)])
def test_teammate_obs_from_state_equals_the_plain_form_bit_for_bit(e, n):
    rng = np.random.default_rng(e * 10 + n)
    table_pos = rng.normal(0, 2, (e, 3))
    root = rng.normal(0, 2, (e, n, 3))
    yaw = rng.uniform(-7, 7, (e, n))
    # Signed zeros and coincidences, where a folded term could differ in sign: yaws of -0 and
    # +0 (relative yaw -0, whose quaternion's zeros carry its sign), relative yaws of 2 pi
    # (cos of the half angle negative), roots on one another, a root on the table's centre
    # at (-0, -0) (a unit vector of signed zeros: its dot products with an agent in the first
    # quadrant are -0).
    yaw[0, 0] = -0.0
    table_pos[-1, :2] = 0.0
    root[-1, 0, :2] = -0.0
    if n > 1:
        yaw[0, 1] = 0.0
        root[0, 1] = root[0, 0]
        yaw[-1, -1] = yaw[-1, 0] + 2 * np.pi
        root[-1, 1, :2] = (1.0, 2.0)
    got, want = O.teammate_obs_from_state(table_pos, root, yaw), _plain_teammate_obs(table_pos, root, yaw)
    assert got.dtype == np.float32 and got.shape == want.shape == (e, n, n, O.TEAMMATE_DIM)
    assert np.array_equal(got.view(np.uint32), want.view(np.uint32))
    # without the own blocks (what the learner's rebuild asks for): drop_self of the same bits
    others = O.teammate_obs_from_state(table_pos, root, yaw, include_self=False)
    assert others.shape == (e, n, n - 1, O.TEAMMATE_DIM)
    assert np.array_equal(others.view(np.uint32), O.drop_self(want).view(np.uint32))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_perimeter_points_to_world_equals_the_plain_form_bit_for_bit(dtype):
    """The world perimeter adds the table's position one coordinate at a time (issue 36):
    the bits and the dtype of the plain broadcast add, tilted tables included."""
    rng = np.random.default_rng(4)
    e = 9
    pts, _, _ = geo.perimeter_points("box", (1.6, 0.9))
    quat = rng.normal(size=(e, 4))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    table_pos = rng.normal(0, 3, (e, 3))
    pts_e = np.broadcast_to(pts.astype(dtype), (e,) + pts.shape)
    got = geo.perimeter_points_to_world(pts_e, table_pos, quat.astype(dtype))
    want = np.matmul(pts_e, np.swapaxes(rot.quat_to_matrix(quat.astype(dtype)), -1, -2)) + table_pos[:, None, :]
    assert got.dtype == want.dtype == np.float64 and got.shape == want.shape == (e, pts.shape[0], 3)
    assert np.array_equal(got.view(np.uint64), want.view(np.uint64))
