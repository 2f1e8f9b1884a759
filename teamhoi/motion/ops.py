"""Clip operations: time reversal, trimming, mirroring, resampling, ground and start alignment.

Every operation returns a new `Clip` built from the defining arrays (root pose + hinge
values); derived quantities (velocities, forward kinematics) are recomputed, and stored
velocities of the source are dropped wherever they would no longer be correct.
"""

from __future__ import annotations

import numpy as np

from teamhoi import rotations as R
from teamhoi.motion import skeleton as S
from teamhoi.motion.clip import Clip, MotionError
from teamhoi.motion.quality import foot_corners_world
from teamhoi.sim import humanoid_spec as H


def reverse(clip: Clip, name: str | None = None) -> Clip:
    """Time reversal: a forward walk becomes a backward walk (spec 6 reference sets)."""
    return clip.with_arrays(
        root_pos=clip.root_pos[::-1].copy(),
        root_quat=clip.root_quat[::-1].copy(),
        dof_pos=clip.dof_pos[::-1].copy(),
        stored_root_lin_vel=None,
        stored_root_ang_vel=None,
        name=name or f"{clip.name}_reversed",
    )


def trim(clip: Clip, start: float = 0.0, end: float | None = None, name: str | None = None) -> Clip:
    """Frames with start <= t <= end (seconds)."""
    end = clip.duration if end is None else end
    if not (0.0 <= start < end):
        raise MotionError(f"{clip.source or clip.name}: trim needs 0 <= start < end, got start={start}, end={end}")
    t = np.arange(clip.num_frames) / clip.fps
    keep = (t >= start - 1e-9) & (t <= end + 1e-9)
    if keep.sum() < 2:
        raise MotionError(f"{clip.source or clip.name}: trim [{start}, {end}] keeps fewer than 2 frames")
    sel = lambda a: None if a is None else a[keep].copy()  # noqa: E731
    return clip.with_arrays(
        root_pos=clip.root_pos[keep].copy(),
        root_quat=clip.root_quat[keep].copy(),
        dof_pos=clip.dof_pos[keep].copy(),
        stored_root_lin_vel=sel(clip.stored_root_lin_vel),
        stored_root_ang_vel=sel(clip.stored_root_ang_vel),
        name=name or clip.name,
    )


def _mirror_dof_permutation_and_sign() -> tuple[np.ndarray, np.ndarray]:
    """Reflection y -> -y maps a joint rotation Rx(a) Ry(b) Rz(c) to Rx(-a) Ry(b) Rz(-c) and
    swaps left and right joints (the skeleton is mirror-symmetric, spec 1)."""
    names = list(H.DOF_NAMES)
    perm = np.arange(len(names))
    sign = np.ones(len(names))
    for i, n in enumerate(names):
        other = n.replace("right_", "LEFT_").replace("left_", "right_").replace("LEFT_", "left_")
        perm[i] = names.index(other)
        if n.endswith("_x") or n.endswith("_z"):
            sign[i] = -1.0
    return perm, sign


_MIRROR_PERM, _MIRROR_SIGN = _mirror_dof_permutation_and_sign()


def mirror(clip: Clip, name: str | None = None) -> Clip:
    """Left-right mirror image across the world xz plane (y -> -y)."""
    root_pos = clip.root_pos * np.array([1.0, -1.0, 1.0])
    root_quat = clip.root_quat * np.array([-1.0, 1.0, -1.0, 1.0])
    dof = clip.dof_pos[:, _MIRROR_PERM] * _MIRROR_SIGN
    return clip.with_arrays(
        root_pos=root_pos,
        root_quat=root_quat,
        dof_pos=dof,
        stored_root_lin_vel=None,
        stored_root_ang_vel=None,
        name=name or f"{clip.name}_mirrored",
    )


def resample(clip: Clip, fps: float, name: str | None = None) -> Clip:
    """Resample to `fps` by the sampling rule (lerp positions, slerp rotations)."""
    if not (np.isfinite(fps) and fps > 0):
        raise MotionError(f"resample: fps must be positive, got {fps}")
    n = int(np.floor(clip.duration * fps + 1e-6)) + 1
    t = np.arange(n) / fps
    s = clip.sample(t)
    return Clip(
        fps=float(fps),
        root_pos=s.root_pos,
        root_quat=s.root_quat,
        dof_pos=S.joint_quat_to_dof(s.joint_quat),
        name=name or clip.name,
        source=clip.source,
    )


def lowest_foot_heights(clip: Clip) -> np.ndarray:
    """(T,) height of the lowest foot-box corner per frame."""

    return foot_corners_world(clip)[..., 2].min(axis=(1, 2))


def ground_align(clip: Clip, mode: str = "min", percentile: float = 5.0) -> Clip:
    """Shift the clip vertically so the feet meet the ground plane z = 0.

    mode="min": the lowest foot point of the whole clip is put at z = 0 (no penetration).
    mode="percentile": the given percentile of the per-frame lowest foot point is put at 0,
    robust to a few bad frames of mocap (some penetration may remain).
    """
    low = lowest_foot_heights(clip)
    if mode == "min":
        dz = -float(low.min())
    elif mode == "percentile":
        dz = -float(np.percentile(low, percentile))
    else:
        raise MotionError(f"ground_align: mode must be 'min' or 'percentile', got {mode!r}")
    return clip.with_arrays(root_pos=clip.root_pos + np.array([0.0, 0.0, dz]))


def align_start(clip: Clip) -> Clip:
    """Translate/rotate about z so the first frame's root is at xy = 0 with heading 0."""
    yaw = R.heading_angle(clip.root_quat[0])
    q_inv = R.quat_about_axis(np.array(-yaw), 2)
    pos = clip.root_pos - np.array([clip.root_pos[0, 0], clip.root_pos[0, 1], 0.0])
    pos = R.quat_rotate(np.broadcast_to(q_inv, pos.shape[:-1] + (4,)), pos)
    quat = R.quat_mul(np.broadcast_to(q_inv, clip.root_quat.shape), clip.root_quat)
    lin = (
        None
        if clip.stored_root_lin_vel is None
        else R.quat_rotate(np.broadcast_to(q_inv, pos.shape[:-1] + (4,)), clip.stored_root_lin_vel)
    )
    ang = (
        None
        if clip.stored_root_ang_vel is None
        else R.quat_rotate(np.broadcast_to(q_inv, pos.shape[:-1] + (4,)), clip.stored_root_ang_vel)
    )
    return clip.with_arrays(root_pos=pos, root_quat=quat, stored_root_lin_vel=lin, stored_root_ang_vel=ang)
