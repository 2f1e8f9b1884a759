"""MP4 of one evaluation episode of a whole team (MuJoCo offscreen rendering + imageio).

The camera is a free MuJoCo camera that tracks the team: it looks at the centre of the
bounding circle of every agent's root, the table and the goal, and backs off far enough for
that circle to fit the vertical field of view (with a margin). Its target and distance are
smoothed exponentially so the view does not jump when an agent falls. The goal of the table
centre is drawn as a green disc on the floor (a decoration added to the rendered scene only,
not a physics object).

MuJoCo chooses its GL backend when it is first imported; set MUJOCO_GL (egl on a GPU or
headless EGL machine, osmesa with libosmesa6) before anything imports MuJoCo. The `teamhoi
eval` command sets MUJOCO_GL=egl when it is unset and says so.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

FIT_MARGIN = 1.1  # the bounding circle fills 1 / 1.1 of the view's half height
MIN_DISTANCE = 4.0  # m
SMOOTHING = 0.15  # per frame, of the camera target and distance
ELEVATION = -35.0  # degrees
AZIMUTH = 135.0


def camera_fit(points_xy: np.ndarray, fovy_deg: float) -> tuple[np.ndarray, float]:
    """(centre (2,), distance) of a camera that keeps every xy point in view: the centre of
    the points' bounding box and the distance at which the enclosing radius spans the vertical
    half field of view, with FIT_MARGIN (at least MIN_DISTANCE)."""
    lo, hi = points_xy.min(axis=0), points_xy.max(axis=0)
    centre = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(points_xy - centre, axis=-1).max()) + 0.5  # bodies have extent
    dist = FIT_MARGIN * radius / math.tan(math.radians(0.5 * fovy_deg))
    return centre, max(MIN_DISTANCE, dist)


def _add_goal_marker(mujoco, scene, target: np.ndarray) -> None:
    if scene.ngeom >= scene.maxgeom:
        return
    g = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(g, int(mujoco.mjtGeom.mjGEOM_CYLINDER), np.array([0.3, 0.005, 0.0]),
                        np.array([target[0], target[1], 0.005]), np.eye(3).reshape(-1),
                        np.array([0.1, 0.9, 0.2, 0.8], dtype=np.float32))  # fmt: skip
    scene.ngeom += 1


def render_episode(policy: Any, settings: Any, out: str | Path, width: int = 640, height: int = 360,
                   fps: float = 30.0, max_steps: int | None = None) -> dict[str, Any]:  # fmt: skip
    """Run ONE episode of `settings` (a runner.EvalSettings; one environment) with `policy` and
    write it as an MP4 at `out`. Returns the path, the number of frames and the episode's
    EpisodeMetrics (None if it did not end within `max_steps`)."""
    import imageio.v2 as imageio
    import mujoco

    from teamhoi.evaluation.runner import make_env

    env = make_env(settings, 1, auto_reset=False)  # the final frame shows the episode's end
    policy.check_compatible(settings.team_size, env.obs_dims.proprio, env.action_dim)
    try:
        renderer = mujoco.Renderer(env.model, height=height, width=width)
    except Exception as e:  # noqa: BLE001 - GL backend problems are reported clearly
        raise RuntimeError(f"offscreen rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} "
                           f"(try MUJOCO_GL=egl or MUJOCO_GL=osmesa): {e}") from e  # fmt: skip
    # a brighter headlight than MuJoCo's default (the scene has no lights of its own); this
    # is the video environment's own model, so training scenes are unaffected
    env.model.vis.headlight.ambient[:] = 0.35
    env.model.vis.headlight.diffuse[:] = 0.7
    fovy = float(env.model.vis.global_.fovy)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.azimuth, cam.elevation = AZIMUTH, ELEVATION
    step = env.reset()
    limit = max_steps if max_steps is not None else settings.episode_length
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    frames, metrics, centre, dist = 0, None, None, None
    with imageio.get_writer(str(out), fps=fps, codec="libx264", macro_block_size=1) as writer:
        for t in range(limit + 1):
            kin, table = env._kin, env._table_state
            target = env.target[0].copy()
            pts = np.concatenate([kin.root_pos[0, :, :2], table.pos[:1, :2], target[None, :2]], axis=0)
            c, d = camera_fit(pts.astype(np.float64), fovy)
            centre = c if centre is None else (1 - SMOOTHING) * centre + SMOOTHING * c
            dist = d if dist is None else (1 - SMOOTHING) * dist + SMOOTHING * d
            cam.lookat[:] = (centre[0], centre[1], 0.6)
            cam.distance = dist
            renderer.update_scene(env.datas[0], camera=cam)
            _add_goal_marker(mujoco, renderer.scene, target)
            writer.append_data(renderer.render())
            frames += 1
            if t == limit or metrics is not None:
                break
            step = env.step(policy.actions(step.obs, settings.team_size))
            if step.episode_metrics:  # ended: render this final state, then stop
                metrics = step.episode_metrics[0]
    renderer.close()
    log.info("video: %d frames written to %s", frames, out)
    return {"path": str(out), "frames": frames, "metrics": metrics}
