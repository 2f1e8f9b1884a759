"""poselib "SkeletonMotion" .npy files (the reference implementation's clip format).

The file is a pickled dict saved by numpy: `rotation.arr` (T, 15, 4) LOCAL body rotations
(x, y, z, w; body 0's is global), `root_translation.arr` (T, 3), `global_velocity.arr` and
`global_angular_velocity.arr` (T, 15, 3), `skeleton_tree` with `node_names`,
`parent_indices.arr`, `local_translation.arr`, plus `is_local`, `fps` and `__name__`.

Import = check that the skeleton is our humanoid (names, parents and offsets of spec 1),
then decompose each joint's local rotation into our hinge values exactly
(`skeleton.joint_quat_to_dof`). The stored root velocities are kept (the reference's AMP
features use them). Loading uses `allow_pickle=True`: only open files you trust.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from teamhoi import rotations as R
from teamhoi.motion import skeleton as S
from teamhoi.motion.clip import Clip, MotionError, world_angular_velocity
from teamhoi.sim import humanoid_spec as H

OFFSET_TOLERANCE = 1e-4  # m; the files store spec-1 offsets in float32


def _arr(d: dict, key: str, where: Path) -> np.ndarray:
    if key not in d:
        raise MotionError(f"{where}: poselib SkeletonMotion lacks '{key}' (keys: {sorted(d)})")
    v = d[key]
    if isinstance(v, dict):
        if "arr" not in v:
            raise MotionError(f"{where}: poselib field '{key}' has no 'arr' entry")
        v = v["arr"]
    return np.asarray(v)


def check_skeleton(tree: dict, where: Path) -> None:
    """Raise unless the file's skeleton is the 15-body AMP humanoid of spec 1."""
    names = list(tree.get("node_names", []))
    if names != list(H.BODY_NAMES):
        raise MotionError(
            f"{where}: wrong skeleton: bodies {names} (expected the 15-body AMP humanoid {list(H.BODY_NAMES)})"
        )
    parents = _arr(tree, "parent_indices", where).astype(np.int64)
    if tuple(parents.tolist()) != H.BODY_PARENTS:
        raise MotionError(
            f"{where}: wrong skeleton: parent indices {parents.tolist()}, expected {list(H.BODY_PARENTS)}"
        )
    offsets = _arr(tree, "local_translation", where).astype(np.float64)
    if offsets.shape != (H.NUM_BODIES, 3):
        raise MotionError(f"{where}: wrong skeleton: local_translation shape {offsets.shape}, expected (15, 3)")
    err = np.abs(offsets[1:] - H.BODY_OFFSETS[1:]).max()
    if err > OFFSET_TOLERANCE:
        b = 1 + int(np.argmax(np.abs(offsets[1:] - H.BODY_OFFSETS[1:]).max(axis=1)))
        raise MotionError(
            f"{where}: wrong skeleton: body '{H.BODY_NAMES[b]}' offset {offsets[b].tolist()} differs from spec 1 "
            f"{H.BODY_OFFSETS[b].tolist()} by {err:.4f} m (retarget the clip first)"
        )


def load(path: str | Path) -> Clip:
    path = Path(path)
    try:
        raw = np.load(path, allow_pickle=True)
        d = raw.item() if isinstance(raw, np.ndarray) and raw.dtype == object else raw
    except Exception as e:  # noqa: BLE001 - any unreadable file is reported with its name
        raise MotionError(f"{path}: not a readable poselib .npy file ({type(e).__name__}: {e})") from e
    if not isinstance(d, dict):
        raise MotionError(f"{path}: expected a pickled poselib dict, got {type(d).__name__}")
    name = d.get("__name__", "")
    if name != "SkeletonMotion":
        raise MotionError(f"{path}: expected a poselib SkeletonMotion, got __name__={name!r}")
    if not bool(d.get("is_local", True)):
        raise MotionError(f"{path}: only local-rotation SkeletonMotions are supported (is_local=False)")
    check_skeleton(d.get("skeleton_tree", {}), path)
    rot = _arr(d, "rotation", path).astype(np.float64)
    root = _arr(d, "root_translation", path).astype(np.float64)
    if rot.ndim != 3 or rot.shape[1:] != (H.NUM_BODIES, 4):
        raise MotionError(f"{path}: rotation has shape {rot.shape}, expected (T, 15, 4)")
    if rot.shape[0] == 0:
        raise MotionError(f"{path}: clip has zero frames")
    if root.shape != (rot.shape[0], 3):
        raise MotionError(f"{path}: root_translation has shape {root.shape}, expected ({rot.shape[0]}, 3)")
    for key, arr in (("rotation", rot), ("root_translation", root)):
        if not np.all(np.isfinite(arr)):
            raise MotionError(
                f"{path}: {key} contains NaN/inf (first at {tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])})"
            )
    norms = np.linalg.norm(rot, axis=-1)
    if np.any(norms < 1e-6):
        raise MotionError(f"{path}: rotation contains zero quaternions")
    fps = float(np.asarray(d.get("fps", np.nan)))
    vel = ang = None
    if "global_velocity" in d and "global_angular_velocity" in d:
        vel = _arr(d, "global_velocity", path).astype(np.float64)[:, 0]
        ang = _arr(d, "global_angular_velocity", path).astype(np.float64)[:, 0]
    rot = R.quat_normalize(rot)
    joint_quat = S.local_rot_to_joint_quat(rot)
    S.warn_one_dof_residual(joint_quat, str(path))
    dof = S.joint_quat_to_dof(joint_quat)
    return Clip(
        fps=fps,
        root_pos=root,
        root_quat=rot[:, 0],
        dof_pos=dof,
        name=path.stem,
        source=str(path),
        stored_root_lin_vel=vel,
        stored_root_ang_vel=ang,
    )


def local_rotations(path: str | Path) -> np.ndarray:
    """The file's raw local rotations (T, 15, 4), for checks against the decomposition."""
    d = np.load(Path(path), allow_pickle=True).item()
    return _arr(d, "rotation", Path(path)).astype(np.float64)


def save(clip: Clip, path: str | Path) -> None:
    """Write a SkeletonMotion dict that poselib (and `load`) can read."""
    T = clip.num_frames
    local = S.joint_quat_to_local_rot(clip.joint_quat, clip.root_quat).astype(np.float32)
    body_pos = clip.body_pos
    vel = np.gradient(body_pos, clip.dt, axis=0).astype(np.float32)
    ang = np.stack([world_angular_velocity(clip.body_quat[:, b], clip.dt) for b in range(H.NUM_BODIES)], axis=1).astype(
        np.float32
    )
    vel[:, 0] = clip.root_lin_vel
    ang[:, 0] = clip.root_ang_vel
    f32 = {"dtype": "float32"}
    offsets = H.BODY_OFFSETS.astype(np.float32).copy()
    d = {
        "rotation": {"arr": local, "context": f32},
        "root_translation": {"arr": clip.root_pos.astype(np.float32), "context": f32},
        "global_velocity": {"arr": vel, "context": f32},
        "global_angular_velocity": {"arr": ang, "context": f32},
        "skeleton_tree": {
            "node_names": list(H.BODY_NAMES),
            "parent_indices": {"arr": np.array(H.BODY_PARENTS, dtype=np.int64), "context": {"dtype": "int64"}},
            "local_translation": {"arr": offsets, "context": f32},
        },
        "is_local": True,
        "fps": np.array(clip.fps, dtype=np.float64) if T else 0,
        "__name__": "SkeletonMotion",
    }
    np.save(Path(path), d, allow_pickle=True)
