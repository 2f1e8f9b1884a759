"""Principal-axes coverage with the exact convex hull (spec 5) and its generalisation to
arbitrary footprints and mass distributions (spec 13). Pure numpy, vectorised over E scenes.

Coverage asks how well the agents' grip points surround the object's centre of mass along
its principal axes: rays from the centre of mass along +u1, -u1, +u2, -u2 are cast against
the convex hull of the grip candidates, and each hit distance is compared with the object's
own extent on that side.

Exact hull without building it: the farthest point of the convex hull of a point set along a
ray is attained on a segment between two of the points (the hull's exit edge is such a
segment, and every such segment lies inside the hull). So the hit distance along a ray is
the largest ray parameter over all pairwise segments (and single points lying on the ray).
For the <= 2n = 16 candidates of spec 5 this is 120 segments per scene, evaluated for all
scenes and the four rays in one broadcast: no per-scene loop, no sorting, and robust for
collinear and duplicate points. If the centre is outside the hull, at least one ray of each
axis misses (a line through an outside point cannot cross a convex set on both sides of the
point), so that axis scores 0, which is the spec's "0 if the hull does not enclose the
centre on that side".
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

_EPS = 1e-9


@dataclass
class CoverageFrame:
    """Coverage axes of E objects in their own (table) frame (spec 13).

    com (E, 2): centre of mass; axes (E, 2, 2): rows u1 (smallest planar inertia, the long
    axis) and u2 = u1 rotated +90 degrees; extents (E, 4): distance from the centre of mass
    to the footprint's convex hull along +u1, -u1, +u2, -u2.
    """

    com: np.ndarray
    axes: np.ndarray
    extents: np.ndarray

    def __post_init__(self) -> None:
        e = self.com.shape[0]
        for name, shape in (("com", (e, 2)), ("axes", (e, 2, 2)), ("extents", (e, 4))):
            if getattr(self, name).shape != shape:
                raise ValueError(f"CoverageFrame.{name} must be {shape}, got {getattr(self, name).shape}")
        if np.any(self.extents <= 0):
            raise ValueError(
                "CoverageFrame.extents must be > 0 (the centre of mass must lie inside the footprint hull)"
            )

    @property
    def directions(self) -> np.ndarray:
        """(E, 4, 2): +u1, -u1, +u2, -u2."""
        u1, u2 = self.axes[:, 0], self.axes[:, 1]
        return np.stack([u1, -u1, u2, -u2], axis=1)

    def broadcast(self, e: int) -> CoverageFrame:
        """Repeat a one-object frame (E = 1) for e scenes."""
        if self.com.shape[0] != 1:
            raise ValueError(f"broadcast needs a frame of one object, got E = {self.com.shape[0]}")
        return CoverageFrame(
            np.repeat(self.com, e, axis=0), np.repeat(self.axes, e, axis=0), np.repeat(self.extents, e, axis=0)
        )


def default_coverage_frame(span: np.ndarray) -> CoverageFrame:
    """Frame of the symmetric tables of spec 2: centre of mass at the table centre, axes the
    table's x and y, extents the span (hx, hy) or (r, r) on both sides (spec 5)."""
    span = np.asarray(span, dtype=np.float64).reshape(-1, 2)
    e = span.shape[0]
    axes = np.broadcast_to(np.eye(2), (e, 2, 2)).copy()
    extents = np.stack([span[:, 0], span[:, 0], span[:, 1], span[:, 1]], axis=1)
    return CoverageFrame(np.zeros((e, 2)), axes, extents)


@functools.lru_cache(maxsize=64)
def _pairs(m: int) -> tuple[np.ndarray, np.ndarray]:
    i, j = np.triu_indices(m, k=1)
    return i, j


def ray_hull_hits(points: np.ndarray, origin: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Distance from `origin` to the far boundary of conv(points) along each direction.

    Args:
        points: (E, M, 2) point sets (duplicates and collinear points allowed).
        origin: (E, 2) ray origins.
        directions: (E, R, 2) unit ray directions.

    Returns: (E, R) the largest t >= 0 with origin + t d in the hull; 0 where the ray misses.
    """
    e, m = points.shape[:2]
    o = origin[:, None, None, :]  # (E, 1, 1, 2)
    d = directions[:, :, None, :]  # (E, R, 1, 2)
    # Single points on the ray (covers M = 1 and hulls that are a segment along the ray).
    rel = points[:, None, :, :] - o  # (E, 1, M, 2)
    along = np.sum(rel * d, axis=-1)  # (E, R, M)
    across = rel[..., 0] * d[..., 1] - rel[..., 1] * d[..., 0]
    on_ray = (np.abs(across) <= 1e-7 * np.maximum(1.0, np.abs(along))) & (along >= 0)
    best = np.where(on_ray, along, 0.0).max(axis=-1)  # (E, R)
    if m < 2:
        return best
    i, j = _pairs(m)
    a = points[:, i][:, None]  # (E, 1, P, 2)
    ab = points[:, j][:, None] - a
    ao = a - o
    denom = d[..., 0] * ab[..., 1] - d[..., 1] * ab[..., 0]  # cross(d, ab), (E, R, P)
    safe = np.where(np.abs(denom) > _EPS, denom, 1.0)
    t = (ao[..., 0] * ab[..., 1] - ao[..., 1] * ab[..., 0]) / safe  # cross(ao, ab) / denom
    s = (ao[..., 0] * d[..., 1] - ao[..., 1] * d[..., 0]) / safe  # cross(ao, d) / denom
    ok = (np.abs(denom) > _EPS) & (s >= -1e-9) & (s <= 1.0 + 1e-9) & (t >= 0.0)
    return np.maximum(best, np.where(ok, t, 0.0).max(axis=-1))


def _axis_hits(along: np.ndarray, across: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Far hull boundary along +axis and -axis from the origin, for points given by their
    coordinates along the axis and across it, (E, M) each. Returns two (E,) arrays.

    A segment between points a and b crosses the axis line where `across` changes sign, at
    along-coordinate a + (b - a) * across_a / (across_a - across_b); points lying on the line
    count themselves. The far hit on each side is the extreme crossing on that side.
    """
    e, m = along.shape
    on_line = np.abs(across) <= 1e-12
    plus = np.where(on_line, np.maximum(along, 0.0), 0.0).max(axis=1)
    minus = np.where(on_line, np.maximum(-along, 0.0), 0.0).max(axis=1)
    if m < 2:
        return plus, minus
    i, j = _pairs(m)
    xa, xb, ya, yb = along[:, i], along[:, j], across[:, i], across[:, j]
    denom = ya - yb
    crosses = (ya * yb <= 0.0) & (np.abs(denom) > 1e-12)
    x = xa + (xb - xa) * ya / np.where(crosses, denom, 1.0)
    plus = np.maximum(plus, np.where(crosses, x, 0.0).max(axis=1))
    minus = np.maximum(minus, np.where(crosses, -x, 0.0).max(axis=1))
    return plus, minus


def coverage_ray_hits(candidates: np.ndarray, frame: CoverageFrame) -> np.ndarray:
    """(E, 4) hull hit distances along +u1, -u1, +u2, -u2 from the centre of mass.

    Same result as `ray_hull_hits` with the frame's four directions, but the candidates are
    first expressed in (u1, u2) coordinates about the centre of mass, so each axis needs one
    intercept per segment (this runs every control step for every environment).
    """
    rel = candidates - frame.com[:, None, :]
    c1 = np.einsum("emc,ec->em", rel, frame.axes[:, 0])
    c2 = np.einsum("emc,ec->em", rel, frame.axes[:, 1])
    p1, m1 = _axis_hits(c1, c2)
    p2, m2 = _axis_hits(c2, c1)
    return np.stack([p1, m1, p2, m2], axis=1)


def coverage_from_hits(hits: np.ndarray, frame: CoverageFrame) -> np.ndarray:
    """r_cov (E,) from the four hit distances: ratio to the extent on each side, the worse side
    per axis, the mean over the two axes (spec 5)."""
    ratio = hits / frame.extents
    per_axis = np.minimum(ratio[:, 0::2], ratio[:, 1::2])  # (E, 2): min(+u1, -u1), min(+u2, -u2)
    return per_axis.mean(axis=1)


def principal_axes(samples: np.ndarray, masses: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Centre of mass (2,) and axes (2, 2) (rows u1, u2) of a planar footprint (spec 13).

    Ixx = sum m y^2, Iyy = sum m x^2, Ixy = -sum m x y about the centre of mass; u1 is the
    eigenvector of the smallest eigenvalue (the axis the mass is spread along), u2 = u1
    rotated +90 degrees. u1 is signed to have a non-negative x (then y) component so the
    result is deterministic. When the inertia is isotropic (a disc, a square) every axis is
    principal; the table's own x axis is then used and this is logged.
    """
    x = np.asarray(samples, dtype=np.float64).reshape(-1, 2)
    m = np.ones(len(x)) if masses is None else np.asarray(masses, dtype=np.float64).reshape(-1)
    if m.shape[0] != x.shape[0]:
        raise ValueError(f"masses must have one entry per sample ({x.shape[0]}), got {m.shape[0]}")
    if np.any(m < 0) or m.sum() <= 0:
        raise ValueError("masses must be >= 0 with a positive sum")
    com = (m[:, None] * x).sum(axis=0) / m.sum()
    c = x - com
    ixx, iyy, ixy = np.sum(m * c[:, 1] ** 2), np.sum(m * c[:, 0] ** 2), -np.sum(m * c[:, 0] * c[:, 1])
    inertia = np.array([[ixx, ixy], [ixy, iyy]])
    evals, evecs = np.linalg.eigh(inertia)
    if abs(evals[1] - evals[0]) <= 1e-9 * max(abs(evals[1]), 1e-12):
        log.info("isotropic planar inertia: using the object's x axis as u1 (spec 13)")
        u1 = np.array([1.0, 0.0])
    else:
        u1 = evecs[:, 0]
        if u1[0] < -1e-12 or (abs(u1[0]) <= 1e-12 and u1[1] < 0):
            u1 = -u1
    u2 = np.array([-u1[1], u1[0]])
    return com, np.stack([u1, u2])


def convex_hull_2d(points: np.ndarray) -> np.ndarray:
    """Vertices (H, 2) of the convex hull of one planar point set, counter-clockwise
    (Andrew's monotone chain; collinear points dropped). Used once per object shape, not per
    step, so a Python loop is fine."""
    pts = np.unique(np.asarray(points, dtype=np.float64).reshape(-1, 2), axis=0)  # sorted by x, then y
    if len(pts) <= 2:
        return pts

    def half(seq: np.ndarray) -> list[np.ndarray]:
        chain: list[np.ndarray] = []
        for p in seq:
            while len(chain) >= 2:
                a, b = chain[-2], chain[-1]
                if (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]) > 1e-12:
                    break
                chain.pop()
            chain.append(p)
        return chain

    lower, upper = half(pts), half(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


def coverage_frame_from_footprint(
    samples: np.ndarray, masses: np.ndarray | None = None, boundary: np.ndarray | None = None
) -> CoverageFrame:
    """Coverage frame (E = 1) of an arbitrary footprint (spec 13).

    Args:
        samples: (M, 2) points sampling the horizontal footprint (object frame).
        masses: (M,) optional mass weights (non-uniform mass moves the centre of mass).
        boundary: (B, 2) boundary points whose convex hull gives the extents (defaults to
            `samples`); concave shapes such as an L are measured against their hull.
    """
    com, axes = principal_axes(samples, masses)
    bnd = np.asarray(samples if boundary is None else boundary, dtype=np.float64).reshape(-1, 2)
    bnd = convex_hull_2d(bnd)[None]  # the pairwise ray test is quadratic: keep only hull vertices
    dirs = np.stack([axes[0], -axes[0], axes[1], -axes[1]])[None]
    extents = ray_hull_hits(bnd, com[None], dirs)
    return CoverageFrame(com[None], axes[None], extents)
