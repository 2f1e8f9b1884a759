"""Perimeter points, normals, world and heading-frame transforms of teamhoi.task.geometry (spec 2, 4)."""

from __future__ import annotations

import numpy as np
import pytest

from teamhoi import rotations as rot
from teamhoi.task import geometry as geo


def _random_quats(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    q = rng.normal(size=shape + (4,))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def test_box_points_start_bottom_left_and_run_counter_clockwise():
    pts, nrm, span = geo.perimeter_points("box", (2.0, 1.2))
    hx, hy = 1.0 - 0.02, 0.6 - 0.02
    assert pts.shape == (64, 3) and nrm.shape == (64, 2)
    np.testing.assert_allclose(span, [hx, hy])
    np.testing.assert_allclose(pts[0], [-hx, -hy, -0.03])
    np.testing.assert_allclose(pts[:, 2], -0.03)
    # every point on the inset rectangle, equal arc length perim / 64 between neighbours
    on_edge = np.isclose(np.abs(pts[:, 0]), hx) | np.isclose(np.abs(pts[:, 1]), hy)
    assert on_edge.all()
    step = 4 * (hx + hy) / 64
    assert np.isclose(pts[1, 0] - pts[0, 0], step) and np.isclose(pts[1, 1], -hy)  # along y = -hy, +x
    # counter-clockwise: positive signed area (shoelace)
    x, y = pts[:, 0], pts[:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0


def test_square_corners_and_mid_sides():
    pts, nrm, _ = geo.perimeter_points("box", (1.6, 1.6))
    h = 0.78
    np.testing.assert_allclose(pts[[0, 16, 32, 48], :2], [[-h, -h], [h, -h], [h, h], [-h, h]], atol=1e-12)
    np.testing.assert_allclose(pts[[8, 24, 40, 56], :2], [[0, -h], [h, 0], [0, h], [-h, 0]], atol=1e-12)
    # mid-side normals point straight in; corner normals diagonally in
    np.testing.assert_allclose(nrm[[8, 24, 40, 56]], [[0, 1], [-1, 0], [0, -1], [1, 0]], atol=1e-12)
    np.testing.assert_allclose(nrm[0], [np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)


def test_round_points_angles_and_inward_normals():
    pts, nrm, span = geo.perimeter_points("round", (2.0, 2.0))
    r = 0.98
    np.testing.assert_allclose(span, [r, r])
    ang = 2 * np.pi * np.arange(64) / 64
    np.testing.assert_allclose(pts[:, :2], np.stack([r * np.cos(ang), r * np.sin(ang)], -1), atol=1e-12)
    np.testing.assert_allclose(nrm, -pts[:, :2] / r, atol=1e-12)  # radial, pointing in


@pytest.mark.parametrize("kind,size", [("box", (1.6, 1.6)), ("box", (3.0, 1.4)), ("round", (2.4, 2.4))])
def test_normals_point_into_the_table(kind, size):
    pts, nrm, _ = geo.perimeter_points(kind, size)
    assert np.allclose(np.linalg.norm(nrm, axis=-1), 1.0)
    inside = pts[:, :2] + 0.05 * nrm
    outside = pts[:, :2] - 0.05 * nrm
    assert (np.linalg.norm(inside, axis=-1) < np.linalg.norm(outside, axis=-1)).all()


def test_bad_table_inputs_name_the_allowed_values():
    with pytest.raises(ValueError, match="box"):
        geo.perimeter_points("hexagon", (1.0, 1.0))
    with pytest.raises(ValueError, match="round"):
        geo.perimeter_points("round", (2.0, 1.0))
    with pytest.raises(ValueError, match="0 \\(box\\) or 1 \\(round\\)"):
        geo.table_kind_code(3)


def test_batch_matches_single_tables():
    kinds = np.array([0, 1, 0, 0])
    sizes = np.array([[1.6, 1.6], [2.0, 2.0], [2.0, 1.2], [1.6, 1.6]])
    pts, nrm, span = geo.perimeter_points_batch(kinds, sizes)
    for i in range(4):
        p, nl, s = geo.perimeter_points(int(kinds[i]), sizes[i])
        np.testing.assert_array_equal(pts[i], p)
        np.testing.assert_array_equal(nrm[i], nl)
        np.testing.assert_array_equal(span[i], s)


def test_world_transform_points_full_pose_normals_yaw_only():
    pts, nrm, _ = geo.perimeter_points("box", (2.0, 1.2))
    yaw = 0.7
    tilt = rot.quat_mul(rot.quat_about_axis(np.array(yaw), rot.Z_AXIS), np.array([np.sin(0.05), 0, 0, np.cos(0.05)]))
    pos = np.array([[1.0, -2.0, 0.85]])
    wp, wn = geo.perimeter_to_world(pts[None], nrm[None], pos, tilt[None])
    np.testing.assert_allclose(wp[0], rot.quat_rotate(tilt[None], pts) + pos, atol=1e-12)
    np.testing.assert_allclose(wn[0], rot.rotate_2d(nrm, np.array(yaw)), atol=1e-9)
    assert np.allclose(np.linalg.norm(wn, axis=-1), 1.0)


def test_heading_frame_is_the_inverse_heading_rotation():
    rng = np.random.default_rng(0)
    q = _random_quats(rng, (50,))
    v = rng.normal(size=(50, 3))
    np.testing.assert_allclose(
        geo.to_heading_frame(rot.heading_angle(q), v), rot.quat_rotate(rot.heading_quat_inv(q), v), atol=1e-12
    )


def test_nearest_point_by_xy_and_3d():
    pts, _, _ = geo.perimeter_points("box", (1.6, 1.6))
    rim = pts[None]
    q = np.array([[[0.0, -2.0, 5.0], [0.9, 0.0, -0.03]]])  # far below side 0 / just outside the x = +h side
    idx, dist = geo.nearest_perimeter_index(q[..., :2], rim[..., :2])
    assert idx.tolist() == [[8, 24]]
    np.testing.assert_allclose(dist, [[2.0 - 0.78, 0.12]], atol=1e-12)
    idx3, dist3 = geo.nearest_perimeter_index_3d(q, rim)
    assert idx3[0, 1] == 24
    np.testing.assert_allclose(dist3[0, 0], np.hypot(2.0 - 0.78, 5.03), atol=1e-12)
