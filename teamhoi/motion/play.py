"""Kinematic playback of a clip on the MuJoCo humanoid (assets/humanoid.xml) and MP4 output.

The humanoid is driven by writing qpos: the free joint takes the root pose, each hinge its
value from the clip (our hinge convention, so MuJoCo's three hinges x, y, z reproduce the
clip's joint rotations exactly). `mj_kinematics` then gives body positions, which we check
against the clip's own forward kinematics (`max_fk_error`).

Rendering is offscreen: MuJoCo picks its GL backend from MUJOCO_GL when it is first
imported; if unset we choose "egl" (falls back to a clear error if neither EGL nor OSMesa
works). Install libosmesa6 / libegl1 (scripts/setup.sh) and use MUJOCO_GL=osmesa on CPUs
without EGL.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from teamhoi.motion import skeleton as S
from teamhoi.motion.clip import Clip
from teamhoi.sim import humanoid_spec as H

log = logging.getLogger(__name__)


def offscreen_mujoco():
    """The mujoco module with an offscreen GL backend chosen: MUJOCO_GL as set, else "egl"
    (said in a warning). Must run before anything else imports MuJoCo."""
    if "MUJOCO_GL" not in os.environ:
        os.environ["MUJOCO_GL"] = "egl"
        log.warning("MUJOCO_GL not set: using 'egl' for offscreen rendering (set MUJOCO_GL=osmesa to use OSMesa)")
    # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
    import mujoco

    return mujoco


class KinematicHumanoid:
    """One humanoid (plus a floor and a light) whose pose is set directly."""

    def __init__(self, width: int = 640, height: int = 480, prefix: str = ""):
        mujoco = offscreen_mujoco()
        # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
        from teamhoi.sim import scene

        spec = scene.humanoid_spec()
        scene.add_floor(spec)
        spec.worldbody.add_light(
            pos=[0.0, 0.0, 4.0], dir=[0.0, 0.0, -1.0], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
        )
        spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
        spec.visual.headlight.diffuse = [0.6, 0.6, 0.6]
        spec.visual.global_.offwidth = max(width, 640)
        spec.visual.global_.offheight = max(height, 480)
        self.mujoco = mujoco
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        root = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, prefix + "root")
        if root < 0:
            raise RuntimeError("humanoid asset has no free joint named 'root'")
        self.root_adr = int(m.jnt_qposadr[root])
        adr = []
        for name in H.DOF_NAMES:
            j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, prefix + name)
            if j < 0:
                raise RuntimeError(f"humanoid asset lacks hinge joint '{prefix + name}'")
            adr.append(int(m.jnt_qposadr[j]))
        self.dof_adr = np.array(adr)
        bodies = []
        for name in H.BODY_NAMES:
            b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, prefix + name)
            if b < 0:
                raise RuntimeError(f"humanoid asset lacks body '{prefix + name}'")
            bodies.append(b)
        self.body_ids = np.array(bodies)

    def set_pose(self, root_pos: np.ndarray, root_quat_xyzw: np.ndarray, dof_pos: np.ndarray) -> None:
        q = self.data.qpos
        q[self.root_adr : self.root_adr + 3] = root_pos
        x, y, z, w = root_quat_xyzw
        q[self.root_adr + 3 : self.root_adr + 7] = (w, x, y, z)  # MuJoCo stores w first
        q[self.dof_adr] = dof_pos
        self.mujoco.mj_kinematics(self.model, self.data)

    def body_pos(self) -> np.ndarray:
        return self.data.xpos[self.body_ids].copy()

    def body_quat_xyzw(self) -> np.ndarray:
        q = self.data.xquat[self.body_ids]
        return np.concatenate((q[:, 1:], q[:, :1]), axis=1)


def fk_errors(clip: Clip, humanoid: KinematicHumanoid | None = None) -> np.ndarray:
    """(T, 15) distance between MuJoCo's body positions and the clip's FK, frame by frame."""
    humanoid = humanoid or KinematicHumanoid()
    err = np.empty((clip.num_frames, H.NUM_BODIES))
    for t in range(clip.num_frames):
        humanoid.set_pose(clip.root_pos[t], clip.root_quat[t], clip.dof_pos[t])
        err[t] = np.linalg.norm(humanoid.body_pos() - clip.body_pos[t], axis=-1)
    return err


def render_clip(clip: Clip, out: str | Path, width: int = 640, height: int = 480, fps: float = 30.0) -> dict:
    """Write an MP4 of the humanoid following the clip (camera tracking the root)."""
    # deferred: imageio: heavy, loaded only where this runs (the module imports without it)
    import imageio.v2 as imageio

    humanoid = KinematicHumanoid(width, height)
    mujoco = humanoid.mujoco
    times = np.arange(int(np.floor(clip.duration * fps + 1e-6)) + 1) / fps
    sample = clip.sample(times)
    dof = sample.dof_pos
    fk_pos, _ = S.forward_kinematics(sample.root_pos, sample.root_quat, S.dof_to_joint_quat(dof))
    try:
        renderer = mujoco.Renderer(humanoid.model, height=height, width=width)
    except Exception as e:  # noqa: BLE001 - GL backend problems are reported clearly
        raise RuntimeError(f"offscreen rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: {e}") from e
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.distance, cam.azimuth, cam.elevation = 3.5, 135.0, -15.0
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    max_err = 0.0
    with imageio.get_writer(str(out), fps=fps, codec="libx264", macro_block_size=1) as writer:
        for k in range(len(times)):
            humanoid.set_pose(sample.root_pos[k], sample.root_quat[k], dof[k])
            max_err = max(max_err, float(np.linalg.norm(humanoid.body_pos() - fk_pos[k], axis=-1).max()))
            cam.lookat[:] = (sample.root_pos[k, 0], sample.root_pos[k, 1], 0.8)
            renderer.update_scene(humanoid.data, camera=cam)
            writer.append_data(renderer.render())
    renderer.close()
    return {"frames": len(times), "max_fk_error": max_err}
