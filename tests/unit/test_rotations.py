"""teamhoi.rotations: algebra, hinge decomposition (MuJoCo x-y-z order), conversions, slerp,
6D features and heading (spec 4, 6)."""

import numpy as np
import pytest

from teamhoi import rotations as R


def _random_quats(n, rng):
    return R.quat_normalize(rng.normal(size=(n, 4)))


def _rot_dist(a, b):
    return R.quat_to_axis_angle(R.quat_mul(R.quat_conjugate(a), b))[1]


def test_hinge_xyz_is_mujoco_product_and_exact_inverse():
    rng = np.random.default_rng(0)
    q = _random_quats(2000, rng)
    angles = R.quat_to_hinge_xyz(q)
    assert np.all(np.abs(angles[:, 1]) <= np.pi / 2 + 1e-12)
    back = R.hinge_xyz_to_quat(angles)
    assert _rot_dist(q, back).max() < 1e-9
    # matrix product Rx(a) Ry(b) Rz(c)
    a, b, c = angles[0]
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    np.testing.assert_allclose(R.quat_to_matrix(back[0]), rx @ ry @ rz, atol=1e-12)


def test_hinge_round_trip_of_angles_and_gimbal_lock():
    rng = np.random.default_rng(1)
    ang = rng.uniform([-np.pi, -1.5, -np.pi], [np.pi, 1.5, np.pi], size=(1000, 3))
    np.testing.assert_allclose(R.quat_to_hinge_xyz(R.hinge_xyz_to_quat(ang)), ang, atol=1e-8)
    locked = np.array([[0.3, np.pi / 2, 0.2], [0.1, -np.pi / 2, -0.4]])
    back = R.hinge_xyz_to_quat(R.quat_to_hinge_xyz(R.hinge_xyz_to_quat(locked)))
    assert _rot_dist(back, R.hinge_xyz_to_quat(locked)).max() < 1e-6


def test_matrix_exp_map_and_rotate():
    rng = np.random.default_rng(2)
    q = _random_quats(500, rng)
    assert _rot_dist(R.matrix_to_quat(R.quat_to_matrix(q)), q).max() < 1e-9
    assert _rot_dist(R.exp_map_to_quat(R.quat_to_exp_map(q)), q).max() < 1e-9
    v = rng.normal(size=(500, 3))
    np.testing.assert_allclose(R.quat_rotate(q, v), np.einsum("nij,nj->ni", R.quat_to_matrix(q), v), atol=1e-12)


def test_slerp_endpoints_midpoint_and_shortest_arc():
    q0 = R.quat_about_axis(np.array(0.2), 2)
    q1 = -R.quat_about_axis(np.array(1.0), 2)  # same rotation as +, other hemisphere
    mid = R.quat_slerp(q0, q1, np.array(0.5))
    assert abs(R.heading_angle(mid) - 0.6) < 1e-9
    assert _rot_dist(R.quat_slerp(q0, q1, np.array(0.0)), q0) < 1e-9


def test_tan_norm_is_rotated_x_and_z_axes():
    rng = np.random.default_rng(3)
    q = _random_quats(100, rng)
    m = R.quat_to_matrix(q)
    np.testing.assert_allclose(R.quat_to_tan_norm(q), np.concatenate((m[:, :, 0], m[:, :, 2]), axis=1), atol=1e-12)


@pytest.mark.parametrize("yaw", [-3.0, -0.5, 0.0, 1.2, 3.1])
def test_heading_removal(yaw):
    tilt = R.quat_about_axis(np.array(0.3), 1)
    q = R.quat_mul(R.quat_about_axis(np.array(yaw), 2), tilt)
    assert abs(R.wrap_angle(R.heading_angle(q) - yaw)) < 1e-9
    assert _rot_dist(R.quat_mul(R.heading_quat_inv(q), q), tilt) < 1e-9


def test_quaternion_helpers_agree_with_each_other():
    rng = np.random.default_rng(0)
    q = _random_quats(50, rng)
    v = rng.normal(size=(50, 3))
    # rotate == matrix, inverse undoes rotate, multiplication composes
    np.testing.assert_allclose(R.quat_rotate(q, v), np.einsum("bij,bj->bi", R.quat_to_matrix(q), v), atol=1e-12)
    np.testing.assert_allclose(R.quat_rotate_inverse(q, R.quat_rotate(q, v)), v, atol=1e-12)
    p = _random_quats(50, rng)
    np.testing.assert_allclose(R.quat_rotate(R.quat_mul(q, p), v), R.quat_rotate(q, R.quat_rotate(p, v)), atol=1e-12)
    # tan-norm = rotated x axis then rotated z axis
    tn = R.quat_to_tan_norm(q)
    np.testing.assert_allclose(tn[:, :3], R.quat_rotate(q, np.tile([1.0, 0, 0], (50, 1))), atol=1e-12)
    np.testing.assert_allclose(tn[:, 3:], R.quat_rotate(q, np.tile([0, 0, 1.0], (50, 1))), atol=1e-12)
    # heading: yaw of the rotated x axis; the heading quaternion has that yaw only
    fx = R.quat_rotate(q, np.tile([1.0, 0, 0], (50, 1)))
    np.testing.assert_allclose(R.heading_angle(q), np.arctan2(fx[:, 1], fx[:, 0]), atol=1e-12)
    hq = R.heading_quat(q)
    np.testing.assert_allclose(hq[:, :2], 0.0, atol=1e-12)
    np.testing.assert_allclose(R.heading_angle(hq), R.heading_angle(q), atol=1e-12)


def test_cross_matches_numpy_and_keeps_the_dtype():
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(7, 5, 3)), rng.normal(size=(5, 3))
    np.testing.assert_allclose(R.cross(a, b), np.cross(a, b), atol=1e-12)
    assert R.cross(a.astype(np.float32), b.astype(np.float32)).dtype == np.float32


def test_conjugate_inverts_and_does_not_touch_its_input():
    q = _random_quats(20, np.random.default_rng(5))
    before = q.copy()
    np.testing.assert_allclose(R.quat_mul(q, R.quat_conjugate(q)), R.quat_identity((20,)), atol=1e-12)
    np.testing.assert_array_equal(q, before)


def test_heading_of_a_yaw_rotation_and_its_direction():
    yaw = np.array([-3.0, -0.4, 0.0, 1.3, 3.1])
    q = R.quat_about_axis(yaw, R.Z_AXIS)
    assert q.dtype == np.float64
    np.testing.assert_allclose(R.heading_angle(q), yaw, atol=1e-12)
    np.testing.assert_allclose(R.heading_direction(q), np.stack([np.cos(yaw), np.sin(yaw)], -1), atol=1e-12)
    np.testing.assert_allclose(R.heading_quat(q), q, atol=1e-12)
    v = np.array([[1.0, 2.0]])
    np.testing.assert_allclose(R.rotate_2d(v, np.array([np.pi / 2])), [[-2.0, 1.0]], atol=1e-12)


def test_quat_to_hinge_xyz_accepts_unnormalised_quaternions():
    q = _random_quats(50, np.random.default_rng(6))
    np.testing.assert_allclose(R.quat_to_hinge_xyz(3.0 * q), R.quat_to_hinge_xyz(q), atol=1e-12)
