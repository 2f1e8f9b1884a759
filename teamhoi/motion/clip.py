"""A reference motion clip on our humanoid, and sampling it at arbitrary times.

A `Clip` stores what defines the motion: frame rate, root position and rotation, and the 28
joint values in OUR hinge convention (MuJoCo three hinges x, y, z per 3-DoF joint; see
`teamhoi.motion.skeleton`). Everything else (joint rotations, body positions/rotations by
forward kinematics, joint and root velocities) is derived from them, once, and cached.

Sampling (`Clip.sample`, `FrameTable.sample`) follows the reference rule
(spec 6): with frame index i0 = floor(t * fps) clamped to the clip
and i1 = min(i0 + 1, T - 1), positions are interpolated linearly and rotations by slerp with
blend (t - i0 / fps) * fps (clamped to [0, 1]: times outside the clip give its end frames);
root linear/angular velocities and joint velocities are those of frame i0, not interpolated.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from teamhoi import rotations as R
from teamhoi.motion import skeleton as S


class MotionError(ValueError):
    """A motion file or clip that cannot be used; the message names the file and the problem."""


@dataclass
class ClipSample:
    """Kinematic state of a clip at some times (leading shape N)."""

    root_pos: np.ndarray  # (N, 3)
    root_quat: np.ndarray  # (N, 4) xyzw
    joint_quat: np.ndarray  # (N, 12, 4)
    body_pos: np.ndarray  # (N, 15, 3) world, linearly interpolated
    root_lin_vel: np.ndarray  # (N, 3) world
    root_ang_vel: np.ndarray  # (N, 3) world
    joint_ang_vel: np.ndarray  # (N, 12, 3) child frame (teamhoi.motion.amp)

    @property
    def dof_pos(self) -> np.ndarray:
        """Our hinge values (N, 28) of the interpolated joint rotations."""
        return S.joint_quat_to_dof(self.joint_quat)


@dataclass
class Clip:
    """One motion clip. Arrays are float64, T frames."""

    fps: float
    root_pos: np.ndarray  # (T, 3) world, z up
    root_quat: np.ndarray  # (T, 4) xyzw
    dof_pos: np.ndarray  # (T, 28) hinge angles in DoF order (humanoid_spec.DOF_NAMES)
    name: str = ""
    source: str = ""  # file it came from, for messages
    # Optional stored root velocities (poselib files carry them); else central differences.
    stored_root_lin_vel: np.ndarray | None = field(default=None, repr=False)
    stored_root_ang_vel: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.root_pos = np.asarray(self.root_pos, dtype=np.float64)
        self.root_quat = R.quat_normalize(np.asarray(self.root_quat, dtype=np.float64))
        self.dof_pos = np.asarray(self.dof_pos, dtype=np.float64)
        self.validate()

    # ---- validation ------------------------------------------------------------------------
    def _where(self) -> str:
        return self.source or self.name or "<clip>"

    def validate(self) -> None:
        """Raise MotionError naming the clip and the problem (shapes, frame count, NaN, fps)."""
        where = self._where()
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise MotionError(f"{where}: fps must be a positive number, got {self.fps!r}")
        T = self.root_pos.shape[0] if self.root_pos.ndim == 2 else -1
        if T <= 0:
            raise MotionError(f"{where}: clip has zero frames (root_pos shape {self.root_pos.shape})")
        expected = {"root_pos": (T, 3), "root_quat": (T, 4), "dof_pos": (T, S.NUM_DOF)}
        for key, shape in expected.items():
            arr = getattr(self, key)
            if arr.shape != shape:
                raise MotionError(f"{where}: {key} has shape {arr.shape}, expected {shape} (28 DoF humanoid, T = {T})")
            if not np.all(np.isfinite(arr)):
                bad = np.argwhere(~np.isfinite(arr))[0]
                raise MotionError(f"{where}: {key} contains NaN/inf (first at index {tuple(int(i) for i in bad)})")
        for key, shape in (("stored_root_lin_vel", (T, 3)), ("stored_root_ang_vel", (T, 3))):
            arr = getattr(self, key)
            if arr is not None:
                if arr.shape != shape:
                    raise MotionError(f"{where}: {key} has shape {arr.shape}, expected {shape}")
                if not np.all(np.isfinite(arr)):
                    raise MotionError(f"{where}: {key} contains NaN/inf")

    # ---- basic figures ---------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        return int(self.root_pos.shape[0])

    @property
    def dt(self) -> float:
        return 1.0 / self.fps

    @property
    def duration(self) -> float:
        """Length in seconds, (T - 1) / fps, as the reference measures it."""
        return (self.num_frames - 1) / self.fps

    # ---- derived kinematics (cached) -------------------------------------------------------
    @functools.cached_property
    def joint_quat(self) -> np.ndarray:
        """(T, 12, 4) joint rotations, hemisphere-continuous in time (for slerp)."""
        return _make_continuous(S.dof_to_joint_quat(self.dof_pos))

    @functools.cached_property
    def _fk(self) -> tuple[np.ndarray, np.ndarray]:
        return S.forward_kinematics(self.root_pos, self.root_quat, self.joint_quat)

    @property
    def body_pos(self) -> np.ndarray:
        """(T, 15, 3) world body positions by forward kinematics on our humanoid."""
        return self._fk[0]

    @property
    def body_quat(self) -> np.ndarray:
        return self._fk[1]

    @functools.cached_property
    def joint_ang_vel(self) -> np.ndarray:
        """(T, 12, 3) relative angular velocity per frame, forward difference to the next
        frame; the last frame repeats the previous value (reference rule)."""
        if self.num_frames < 2:
            return np.zeros((self.num_frames, S.NUM_JOINTS, 3))
        v = S.joint_ang_vel_from_joint_quats(self.joint_quat[:-1], self.joint_quat[1:], self.dt)
        return np.concatenate((v, v[-1:]), axis=0)

    @property
    def dof_vel(self) -> np.ndarray:
        """(T, 28) joint velocities in the AMP definition (3-DoF: vector, 1-DoF: y part)."""
        return S.joint_vel_to_dof_vel(self.joint_ang_vel)

    @functools.cached_property
    def root_lin_vel(self) -> np.ndarray:
        if self.stored_root_lin_vel is not None:
            return np.asarray(self.stored_root_lin_vel, dtype=np.float64)
        if self.num_frames < 2:
            return np.zeros((self.num_frames, 3))
        return np.gradient(self.root_pos, self.dt, axis=0)

    @functools.cached_property
    def root_ang_vel(self) -> np.ndarray:
        """World angular velocity of the root: central differences of the rotation."""
        if self.stored_root_ang_vel is not None:
            return np.asarray(self.stored_root_ang_vel, dtype=np.float64)
        return world_angular_velocity(self.root_quat, self.dt)

    # ---- sampling ---------------------------------------------------------------------------
    def sample(self, times: np.ndarray) -> ClipSample:
        return FrameTable([self]).sample(np.zeros(np.shape(times), dtype=np.int64), np.asarray(times, dtype=np.float64))

    def frame(self, i: int) -> ClipSample:
        return self.sample(np.array([i * self.dt]))

    def with_arrays(self, **changes) -> Clip:
        """A new clip with some defining arrays replaced (derived caches rebuilt)."""
        base = dict(
            fps=self.fps,
            root_pos=self.root_pos,
            root_quat=self.root_quat,
            dof_pos=self.dof_pos,
            name=self.name,
            source=self.source,
            stored_root_lin_vel=self.stored_root_lin_vel,
            stored_root_ang_vel=self.stored_root_ang_vel,
        )
        base.update(changes)
        return Clip(**base)


def _make_continuous(q: np.ndarray) -> np.ndarray:
    """Flip signs along time (axis 0) so consecutive quaternions are in the same hemisphere.

    s_t = s_{t-1} * sign(q_t . q_{t-1}) makes every consecutive dot product non-negative.
    """
    if q.shape[0] < 2:
        return q.copy()
    step = np.where(np.sum(q[1:] * q[:-1], axis=-1) < 0.0, -1.0, 1.0)
    sign = np.concatenate((np.ones_like(step[:1]), np.cumprod(step, axis=0)), axis=0)
    return q * sign[..., None]


def world_angular_velocity(quat: np.ndarray, dt: float) -> np.ndarray:
    """(T, 4) rotations -> (T, 3) world angular velocity, central differences (ends one-sided)."""
    T = quat.shape[0]
    if T < 2:
        return np.zeros((T, 3))
    fwd = R.quat_to_exp_map(R.quat_mul(quat[1:], R.quat_conjugate(quat[:-1]))) / dt  # (T-1, 3), between frames
    out = np.empty((T, 3))
    out[0] = fwd[0]
    out[-1] = fwd[-1]
    out[1:-1] = 0.5 * (fwd[:-1] + fwd[1:])
    return out


class FrameTable:
    """Per-frame arrays of several clips, concatenated, for vectorised sampling by the rule.

    Used by `Clip.sample` (one clip) and `MotionDataset` (all clips of a set): sampling N
    (clip, time) pairs is a handful of numpy gathers, lerps and slerps with no Python loop
    over samples.
    """

    def __init__(self, clips: list[Clip]):
        if not clips:
            raise MotionError("FrameTable needs at least one clip")
        self.num_frames = np.array([c.num_frames for c in clips], dtype=np.int64)
        self.start = np.concatenate(([0], np.cumsum(self.num_frames)[:-1])).astype(np.int64)
        self.fps = np.array([c.fps for c in clips], dtype=np.float64)
        self.duration = np.array([c.duration for c in clips], dtype=np.float64)
        cat = lambda name: np.concatenate([np.asarray(getattr(c, name), dtype=np.float64) for c in clips], axis=0)  # noqa: E731
        self.root_pos = cat("root_pos")
        self.root_quat = np.concatenate([_make_continuous(c.root_quat) for c in clips], axis=0)
        self.joint_quat = cat("joint_quat")
        self.body_pos = cat("body_pos")
        self.root_lin_vel = cat("root_lin_vel")
        self.root_ang_vel = cat("root_ang_vel")
        self.joint_ang_vel = cat("joint_ang_vel")

    def frame_blend(self, clip_ids: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Global frame indices (i0, i1) and blend in [0, 1] for each (clip, time)."""
        T = self.num_frames[clip_ids]
        fps = self.fps[clip_ids]
        # 1e-6 frame of slack so that t = i / fps (computed in floating point) selects frame i
        local0 = np.clip(np.floor(times * fps + 1e-6).astype(np.int64), 0, T - 1)
        local1 = np.minimum(local0 + 1, T - 1)
        blend = np.clip(times * fps - local0, 0.0, 1.0)
        base = self.start[clip_ids]
        return base + local0, base + local1, blend

    def sample(self, clip_ids: np.ndarray, times: np.ndarray) -> ClipSample:
        clip_ids = np.asarray(clip_ids, dtype=np.int64)
        times = np.asarray(times, dtype=np.float64)
        i0, i1, w = self.frame_blend(clip_ids, times)
        w1 = w[..., None]
        return ClipSample(
            root_pos=(1.0 - w1) * self.root_pos[i0] + w1 * self.root_pos[i1],
            root_quat=R.quat_slerp(self.root_quat[i0], self.root_quat[i1], w1),
            joint_quat=R.quat_slerp(self.joint_quat[i0], self.joint_quat[i1], w1[..., None]),
            body_pos=(1.0 - w1[..., None]) * self.body_pos[i0] + w1[..., None] * self.body_pos[i1],
            root_lin_vel=self.root_lin_vel[i0],
            root_ang_vel=self.root_ang_vel[i0],
            joint_ang_vel=self.joint_ang_vel[i0],
        )
