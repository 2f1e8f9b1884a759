"""AMASS `.npz` (SMPL-H pose parameters + translation) mapped onto our humanoid.

Input keys: `poses` (T, 156) axis-angle rotations of the 52 SMPL-H joints (the first 22 are
the body; hand joints are ignored; SMPL-X files with (T, 165) work the same way), `trans`
(T, 3) root translation in the AMASS world (z up), `mocap_framerate` (or
`mocap_frame_rate`), optional `betas`, `gender`.

Frames. SMPL's rest pose faces +z with y up and x to the subject's left; ours faces +x with
z up and y to the left. With C mapping SMPL axes to ours (x<-z, y<-x, z<-y), a local joint
rotation L becomes C L C^T; the global root orientation G (SMPL body -> AMASS world, which
is already z up) becomes G C^T.

Rest poses. SMPL rests in a T-pose (arms along -+x_smpl), ours with arms hanging (-z).
For each body b we use a fixed rest alignment D_b (identity, or Rx(-+90 deg) for the right /
left arm chain) so that our local rotation is D_parent^T (C L C^T) D_b. An SMPL T-pose thus
maps to our humanoid with the arms raised sideways, as it should.

Joint correspondence (ours <- SMPL-H body joints, local rotations composed in chain order):
    abdomen        <- spine1 * spine2 * spine3     (our torso spans the three spine joints)
    neck           <- neck * head
    right_shoulder <- right_collar * right_shoulder  (our upper arm hangs from the chest)
    right_elbow    <- right_elbow (angle about our y: flexion; the off-axis part is dropped)
    right_hip / right_knee / right_ankle <- right_hip / right_knee / right_ankle
    (left side alike; wrists, toes ("foot" joints) and hands are not represented)

Height and offsets. SMPL's bone lengths depend on the subject's shape (betas) and the SMPL
model files (not shipped, licensed separately) are needed to compute them; we do not need
them: joint ROTATIONS transfer directly, while the root TRANSLATION is scaled by
s = our leg length (0.831 m hip to ankle) / the subject's (`subject_leg_length`, default
0.90 m, an adult's), so that stride lengths match our shorter legs and feet do not skate;
finally the clip is put on the ground by our own forward kinematics (the 5th percentile of
the per-frame lowest foot point is set to z = 0, `ops.ground_align`), because `trans` is
the model origin, not our pelvis.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from teamhoi import rotations as R
from teamhoi.motion import ops
from teamhoi.motion import skeleton as S
from teamhoi.motion.clip import Clip, MotionError
from teamhoi.sim import humanoid_spec as H

SMPL_BODY_JOINTS = (
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
)
_J = {n: i for i, n in enumerate(SMPL_BODY_JOINTS)}
# our joint name -> SMPL joints whose local rotations are composed (parent first)
JOINT_MAP: dict[str, tuple[str, ...]] = {
    "abdomen": ("spine1", "spine2", "spine3"),
    "neck": ("neck", "head"),
    "right_shoulder": ("right_collar", "right_shoulder"),
    "right_elbow": ("right_elbow",),
    "left_shoulder": ("left_collar", "left_shoulder"),
    "left_elbow": ("left_elbow",),
    "right_hip": ("right_hip",),
    "right_knee": ("right_knee",),
    "right_ankle": ("right_ankle",),
    "left_hip": ("left_hip",),
    "left_knee": ("left_knee",),
    "left_ankle": ("left_ankle",),
}
C_SMPL_TO_OURS = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
OUR_LEG_LENGTH = float(
    -H.BODY_OFFSETS[H.BODY_NAMES.index("right_shin"), 2] - H.BODY_OFFSETS[H.BODY_NAMES.index("right_foot"), 2]
)
DEFAULT_SUBJECT_LEG_LENGTH = 0.90


def _rest_alignment() -> np.ndarray:
    """D_b (15, 4): our rest frame of body b expressed in the (converted) SMPL rest frame."""
    d = R.quat_identity((H.NUM_BODIES,))
    for name in ("right_upper_arm", "right_lower_arm", "right_hand"):
        d[H.BODY_NAMES.index(name)] = R.quat_about_axis(np.array(-0.5 * np.pi), 0)
    for name in ("left_upper_arm", "left_lower_arm", "left_hand"):
        d[H.BODY_NAMES.index(name)] = R.quat_about_axis(np.array(0.5 * np.pi), 0)
    return d


REST_ALIGNMENT = _rest_alignment()


def is_amass_file(path: str | Path) -> bool:
    try:
        with np.load(path, allow_pickle=False) as f:
            return "poses" in f.files and "trans" in f.files
    except Exception:  # noqa: BLE001 - not an npz at all: let the npz reader report it
        return False


def smpl_to_clip(
    poses: np.ndarray,
    trans: np.ndarray,
    fps: float,
    subject_leg_length: float = DEFAULT_SUBJECT_LEG_LENGTH,
    name: str = "",
    source: str = "",
    ground: bool = True,
) -> Clip:
    where = source or name or "<amass>"
    poses = np.asarray(poses, dtype=np.float64)
    trans = np.asarray(trans, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] < 3 * len(SMPL_BODY_JOINTS):
        raise MotionError(f"{where}: 'poses' has shape {poses.shape}, expected (T, >= 66) SMPL(-H/-X) axis-angles")
    T = poses.shape[0]
    if T == 0:
        raise MotionError(f"{where}: clip has zero frames")
    if trans.shape != (T, 3):
        raise MotionError(f"{where}: 'trans' has shape {trans.shape}, expected ({T}, 3)")
    for key, arr in (("poses", poses), ("trans", trans)):
        if not np.all(np.isfinite(arr)):
            raise MotionError(f"{where}: '{key}' contains NaN/inf")
    if not (subject_leg_length > 0):
        raise MotionError(f"{where}: subject_leg_length must be positive, got {subject_leg_length}")
    aa = poses[:, : 3 * len(SMPL_BODY_JOINTS)].reshape(T, len(SMPL_BODY_JOINTS), 3)
    c_quat = R.matrix_to_quat(C_SMPL_TO_OURS)
    local = R.exp_map_to_quat(aa)  # (T, 22, 4) in SMPL axes
    local_ours = R.quat_mul(R.quat_mul(c_quat, local), R.quat_conjugate(c_quat))  # C L C^T
    root_quat = R.quat_mul(R.exp_map_to_quat(aa[:, 0]), R.quat_conjugate(c_quat))  # G C^T
    joint_quat = np.empty((T, S.NUM_JOINTS, 4))
    for j, spec in enumerate(H.JOINTS):
        q = R.quat_identity((T,))
        for smpl_name in JOINT_MAP[spec.name]:
            q = R.quat_mul(q, local_ours[:, _J[smpl_name]])
        b = S.JOINT_BODY_IDS[j]
        p = H.BODY_PARENTS[b]
        joint_quat[:, j] = R.quat_mul(R.quat_mul(R.quat_conjugate(REST_ALIGNMENT[p]), q), REST_ALIGNMENT[b])
    S.warn_one_dof_residual(joint_quat, where)
    scale = OUR_LEG_LENGTH / subject_leg_length
    clip = Clip(
        fps=fps,
        root_pos=trans * scale,
        root_quat=root_quat,
        dof_pos=S.joint_quat_to_dof(joint_quat),
        name=name,
        source=source,
    )
    if ground:
        clip = ops.ground_align(clip, mode="percentile")
    return clip


def load(path: str | Path, subject_leg_length: float = DEFAULT_SUBJECT_LEG_LENGTH, ground: bool = True) -> Clip:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            d = {k: f[k] for k in f.files}
    except Exception as e:  # noqa: BLE001
        raise MotionError(f"{path}: not a readable AMASS .npz ({type(e).__name__}: {e})") from e
    for key in ("poses", "trans"):
        if key not in d:
            raise MotionError(f"{path}: AMASS file lacks '{key}' (keys: {sorted(d)})")
    fps_key = next((k for k in ("mocap_framerate", "mocap_frame_rate") if k in d), None)
    if fps_key is None:
        raise MotionError(f"{path}: AMASS file lacks 'mocap_framerate'")
    return smpl_to_clip(
        d["poses"], d["trans"], float(d[fps_key]), subject_leg_length, name=path.stem, source=str(path), ground=ground
    )
