"""Vectorised rotation helpers (numpy, quaternions stored (x, y, z, w) as in the spec).

Every function accepts arbitrary leading batch dimensions and works in float64 internally
when given float64 (callers cast to float32 at the feature boundary). The hinge helpers
encode the MuJoCo convention used by our humanoid (spec 6): a 3-DoF joint is three hinges
about the parent-aligned x, y, z axes in sequence, so the joint rotation is
R = Rx(a) @ Ry(b) @ Rz(c) (intrinsic x-y-z), and `quat_to_hinge_xyz` is its exact inverse.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-9


def quat_identity(shape: tuple[int, ...] = (), dtype=np.float64) -> np.ndarray:
    q = np.zeros(shape + (4,), dtype=dtype)
    q[..., 3] = 1.0
    return q


def quat_normalize(q: np.ndarray) -> np.ndarray:
    return q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate = inverse for unit quaternions."""
    out = q.copy()
    out[..., :3] = -out[..., :3]
    return out


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b (apply b first, then a)."""
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    # filled in place: np.stack of the four components costs more than the arithmetic here
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b))
    out[..., 0] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 1] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 2] = aw * bz + ax * by - ay * bx + az * bw
    out[..., 3] = aw * bw - ax * bx - ay * by - az * bz
    return out


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product on the last axis (faster than np.cross for large batches)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b))
    out[..., 0] = ay * bz - az * by
    out[..., 1] = az * bx - ax * bz
    out[..., 2] = ax * by - ay * bx
    return out


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    u = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def quat_rotate_inv(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate v by the inverse of q (world -> frame of q)."""
    return quat_rotate(quat_conj(q), v)


def quat_canonical(q: np.ndarray) -> np.ndarray:
    """The representative with w >= 0 (q and -q are the same rotation)."""
    return np.where(q[..., 3:4] < 0.0, -q, q)


def quat_from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    angle = np.asarray(angle, dtype=np.float64)
    half = 0.5 * angle[..., None]
    return np.concatenate((axis * np.sin(half), np.cos(half)), axis=-1)


def quat_about_axis(angle: np.ndarray, axis_index: int) -> np.ndarray:
    """Rotation by `angle` about the unit axis x (0), y (1) or z (2)."""
    angle = np.asarray(angle, dtype=np.float64)
    q = np.zeros(angle.shape + (4,), dtype=np.float64)
    q[..., axis_index] = np.sin(0.5 * angle)
    q[..., 3] = np.cos(0.5 * angle)
    return q


def quat_to_axis_angle(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(axis (..., 3), angle (...,) in [0, pi]); axis is x for the identity."""
    q = quat_canonical(quat_normalize(q))
    s = np.linalg.norm(q[..., :3], axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 3])
    axis = np.where(s[..., None] > _EPS, q[..., :3] / np.maximum(s, _EPS)[..., None], np.array([1.0, 0.0, 0.0]))
    return axis, angle


def quat_to_exp_map(q: np.ndarray) -> np.ndarray:
    """Rotation vector axis * angle, angle in [0, pi] (the reference's 3-DoF joint value)."""
    axis, angle = quat_to_axis_angle(q)
    return axis * angle[..., None]


def exp_map_to_quat(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1)
    axis = np.where(angle[..., None] > _EPS, v / np.maximum(angle, _EPS)[..., None], np.array([1.0, 0.0, 0.0]))
    return quat_from_axis_angle(axis, angle)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    q = quat_normalize(q)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        (
            np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)), axis=-1),
            np.stack((2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)), axis=-1),
            np.stack((2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)), axis=-1),
        ),
        axis=-2,
    )


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions, branch-free-ish (Shepperd's method)."""
    m = np.asarray(m, dtype=np.float64)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    candidates = np.stack(
        (
            # largest component w
            np.stack((m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], 1 + trace), -1),
            # largest x
            np.stack((1 + m00 - m11 - m22, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]), -1),
            # largest y
            np.stack((m[..., 0, 1] + m[..., 1, 0], 1 - m00 + m11 - m22, m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]), -1),
            # largest z
            np.stack((m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m00 - m11 + m22, m[..., 1, 0] - m[..., 0, 1]), -1),
        ),
        axis=-2,
    )
    choice = np.argmax(np.stack((trace, m00, m11, m22), -1), axis=-1)
    q = np.take_along_axis(candidates, choice[..., None, None], axis=-2)[..., 0, :]
    return quat_canonical(quat_normalize(q))


def quat_slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation along the shorter arc; t broadcasts as (..., 1) or (...,)."""
    t = np.asarray(t, dtype=np.float64)
    if t.ndim == q0.ndim - 1:
        t = t[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0.0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-6
    w0 = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / np.where(small, 1.0, sin_theta))
    w1 = np.where(small, t, np.sin(t * theta) / np.where(small, 1.0, sin_theta))
    return quat_normalize(w0 * q0 + w1 * q1)


def tan_norm(q: np.ndarray) -> np.ndarray:
    """6D 'tangent-normal' rotation feature: R(1,0,0) followed by R(0,0,1) (spec 4), i.e. the
    first and third columns of the rotation matrix of the unit quaternion q."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (6,), dtype=np.result_type(q, 1.0))
    out[..., 0] = 1 - 2 * (y * y + z * z)
    out[..., 1] = 2 * (x * y + z * w)
    out[..., 2] = 2 * (x * z - y * w)
    out[..., 3] = 2 * (x * z + y * w)
    out[..., 4] = 2 * (y * z - x * w)
    out[..., 5] = 1 - 2 * (x * x + y * y)
    return out


def heading_angle(q: np.ndarray) -> np.ndarray:
    """Yaw = atan2 of the rotated x axis's y and x components (spec 4)."""
    x_axis = quat_rotate(q, np.broadcast_to(np.array([1.0, 0.0, 0.0]), q.shape[:-1] + (3,)))
    return np.arctan2(x_axis[..., 1], x_axis[..., 0])


def heading_quat(q: np.ndarray) -> np.ndarray:
    return quat_about_axis(heading_angle(q), 2)


def heading_quat_inv(q: np.ndarray) -> np.ndarray:
    return quat_about_axis(-heading_angle(q), 2)


# ---- hinge decomposition (MuJoCo's three hinges x, y, z in sequence) -------------------------


def hinge_xyz_to_quat(angles: np.ndarray) -> np.ndarray:
    """(..., 3) hinge angles (a, b, c) -> quaternion of Rx(a) Ry(b) Rz(c).

    MuJoCo composes the joints of one body in their order of declaration, each about its
    axis in the frame left by the previous ones, so hinges x, y, z give exactly this product.
    """
    angles = np.asarray(angles, dtype=np.float64)
    qx = quat_about_axis(angles[..., 0], 0)
    qy = quat_about_axis(angles[..., 1], 1)
    qz = quat_about_axis(angles[..., 2], 2)
    return quat_mul(quat_mul(qx, qy), qz)


def quat_to_hinge_xyz(q: np.ndarray) -> np.ndarray:
    """Exact inverse of `hinge_xyz_to_quat` on the branch b in [-pi/2, pi/2].

    With R = Rx(a) Ry(b) Rz(c): R[0,2] = sin b, R[1,2] = -sin a cos b, R[2,2] = cos a cos b,
    R[0,1] = -cos b sin c, R[0,0] = cos b cos c. At the gimbal lock (cos b ~ 0) a and c are
    not separable; we put the whole twist in a (c = 0), a valid exact solution.
    """
    m = quat_to_matrix(q)
    sb = np.clip(m[..., 0, 2], -1.0, 1.0)
    b = np.arcsin(sb)
    cb = np.sqrt(np.maximum(0.0, 1.0 - sb * sb))
    locked = cb < 1e-6
    a = np.where(locked, np.arctan2(m[..., 2, 1], m[..., 1, 1]), np.arctan2(-m[..., 1, 2], m[..., 2, 2]))
    c = np.where(locked, 0.0, np.arctan2(-m[..., 0, 1], m[..., 0, 0]))
    return np.stack((a, b, c), axis=-1)


def quat_y_angle(q: np.ndarray) -> np.ndarray:
    """Angle of a 1-DoF (y-axis) joint: the rotation angle times the axis's y component.

    This is the reference implementation's convention (conformance README) and is exact when
    the rotation is purely about y, which every 1-DoF joint of our humanoid is.
    """
    axis, angle = quat_to_axis_angle(q)
    return angle * axis[..., 1]


def wrap_angle(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi
