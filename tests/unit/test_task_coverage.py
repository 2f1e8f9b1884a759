"""Exact-hull coverage (spec 5) and the generalised footprint coverage (spec 13)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from teamhoi.task import coverage as C


def _hull_exit_distance(points: np.ndarray, origin: np.ndarray, d: np.ndarray) -> float:
    """Independent reference: scipy's hull facets n.x + b <= 0; exit t = min over facets facing
    the ray of -(n.o + b) / (n.d); 0 when the origin is outside."""
    hull = ConvexHull(points)
    nrm, off = hull.equations[:, :2], hull.equations[:, 2]
    if np.any(nrm @ origin + off > 1e-12):
        return 0.0
    nd = nrm @ d
    facing = nd > 1e-12
    return float(np.min(-(nrm[facing] @ origin + off[facing]) / nd[facing]))


def test_ray_hits_match_scipy_convex_hull():
    rng = np.random.default_rng(0)
    e, m = 200, 12
    pts = rng.uniform(-1, 1, size=(e, m, 2))
    origin = rng.uniform(-0.3, 0.3, size=(e, 2))
    ang = rng.uniform(-np.pi, np.pi, size=(e, 1))
    axes = np.stack([np.concatenate([np.cos(ang), np.sin(ang)], 1), np.concatenate([-np.sin(ang), np.cos(ang)], 1)], 1)
    frame = C.CoverageFrame(origin, axes, np.ones((e, 4)))
    fast = C.coverage_ray_hits(pts, frame)
    general = C.ray_hull_hits(pts, origin, frame.directions)
    np.testing.assert_allclose(fast, general, atol=1e-9)
    for i in range(e):
        inside = _hull_exit_distance(pts[i], origin[i], frame.directions[i, 0]) > 0
        for r in range(4):
            ref = _hull_exit_distance(pts[i], origin[i], frame.directions[i, r])
            if inside:
                assert abs(general[i, r] - ref) < 1e-9, (i, r)
    # centre outside the hull: every axis has a missing side, so coverage is 0
    out = np.array([[[1.0, 1.0], [2.0, 1.0], [1.5, 2.0]]])
    f = C.default_coverage_frame(np.array([[1.0, 1.0]]))
    assert C.coverage_from_hits(C.coverage_ray_hits(out, f), f)[0] == 0.0


def test_degenerate_candidate_sets():
    f = C.default_coverage_frame(np.array([[1.0, 1.0]] * 3))
    pts = np.array(
        [
            [[-1, 0], [1, 0], [-1, 0], [1, 0]],  # a segment through the centre along x (duplicates)
            [[0, 0], [0, 0], [0, 0], [0, 0]],  # all at the centre
            [[-1, 0], [-0.5, 0], [0.5, 0], [1, 0]],  # collinear along x
        ],
        dtype=float,
    )
    hits = C.coverage_ray_hits(pts, f)
    np.testing.assert_allclose(hits[0], [1, 1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(hits[1], [0, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(hits[2], [1, 1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(C.ray_hull_hits(pts, np.zeros((3, 2)), f.directions), hits, atol=1e-12)


def test_principal_axes_of_a_rectangle_and_a_rotated_one():
    x, y = np.meshgrid(np.linspace(-1.0, 1.0, 41), np.linspace(-0.4, 0.4, 17))
    samples = np.stack([x.ravel(), y.ravel()], 1)
    com, axes = C.principal_axes(samples)
    np.testing.assert_allclose(com, 0.0, atol=1e-12)
    np.testing.assert_allclose(np.abs(axes[0]), [1.0, 0.0], atol=1e-9)  # u1 along the long side
    a = 0.6
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    _, axes_r = C.principal_axes(samples @ rot.T + [3.0, -1.0])
    np.testing.assert_allclose(np.abs(axes_r[0] @ rot[:, 0]), 1.0, atol=1e-9)
    np.testing.assert_allclose(axes_r[0] @ axes_r[1], 0.0, atol=1e-12)


def test_non_uniform_mass_moves_the_centre_and_the_extents():
    x, y = np.meshgrid(np.linspace(-1.0, 1.0, 41), np.linspace(-0.5, 0.5, 21))
    samples = np.stack([x.ravel(), y.ravel()], 1)
    mass = np.where(samples[:, 0] > 0, 3.0, 1.0)  # right half three times heavier
    f = C.coverage_frame_from_footprint(samples, mass)
    np.testing.assert_allclose(f.com[0], [0.25, 0.0], atol=0.01)  # (3 * 0.5 - 0.5) / 4
    ext = f.extents[0]  # +u1, -u1, +u2, -u2 (u1 = +x by the sign rule)
    np.testing.assert_allclose(ext[0] + ext[1], 2.0, atol=1e-9)
    assert ext[0] < ext[1]


def test_l_shape_extents_use_the_hull():
    # L: the square [0,2]^2 minus [1,2]^2; its hull is cut by the segment (2,1)-(1,2)
    g = np.linspace(0, 2, 81)
    x, y = np.meshgrid(g, g)
    s = np.stack([x.ravel(), y.ravel()], 1)
    s = s[~((s[:, 0] > 1) & (s[:, 1] > 1))]
    f = C.coverage_frame_from_footprint(s)
    com = f.com[0]
    np.testing.assert_allclose(com, [5 / 6, 5 / 6], atol=0.02)  # centroid of the L
    # the diagonal is a principal axis by symmetry; towards (1, 1) the ray leaves through the
    # hull's cut edge x + y = 3 (not the L's notch), at t = (3 - 2 * com_x) / sqrt(2)
    diag = np.array([1.0, 1.0]) / np.sqrt(2)
    r = int(np.argmax(f.directions[0] @ diag))
    np.testing.assert_allclose(f.directions[0, r], diag, atol=1e-6)
    np.testing.assert_allclose(f.extents[0, r], (3 - 2 * com[0]) / np.sqrt(2), atol=0.03)


def test_r_cov_works_with_a_custom_frame():
    """Agents covering the hull of a footprint fully score 1 in its own frame."""
    from teamhoi.task import geometry as geo
    from teamhoi.task.rewards import r_cov

    pts, _, span = geo.perimeter_points("box", (2.0, 1.2))
    frame = C.coverage_frame_from_footprint(pts[:, :2])
    np.testing.assert_allclose(frame.extents[0], [span[0], span[0], span[1], span[1]], atol=2e-3)
    near = np.array([[16, 32, 48, 0]])  # near the four corners
    val_default = r_cov(near, pts[None], C.default_coverage_frame(span[None]))
    val_custom = r_cov(near, pts[None], frame)
    np.testing.assert_allclose(val_custom, val_default, atol=5e-3)


def test_convex_hull_2d_matches_scipy():
    rng = np.random.default_rng(5)
    pts = rng.normal(size=(300, 2))
    hull = C.convex_hull_2d(pts)
    ref = pts[ConvexHull(pts).vertices]
    assert len(hull) == len(ref)
    assert {tuple(np.round(p, 12)) for p in hull} == {tuple(np.round(p, 12)) for p in ref}
    x, y = hull[:, 0], hull[:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0  # counter-clockwise


def test_frame_validation():
    with pytest.raises(ValueError, match="CoverageFrame.extents"):
        C.CoverageFrame(np.zeros((1, 2)), np.eye(2)[None], np.zeros((1, 4)))
    with pytest.raises(ValueError, match="masses"):
        C.principal_axes(np.zeros((3, 2)), np.ones(2))
