"""Our plain `.npz` motion format: defining arrays plus body transforms, deterministic bytes.

Keys (float32 unless noted):
    format      "teamhoi-motion-v1" (str)
    fps         scalar (float64)
    root_pos    (T, 3)        world, z up
    root_quat   (T, 4)        (x, y, z, w)
    dof_pos     (T, 28)       hinge angles in DoF order (`dof_names`)
    dof_names   (28,) str     teamhoi.sim.humanoid_spec.DOF_NAMES
    body_names  (15,) str
    body_pos    (T, 15, 3)    world body positions (forward kinematics), for other tools
    body_quat   (T, 15, 4)
A team rollout is the same layout with an agent axis: root_pos (T, n, 3), dof_pos (T, n, 28),
body_pos (T, n, 15, 3), ...; `load(path, agent=i)` takes agent i. A file with only body
transforms (no dof_pos) is accepted too: joint values are recovered from the relative body
rotations (exact hinge decomposition).

Files are written with a fixed zip timestamp so that rebuilding the built-in clips gives
bit-identical files (numpy's own savez stamps the current time).
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np

from teamhoi.motion import skeleton as S
from teamhoi.motion.clip import Clip, MotionError
from teamhoi.sim import humanoid_spec as H

FORMAT = "teamhoi-motion-v1"
_FIXED_DATE = (1980, 1, 1, 0, 0, 0)


def write_npz_deterministic(path: str | Path, arrays: dict[str, np.ndarray], compress: bool = True) -> None:
    """np.savez-compatible file whose bytes depend only on the arrays (fixed timestamps)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED) as zf:
        for key in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_FIXED_DATE)
            info.compress_type = zf.compression
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())
    tmp.replace(path)


def clip_arrays(clip: Clip, with_bodies: bool = True) -> dict[str, np.ndarray]:
    arrays = {
        "format": np.array(FORMAT),
        "fps": np.array(float(clip.fps)),
        "root_pos": clip.root_pos.astype(np.float32),
        "root_quat": clip.root_quat.astype(np.float32),
        "dof_pos": clip.dof_pos.astype(np.float32),
        "dof_names": np.array(H.DOF_NAMES),
    }
    if with_bodies:
        arrays["body_names"] = np.array(H.BODY_NAMES)
        arrays["body_pos"] = clip.body_pos.astype(np.float32)
        arrays["body_quat"] = clip.body_quat.astype(np.float32)
    return arrays


def save(clip: Clip, path: str | Path, with_bodies: bool = True) -> None:
    write_npz_deterministic(path, clip_arrays(clip, with_bodies))


def save_rollout(
    path: str | Path, fps: float, body_pos: np.ndarray, body_quat: np.ndarray, dof_pos: np.ndarray | None = None
) -> None:
    """Body transforms of a simulated team: body_pos (T, n, 15, 3), body_quat (T, n, 15, 4)."""
    body_pos = np.asarray(body_pos, dtype=np.float32)
    body_quat = np.asarray(body_quat, dtype=np.float32)
    if body_pos.ndim != 4 or body_pos.shape[2:] != (H.NUM_BODIES, 3) or body_quat.shape != body_pos.shape[:3] + (4,):
        raise MotionError(
            f"{path}: rollout needs body_pos (T, n, 15, 3) and body_quat (T, n, 15, 4), got {body_pos.shape}, {body_quat.shape}"
        )
    arrays = {
        "format": np.array(FORMAT),
        "fps": np.array(float(fps)),
        "root_pos": body_pos[:, :, 0],
        "root_quat": body_quat[:, :, 0],
        "body_names": np.array(H.BODY_NAMES),
        "body_pos": body_pos,
        "body_quat": body_quat,
        "dof_names": np.array(H.DOF_NAMES),
    }
    if dof_pos is not None:
        arrays["dof_pos"] = np.asarray(dof_pos, dtype=np.float32)
    write_npz_deterministic(path, arrays)


def load(path: str | Path, agent: int | None = None) -> Clip:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            d = {k: f[k] for k in f.files}
    except Exception as e:  # noqa: BLE001 - reported with the file name
        raise MotionError(f"{path}: not a readable .npz file ({type(e).__name__}: {e})") from e
    fmt = str(d.get("format", ""))
    if fmt != FORMAT:
        raise MotionError(
            f"{path}: not a teamhoi motion file (format={fmt!r}, expected {FORMAT!r}; AMASS files need 'poses' and 'trans')"
        )
    for key in ("fps", "root_pos", "root_quat"):
        if key not in d:
            raise MotionError(f"{path}: missing '{key}'")
    if "dof_names" in d and tuple(str(x) for x in d["dof_names"]) != H.DOF_NAMES:
        raise MotionError(f"{path}: wrong skeleton: dof_names {list(d['dof_names'])} differ from {list(H.DOF_NAMES)}")
    if "body_names" in d and tuple(str(x) for x in d["body_names"]) != H.BODY_NAMES:
        raise MotionError(
            f"{path}: wrong skeleton: body_names {list(d['body_names'])} differ from {list(H.BODY_NAMES)}"
        )
    root_pos = d["root_pos"]
    team = root_pos.ndim == 3
    if team:
        n = root_pos.shape[1]
        if agent is None:
            raise MotionError(f"{path}: team rollout with {n} agents; choose one with agent=0..{n - 1}")
        if not 0 <= agent < n:
            raise MotionError(f"{path}: agent {agent} out of range 0..{n - 1}")
        pick = lambda a: a[:, agent]  # noqa: E731
    else:
        pick = lambda a: a  # noqa: E731
    if "dof_pos" in d:
        dof = pick(d["dof_pos"]).astype(np.float64)
    elif "body_quat" in d:
        bq = pick(d["body_quat"]).astype(np.float64)
        if bq.ndim != 3 or bq.shape[1:] != (H.NUM_BODIES, 4):
            raise MotionError(f"{path}: body_quat has shape {bq.shape}, expected (T, 15, 4)")
        dof = S.joint_quat_to_dof(S.joint_quat_from_body_quat(bq))
    else:
        raise MotionError(f"{path}: needs 'dof_pos' or 'body_quat'")
    return Clip(
        fps=float(d["fps"]),
        root_pos=pick(root_pos),
        root_quat=pick(d["root_quat"]),
        dof_pos=dof,
        name=path.stem if agent is None else f"{path.stem}_agent{agent}",
        source=str(path),
    )
