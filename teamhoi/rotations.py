"""Quaternion and rotation helpers of the whole project (numpy; quaternions (x, y, z, w)).

The one home of every generic rotation helper: sim, task and motion all import from here, so
this module imports nothing from the rest of teamhoi (it must stay a leaf).

Conventions:
- Quaternions are stored (x, y, z, w) as in the spec (MuJoCo's (w, x, y, z) is converted at
  the sim boundary, teamhoi.sim.humanoid.wxyz_to_xyzw). Every function takes arbitrary leading
  batch dimensions; the last axis holds the quaternion (4), the vector (3) or the 2D vector (2).
- Precision: the arithmetic helpers compute in the dtype they are given (callers cast to
  float64 where thresholds or long chains need it, and back to float32 at the feature
  boundary); the constructors from angles / axes / matrices return float64.
- Speed: the hot helpers (quat_mul, cross, quat_to_matrix, quat_to_tan_norm, heading_angle)
  fill one preallocated array component by component. np.stack / np.cross have a fixed cost
  that dominates for the small batches of an environment step; the products and sums are
  the same, so the results are too.
- Hinges: a 3-DoF joint of our humanoid (spec 6) is three MuJoCo hinges about the
  parent-aligned x, y, z axes in sequence, so the joint rotation is R = Rx(a) @ Ry(b) @ Rz(c)
  (intrinsic x-y-z); `quat_to_hinge_xyz` is the exact inverse of `hinge_xyz_to_quat`.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-9

# Axis indices for `quat_about_axis`.
X_AXIS, Y_AXIS, Z_AXIS = 0, 1, 2


# ---- basic algebra ----------------------------------------------------------------------------


def quat_identity(shape: tuple[int, ...] = (), dtype=np.float64) -> np.ndarray:
    q = np.zeros(shape + (4,), dtype=dtype)
    q[..., 3] = 1.0
    return q


def quat_normalize(q: np.ndarray) -> np.ndarray:
    return q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate (= inverse for unit quaternions) of (..., 4) quaternions."""
    out = np.array(q, copy=True)
    out[..., :3] = -out[..., :3]
    return out


def quat_canonical(q: np.ndarray) -> np.ndarray:
    """The representative with w >= 0 (q and -q are the same rotation)."""
    return np.where(q[..., 3:4] < 0.0, -q, q)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (..., 4) quaternions (apply b first, then a)."""
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b))
    out[..., 0] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 1] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 2] = aw * bz + ax * by - ay * bx + az * bw
    out[..., 3] = aw * bw - ax * bx - ay * by - az * bz
    return out


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis, componentwise (np.cross has a large fixed cost for the small
    arrays of an environment step; the products and differences are the same)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) vectors by (..., 4) unit quaternions: v' = q v q^-1."""
    qv = q[..., :3]
    w = q[..., 3:4]
    t = 2.0 * cross(qv, v)
    return v + w * t + cross(qv, t)


def quat_rotate_inverse(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) vectors by the inverse of q (world -> frame of q)."""
    return quat_rotate(quat_conjugate(q), v)


# ---- axis-angle, exponential map, matrices, slerp ---------------------------------------------


def quat_from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    angle = np.asarray(angle, dtype=np.float64)
    half = 0.5 * angle[..., None]
    return np.concatenate((axis * np.sin(half), np.cos(half)), axis=-1)


def quat_about_axis(angle: np.ndarray, axis_index: int) -> np.ndarray:
    """Rotation by `angle` (..., radians) about the unit axis x (0), y (1) or z (2); float64.

    `quat_about_axis(yaw, Z_AXIS)` is the yaw-only (heading) rotation."""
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
    """Rotation matrices (..., 3, 3) of (..., 4) UNIT quaternions (normalise first otherwise)."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m = np.empty(q.shape[:-1] + (3, 3), dtype=np.result_type(q, 1.0))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - w * z)
    m[..., 0, 2] = 2 * (x * z + w * y)
    m[..., 1, 0] = 2 * (x * y + w * z)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - w * x)
    m[..., 2, 0] = 2 * (x * z - w * y)
    m[..., 2, 1] = 2 * (y * z + w * x)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions, branch-free-ish (Shepperd's method)."""
    m = np.asarray(m, dtype=np.float64)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    candidates = np.stack(
        (
            # largest component w
            np.stack(
                (m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], 1 + trace), -1
            ),
            # largest x
            np.stack(
                (
                    1 + m00 - m11 - m22,
                    m[..., 0, 1] + m[..., 1, 0],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 2, 1] - m[..., 1, 2],
                ),
                -1,
            ),
            # largest y
            np.stack(
                (
                    m[..., 0, 1] + m[..., 1, 0],
                    1 - m00 + m11 - m22,
                    m[..., 1, 2] + m[..., 2, 1],
                    m[..., 0, 2] - m[..., 2, 0],
                ),
                -1,
            ),
            # largest z
            np.stack(
                (
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 1, 2] + m[..., 2, 1],
                    1 - m00 - m11 + m22,
                    m[..., 1, 0] - m[..., 0, 1],
                ),
                -1,
            ),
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


# ---- observation features and heading (spec 4, 5, 6) ------------------------------------------


def quat_to_tan_norm(q: np.ndarray) -> np.ndarray:
    """6D "tangent-normal" rotation features (spec 4): R(1,0,0) followed by R(0,0,1), i.e.
    columns 0 and 2 of the rotation matrix of the unit quaternion q, written out (faster than
    two quat_rotate calls)."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (6,), dtype=np.result_type(q, 1.0))
    out[..., 0] = 1 - 2 * (y * y + z * z)
    out[..., 1] = 2 * (x * y + w * z)
    out[..., 2] = 2 * (x * z - w * y)
    out[..., 3] = 2 * (x * z + w * y)
    out[..., 4] = 2 * (y * z - w * x)
    out[..., 5] = 1 - 2 * (x * x + y * y)
    return out


def heading_angle(q: np.ndarray) -> np.ndarray:
    """Yaw (...,) of (..., 4) quaternions: atan2 of the rotated x axis's y and x (spec 4).

    The rotated x axis is column 0 of the rotation matrix, written out (the same numbers as
    quat_rotate(q, (1, 0, 0)) at a fraction of the cost)."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    fx = 1 - 2 * (y * y + z * z)
    fy = 2 * (x * y + w * z)
    return np.arctan2(fy, fx)


def heading_direction(q: np.ndarray) -> np.ndarray:
    """Unit xy heading direction (..., 2) of (..., 4) quaternions (f of spec 5)."""
    yaw = heading_angle(q)
    out = np.empty(yaw.shape + (2,), dtype=yaw.dtype)
    out[..., 0] = np.cos(yaw)
    out[..., 1] = np.sin(yaw)
    return out


def heading_quat(q: np.ndarray) -> np.ndarray:
    """Yaw-only quaternion (..., 4) of (..., 4) quaternions (the heading rotation), float64."""
    return quat_about_axis(heading_angle(q), Z_AXIS)


def heading_quat_inv(q: np.ndarray) -> np.ndarray:
    """Inverse heading rotation (float64): maps world vectors into the heading frame."""
    return quat_about_axis(-heading_angle(q), Z_AXIS)


def rotate_2d(v: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate (..., 2) vectors by `angle` (broadcast over the leading dims) about +z."""
    c, s = np.cos(angle), np.sin(angle)
    x, y = v[..., 0], v[..., 1]
    out = np.empty(np.broadcast_shapes(x.shape, np.shape(c)) + (2,), dtype=np.result_type(v, c))
    out[..., 0] = c * x - s * y
    out[..., 1] = s * x + c * y
    return out


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angle(s) wrapped to [-pi, pi)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


# ---- hinge decomposition (MuJoCo's three hinges x, y, z in sequence) ---------------------------


def hinge_xyz_to_quat(angles: np.ndarray) -> np.ndarray:
    """(..., 3) hinge angles (a, b, c) -> quaternion of Rx(a) Ry(b) Rz(c).

    MuJoCo composes the joints of one body in their order of declaration, each about its
    axis in the frame left by the previous ones, so hinges x, y, z give exactly this product.
    """
    angles = np.asarray(angles, dtype=np.float64)
    qx = quat_about_axis(angles[..., 0], X_AXIS)
    qy = quat_about_axis(angles[..., 1], Y_AXIS)
    qz = quat_about_axis(angles[..., 2], Z_AXIS)
    return quat_mul(quat_mul(qx, qy), qz)


def quat_to_hinge_xyz(q: np.ndarray) -> np.ndarray:
    """Exact inverse of `hinge_xyz_to_quat` on the branch b in [-pi/2, pi/2].

    With R = Rx(a) Ry(b) Rz(c): R[0,2] = sin b, R[1,2] = -sin a cos b, R[2,2] = cos a cos b,
    R[0,1] = -cos b sin c, R[0,0] = cos b cos c. At the gimbal lock (cos b ~ 0) a and c are
    not separable; we put the whole twist in a (c = 0), a valid exact solution.
    """
    m = quat_to_matrix(quat_normalize(q))  # callers pass joint rotations of any norm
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
