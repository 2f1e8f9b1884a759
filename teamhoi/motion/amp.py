"""AMP features (spec 6): 125 values per frame, 5-frame windows newest first, full and masked.

One core function, `amp_frame_features`, turns a kinematic frame description into the
feature vector; the simulator path (`amp_frames_from_body_state`) and the reference-clip path
(`amp_frames_from_clip_sample`, used by `MotionDataset` and the conformance outputs) only
differ in how they obtain its inputs, so agent and demo samples cannot drift apart.

Frame layout (spec 6), offsets into the 125 values:
    0        root height
    1..6     root rotation with the heading removed, as 6D (tangent-normal)
    7..9     root linear velocity in the heading frame
    10..12   root angular velocity in the heading frame
    13..84   the 12 joints as 6D each (3-DoF joints: their rotation; 1-DoF: rotation about y)
    85..112  the 28 joint velocities
    113..124 right_hand, left_hand, right_foot, left_foot relative to the root, heading frame

Joint rotations come from the bodies' actual relative rotation (inv(q_parent) q_child), which
is the MuJoCo three-hinge rotation Rx Ry Rz for simulated agents and the local rotation for
clips, so no exponential-map approximation enters (spec 6).

Joint velocity, one definition for both paths: the angular velocity of the child relative to
its parent, expressed in the CHILD's frame (its y component for the 1-DoF joints, whose
axis is y in both frames), as spec 6 states it since its correction of 2026-12-18; the reference
conformance vectors (tests/conformance/amp_features.npz) are reproduced only by the child
frame (the reference differentiates inv(q0) q1): measured max error 0.03 rad/s in the child
frame against 4..6 rad/s in the parent frame. We follow the vectors, which are the ground
truth the project must reproduce, and use the same definition for simulator and clips.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from teamhoi import rotations as R
from teamhoi.motion import skeleton as S
from teamhoi.sim import humanoid_spec as H

if TYPE_CHECKING:  # pragma: no cover
    from teamhoi.sim.state import BodyState

AMP_FRAME_DIM = 125
AMP_WINDOW = 5
AMP_WINDOW_DIM = AMP_FRAME_DIM * AMP_WINDOW  # 625
# Frame spacing of a window: one policy step at 30 Hz (spec 1 control rate).
AMP_FRAME_DT = 1.0 / 30.0

# Slices of the frame (see the module docstring).
ROOT_HEIGHT = slice(0, 1)
ROOT_ROT = slice(1, 7)
ROOT_LIN_VEL = slice(7, 10)
ROOT_ANG_VEL = slice(10, 13)
JOINT_ROT = slice(13, 85)
JOINT_VEL = slice(85, 113)
KEY_POS = slice(113, 125)


def _arm_mask_indices() -> np.ndarray:
    """Indices zeroed by the masked feature (spec 6): the arms' 6D values (25..48), their
    8 joint velocities (91..98) and the two hand positions (113..118)."""
    arm_joints = [
        i for i, j in enumerate(H.JOINTS) if j.name in ("right_shoulder", "right_elbow", "left_shoulder", "left_elbow")
    ]
    rot = [JOINT_ROT.start + 6 * j + k for j in arm_joints for k in range(6)]
    vel = [JOINT_VEL.start + d for j in arm_joints for d in range(H.DOF_OFFSETS[j], H.DOF_OFFSETS[j + 1])]
    hands = [KEY_POS.start + 3 * H.KEY_BODY_NAMES.index(b) + k for b in ("right_hand", "left_hand") for k in range(3)]
    idx = np.array(sorted(rot + vel + hands), dtype=np.int64)
    expected = np.r_[25:49, 91:99, 113:119]
    assert np.array_equal(idx, expected), "arm mask must match spec 6 (25..48, 91..98, 113..118)"
    return idx


ARM_MASK_INDICES: np.ndarray = _arm_mask_indices()
_FRAME_KEEP = np.ones(AMP_FRAME_DIM, dtype=bool)
_FRAME_KEEP[ARM_MASK_INDICES] = False


def amp_frame_features(
    root_pos: np.ndarray,
    root_quat: np.ndarray,
    root_lin_vel: np.ndarray,
    root_ang_vel: np.ndarray,
    joint_quat: np.ndarray,
    joint_ang_vel: np.ndarray,
    key_pos: np.ndarray,
) -> np.ndarray:
    """The 125-value AMP frame (spec 6) from world-frame quantities, any leading shape.

    root_pos (..., 3), root_quat (..., 4) xyzw, root_lin_vel / root_ang_vel (..., 3) world;
    joint_quat (..., 12, 4) joint rotations (child relative to parent) in joint order;
    joint_ang_vel (..., 12, 3) relative angular velocities in the child frame (module doc);
    key_pos (..., 4, 3) world positions of right_hand, left_hand, right_foot, left_foot.
    Returns float32 (..., 125).
    """
    root_quat = R.quat_normalize(np.asarray(root_quat, dtype=np.float64))
    lead = root_quat.shape[:-1]
    heading_inv = R.heading_quat_inv(root_quat)

    root_h = np.asarray(root_pos, dtype=np.float64)[..., 2:3]
    root_rot = R.quat_to_tan_norm(R.quat_mul(heading_inv, root_quat))
    lin_vel = R.quat_rotate(heading_inv, np.asarray(root_lin_vel, dtype=np.float64))
    ang_vel = R.quat_rotate(heading_inv, np.asarray(root_ang_vel, dtype=np.float64))

    joint_quat = np.asarray(joint_quat, dtype=np.float64)
    # 1-DoF joints are described by their rotation about y only (spec 6).
    joint_rot = joint_quat.copy()
    joint_rot[..., S.ONE_DOF_JOINTS, :] = R.quat_about_axis(
        R.quat_y_angle(joint_quat[..., S.ONE_DOF_JOINTS, :]), R.Y_AXIS
    )
    joint_feat = R.quat_to_tan_norm(joint_rot).reshape(lead + (6 * S.NUM_JOINTS,))
    joint_vel = S.joint_vel_to_dof_vel(np.asarray(joint_ang_vel, dtype=np.float64))

    rel_key = np.asarray(key_pos, dtype=np.float64) - np.asarray(root_pos, dtype=np.float64)[..., None, :]
    key_local = R.quat_rotate(heading_inv[..., None, :], rel_key).reshape(lead + (3 * len(H.KEY_BODY_IDS),))

    out = np.concatenate((root_h, root_rot, lin_vel, ang_vel, joint_feat, joint_vel, key_local), axis=-1)
    return out.astype(np.float32)


def amp_frames_from_body_state(body_state: BodyState) -> np.ndarray:
    """(E, n, 125) float32 AMP frames of every agent, from the simulator's body state.

    Vectorised over environments and agents (called every control step). Joint rotations
    are the bodies' relative rotations; joint velocities are the relative angular
    velocities from the world-frame body angular velocities (module doc). `dof_pos` and
    `dof_vel` of the state are not needed: the body kinematics already encode the joints.
    """
    body_quat = R.quat_normalize(np.asarray(body_state.body_quat, dtype=np.float64))
    body_pos = np.asarray(body_state.body_pos, dtype=np.float64)
    ang_vel = np.asarray(body_state.body_ang_vel, dtype=np.float64)
    joint_quat = S.joint_quat_from_body_quat(body_quat)
    joint_vel = S.joint_ang_vel_from_body_state(body_quat, ang_vel)
    return amp_frame_features(
        root_pos=body_pos[..., 0, :],
        root_quat=body_quat[..., 0, :],
        root_lin_vel=np.asarray(body_state.body_lin_vel, dtype=np.float64)[..., 0, :],
        root_ang_vel=ang_vel[..., 0, :],
        joint_quat=joint_quat,
        joint_ang_vel=joint_vel,
        key_pos=body_pos[..., list(H.KEY_BODY_IDS), :],
    )


def amp_frames_from_clip_sample(sample) -> np.ndarray:
    """AMP frames of clip samples (a `teamhoi.motion.clip.ClipSample`), same core function."""
    return amp_frame_features(
        root_pos=sample.root_pos,
        root_quat=sample.root_quat,
        root_lin_vel=sample.root_lin_vel,
        root_ang_vel=sample.root_ang_vel,
        joint_quat=sample.joint_quat,
        joint_ang_vel=sample.joint_ang_vel,
        key_pos=sample.body_pos[..., list(H.KEY_BODY_IDS), :],
    )


def mask_arm_features(x: np.ndarray) -> np.ndarray:
    """Copy of x with the arm entries of every frame zeroed (spec 6); last dim 125 or 625.

    Works for numpy arrays and torch tensors (anything supporting reshape and indexing).
    """
    last = x.shape[-1]
    if last not in (AMP_FRAME_DIM, AMP_WINDOW_DIM):
        raise ValueError(f"mask_arm_features: last dimension must be {AMP_FRAME_DIM} or {AMP_WINDOW_DIM}, got {last}")
    frames = x.reshape(tuple(x.shape[:-1]) + (last // AMP_FRAME_DIM, AMP_FRAME_DIM))
    out = frames * _keep_like(frames)
    return out.reshape(x.shape)


def _keep_like(frames):
    if isinstance(frames, np.ndarray):
        return _FRAME_KEEP.astype(frames.dtype)
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    import torch  # only when given a tensor

    return torch.as_tensor(_FRAME_KEEP, dtype=frames.dtype, device=frames.device)


def stack_window(frames_newest_first: list[np.ndarray]) -> np.ndarray:
    """Concatenate AMP_WINDOW frames (..., 125), newest first, into (..., 625)."""
    if len(frames_newest_first) != AMP_WINDOW:
        raise ValueError(f"an AMP window has {AMP_WINDOW} frames, got {len(frames_newest_first)}")
    return np.concatenate(frames_newest_first, axis=-1)
