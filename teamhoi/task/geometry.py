"""Table geometry of the carrying task (pure numpy, no MuJoCo).

Spec 2 defines the 64 candidate contact ("perimeter") points of a table, their inward
normals and the table's `span`; spec 4 and 5 use them, expressed in world or in an agent's
heading frame. Everything here is vectorised: leading batch dimensions broadcast, the last
axis holds the vector (3), the quaternion (4, stored x, y, z, w as everywhere in the project)
or the 2D vector (2). The generic quaternion / rotation helpers are in teamhoi.rotations.

Precision: functions compute in the dtype they are given. The task code casts its inputs to
float64 once (`as_f64`) so that thresholds (contact < 0.04 m, near condition, ...) are
evaluated on well-conditioned numbers; outputs are cast back to float32 by the callers.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from teamhoi import rotations as rot

# Spec 2: K = 64 candidate contact points, inset 0.02 m from the edge, 0.03 m below the
# centre of the top (the lower edge of a 0.04 m thick top).
NUM_PERIMETER_POINTS = 64
PERIMETER_INSET = 0.02
PERIMETER_Z_LOCAL = -0.03

# Integer codes of the table kinds, as in the conformance files (`in_table_kind`).
TABLE_KIND_BOX = 0
TABLE_KIND_ROUND = 1
TABLE_KIND_CODES: dict[str, int] = {"box": TABLE_KIND_BOX, "round": TABLE_KIND_ROUND}

TableKind = Literal["box", "round"] | int


def as_f64(x: np.ndarray | float) -> np.ndarray:
    """View/copy `x` as a float64 array (the task maths' working precision)."""
    return np.asarray(x, dtype=np.float64)


def table_kind_code(kind: TableKind) -> int:
    """Map "box" / "round" (or the integer codes 0 / 1) to the integer code; error otherwise."""
    if isinstance(kind, str):
        if kind not in TABLE_KIND_CODES:
            raise ValueError(f"table kind must be one of {sorted(TABLE_KIND_CODES)}, got {kind!r}")
        return TABLE_KIND_CODES[kind]
    code = int(kind)
    if code not in (TABLE_KIND_BOX, TABLE_KIND_ROUND):
        raise ValueError(f"table kind code must be 0 (box) or 1 (round), got {kind!r}")
    return code


# ---------------------------------------------------------------------------------------------
# Perimeter points (spec 2)
# ---------------------------------------------------------------------------------------------


def _box_perimeter_xy(hx: float, hy: float, k: int) -> np.ndarray:
    """(k, 2) points at equal arc length perim/k on the rectangle |x| = hx, |y| = hy.

    Start at (-hx, -hy), run along y = -hy towards +x, then up x = +hx, back along y = +hy
    and down x = -hx: counter-clockwise seen from above (spec 2).
    """
    perim = 4.0 * (hx + hy)
    s = np.arange(k, dtype=np.float64) * (perim / k)  # arc length of each point from the start
    edges = np.array([2 * hx, 2 * hy, 2 * hx, 2 * hy])
    ends = np.cumsum(edges)
    starts = ends - edges
    # Corner where each edge starts, and its direction of travel.
    corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    dirs = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    edge = np.clip(np.searchsorted(ends, s, side="right"), 0, 3)
    along = s - starts[edge]
    return corners[edge] + along[:, None] * dirs[edge]


def _round_perimeter_xy(r: float, k: int) -> np.ndarray:
    """(k, 2) points at angle 2 pi i / k on the circle of radius r (spec 2)."""
    ang = 2.0 * np.pi * np.arange(k, dtype=np.float64) / k
    return np.stack([r * np.cos(ang), r * np.sin(ang)], axis=-1)


def inward_normals(points_xy: np.ndarray) -> np.ndarray:
    """Inward unit normals of a closed counter-clockwise polyline, shape (..., K, 2).

    Spec 2: tangent of point k = (point k+1 - point k-1) normalised, rotated +90 degrees
    ((tx, ty) -> (-ty, tx)); for a counter-clockwise order this points into the table.
    """
    tangent = np.roll(points_xy, -1, axis=-2) - np.roll(points_xy, 1, axis=-2)
    tangent = tangent / np.linalg.norm(tangent, axis=-1, keepdims=True)
    return np.stack([-tangent[..., 1], tangent[..., 0]], axis=-1)


def perimeter_points(
    kind: TableKind, size: tuple[float, float] | np.ndarray, k: int = NUM_PERIMETER_POINTS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Perimeter points of one table in its own frame (spec 2).

    Args:
        kind: "box" (rectangle / square) or "round" (or the codes 0 / 1).
        size: full (width, depth) of the top in metres; round tables give (2R, 2R).
        k: number of points (64 in the method).

    Returns:
        points_local (k, 3): on the lower edge of the top, z = -0.03, inset 0.02 m.
        normals_local (k, 2): inward unit normals (xy).
        span (2,): (hx, hy) for boxes, (r, r) for round tables (coverage normaliser, spec 5).
    """
    code = table_kind_code(kind)
    w, d = (float(v) for v in np.asarray(size, dtype=np.float64).reshape(2))
    if w <= 2 * PERIMETER_INSET or d <= 2 * PERIMETER_INSET:
        raise ValueError(f"table size must exceed twice the inset {PERIMETER_INSET} m, got {(w, d)}")
    if code == TABLE_KIND_BOX:
        hx, hy = w / 2 - PERIMETER_INSET, d / 2 - PERIMETER_INSET
        xy = _box_perimeter_xy(hx, hy, k)
        span = np.array([hx, hy])
    else:
        if abs(w - d) > 1e-6:
            raise ValueError(f"a round table needs size (2R, 2R), got {(w, d)}")
        r = w / 2 - PERIMETER_INSET
        xy = _round_perimeter_xy(r, k)
        span = np.array([r, r])
    points = np.concatenate([xy, np.full((k, 1), PERIMETER_Z_LOCAL)], axis=-1)
    return points, inward_normals(xy), span


def perimeter_points_batch(
    kinds: np.ndarray, sizes: np.ndarray, k: int = NUM_PERIMETER_POINTS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`perimeter_points` for E tables: (E, k, 3), (E, k, 2), (E, 2), float64.

    Tables that share (kind, size) are computed once (an environment batch usually holds one
    table type), so this is cheap to call every step.
    """
    kinds = np.asarray(kinds).reshape(-1)
    sizes = np.asarray(sizes, dtype=np.float64).reshape(-1, 2)
    if kinds.shape[0] != sizes.shape[0]:
        raise ValueError(f"kinds {kinds.shape} and sizes {sizes.shape} disagree on E")
    e = kinds.shape[0]
    pts = np.empty((e, k, 3))
    nrm = np.empty((e, k, 2))
    span = np.empty((e, 2))
    keys = np.concatenate([kinds.astype(np.float64)[:, None], sizes], axis=1)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    for u, key in enumerate(uniq):
        p, nl, s = perimeter_points(int(key[0]), key[1:], k)
        sel = inverse.reshape(-1) == u
        pts[sel], nrm[sel], span[sel] = p, nl, s
    return pts, nrm, span


# ---------------------------------------------------------------------------------------------
# Heading frame (quaternion and rotation helpers live in teamhoi.rotations)
# ---------------------------------------------------------------------------------------------


def to_heading_frame(yaw: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Express world (..., 3) vectors in a heading frame of yaw `yaw` (...,): rotate by -yaw."""
    c, s = np.cos(yaw), np.sin(yaw)
    x, y = v[..., 0], v[..., 1]
    out = np.empty(np.broadcast_shapes(v.shape, np.shape(yaw) + (3,)), dtype=np.result_type(v, yaw))
    np.multiply(c, x, out=out[..., 0])
    out[..., 0] += s * y
    np.multiply(c, y, out=out[..., 1])
    out[..., 1] -= s * x
    out[..., 2] = v[..., 2]
    return out


# ---------------------------------------------------------------------------------------------
# World transforms and nearest points
# ---------------------------------------------------------------------------------------------


def perimeter_to_world(
    points_local: np.ndarray, normals_local: np.ndarray, table_pos: np.ndarray, table_quat: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Perimeter points and normals of E tables in world (spec 2).

    Points (E, K, 3) are moved by the full pose; normals (E, K, 2) by the table's yaw only
    (they stay horizontal even when the table tilts).
    """
    nrm = rot.rotate_2d(normals_local, rot.heading_angle(table_quat)[:, None])
    return perimeter_points_to_world(points_local, table_pos, table_quat), nrm


def perimeter_points_to_world(points_local: np.ndarray, table_pos: np.ndarray, table_quat: np.ndarray) -> np.ndarray:
    """The points of `perimeter_to_world` alone (E, K, 3): what the object token needs (the
    learner's rebuild of it skips the normals' rotation, issue 36)."""
    world = np.matmul(points_local, np.swapaxes(rot.quat_to_matrix(table_quat), -1, -2))
    world = world.astype(np.result_type(world, table_pos), copy=False)
    # + table_pos[:, None, :], one coordinate at a time: the same sums, in loops of K values
    # instead of 3 (half the CPU of the broadcast add at K = 64; issue 36)
    for p in range(world.shape[-1]):
        world[..., p] += table_pos[:, p, None]
    return world


def world_to_table_xy(xy: np.ndarray, table_pos: np.ndarray, table_quat: np.ndarray) -> np.ndarray:
    """World xy points (E, ..., 2) in the table's yaw frame (E tables), relative to its centre."""
    e = table_pos.shape[0]
    yaw = rot.heading_angle(table_quat).reshape((e,) + (1,) * (xy.ndim - 2))
    return rot.rotate_2d(xy - table_pos[:, :2].reshape((e,) + (1,) * (xy.ndim - 2) + (2,)), -yaw)


def _nearest(query: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest of K points for every query, (E, M, C) x (E, K, C) -> index (E, M), distance.

    Squared distances are accumulated one coordinate at a time over (E, M, K) (C = 2 or 3 is
    too small for a matmul to pay off), in place in one buffer; the returned distance is that
    of the chosen point.
    """
    d2 = np.subtract(query[:, :, None, 0], points[:, None, :, 0])
    np.multiply(d2, d2, out=d2)
    diff = np.empty_like(d2)
    for c in range(1, query.shape[-1]):
        np.subtract(query[:, :, None, c], points[:, None, :, c], out=diff)
        np.multiply(diff, diff, out=diff)
        d2 += diff
    idx = np.argmin(d2, axis=-1)
    e, m = idx.shape
    best = d2.reshape(e * m, -1)[np.arange(e * m), idx.reshape(-1)].reshape(e, m)
    return idx, np.sqrt(best)


def nearest_perimeter_index(query_xy: np.ndarray, points_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest of K points by xy distance for every query (spec 5: "nearest point by xy").

    Args:
        query_xy: (E, M, 2) query positions (M = agents or agents x hands, flattened).
        points_xy: (E, K, 2) perimeter points (world xy).

    Returns: index (E, M) int64 and xy distance (E, M).
    """
    return _nearest(query_xy, points_xy)


def nearest_perimeter_index_3d(query: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest of K points by 3D distance (hands, spec 5 h_k / e_k): (E, M, 3) x (E, K, 3)."""
    return _nearest(query, points)


def gather_points(points: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """points (E, K, C) gathered at idx (E, ...) -> (E, ..., C)."""
    e, k = points.shape[:2]
    flat = points.reshape((e * k,) + points.shape[2:])
    offset = (np.arange(e) * k).reshape((e,) + (1,) * (idx.ndim - 1))
    return flat[idx + offset]
