"""The video's cameras and outcome (teamhoi.evaluation.video, issue 37), without a GL context:
every agent of a recorded episode projects inside the image of MuJoCo's own camera
(mjv_updateScene's GL camera: position, axes and frustum), frame after frame, for the tracking
cameras; "team" is closer than "follow"; the floor grid and light are on the render model only;
the outcome of an episode is told from its metrics and last frame."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from teamhoi.evaluation import video as V

WIDTH, HEIGHT = 640, 360


def _gl_camera(model, data, lookat, distance, azimuth, elevation):
    scn = mujoco.MjvScene(model, maxgeom=4000)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:], cam.distance, cam.azimuth, cam.elevation = lookat, distance, azimuth, elevation
    mujoco.mjv_updateScene(model, data, mujoco.MjvOption(), None, cam, mujoco.mjtCatBit.mjCAT_ALL, scn)
    return mujoco.mjv_averageCamera(scn.camera[0], scn.camera[1])  # the mono view mjr_render draws


def _project(gl, points: np.ndarray, aspect: float) -> np.ndarray:
    """(k, 2) pixel coordinates of world points through MuJoCo's GL camera (frustum_width 0:
    the horizontal extent is the viewport's aspect ratio times the vertical one)."""
    pos, fwd, up = (np.array(v, dtype=np.float64) for v in (gl.pos, gl.forward, gl.up))
    right = np.cross(fwd, up)
    d = points - pos
    depth = d @ fwd
    assert (depth > gl.frustum_near).all()
    half_h = gl.frustum_top * 1.0  # symmetric frustum at the near plane
    x = (d @ right) / depth * gl.frustum_near / (aspect * half_h)
    y = (d @ up) / depth * gl.frustum_near / half_h
    return np.stack([(x + 1) * 0.5 * WIDTH, (1 - y) * 0.5 * HEIGHT], axis=-1)


def _recording(team_size: int, table: str, steps: int = 40, seed: int = 1):
    from teamhoi.evaluation.export import RecordingCarryEnv
    from teamhoi.evaluation.policy import RandomPolicy
    from teamhoi.evaluation.runner import EvalSettings, run_episode_results

    s = EvalSettings(team_size=team_size, table=table, episodes=1, episode_length=steps, num_envs=1, seed=seed)
    res = run_episode_results(RandomPolicy(28, seed=seed), s, recording_env=RecordingCarryEnv)  # humanoid: 28 actions
    return res[0].recording


def _agent_points(model, data, agent_geoms) -> list[np.ndarray]:
    """Per agent, the extreme points of its geoms' bounding spheres along the world axes."""
    out = []
    for g in agent_geoms:
        c, r = data.geom_xpos[g], model.geom_rbound[g][:, None]
        offsets = np.vstack([np.eye(3), -np.eye(3)])
        out.append((c[:, None, :] + r[:, :, None] * offsets[None]).reshape(-1, 3))
    return out


@pytest.mark.parametrize("camera", ["team", "follow"])
def test_tracking_cameras_keep_every_agent_inside_the_image(camera):
    rec = _recording(4, "square")
    model, layout, agent_geoms, table_geoms = V.render_model(4, "square", "humanoid")
    data = mujoco.MjData(model)
    tracker = V.TrackingCamera(camera, model.vis.global_.fovy, WIDTH / HEIGHT)
    heights = []
    for t in range(rec.num_frames):
        data.qpos[:] = rec.qpos[t]
        mujoco.mj_kinematics(model, data)
        centres, radii = V.view_spheres(model, data, agent_geoms, table_geoms, rec.target, with_goal=camera != "team")
        look, dist = tracker.aim(centres, radii)
        gl = _gl_camera(model, data, look, dist, tracker.azimuth, tracker.elevation)
        for pts in _agent_points(model, data, agent_geoms):
            px = _project(gl, pts, WIDTH / HEIGHT)
            assert (px >= 0).all() and (px[:, 0] <= WIDTH).all() and (px[:, 1] <= HEIGHT).all(), (camera, t)
            heights.append(px[:, 1].max() - px[:, 1].min())
    # the bodies are large in the picture (the old fit showed them ~20 px tall at 640x360)
    assert np.median(heights) > 60, np.median(heights)


def test_the_team_camera_is_closer_than_follow_when_the_goal_is_far():
    rec = _recording(2, "rectangle", steps=5, seed=3)
    model, _, agent_geoms, table_geoms = V.render_model(2, "rectangle", "humanoid")
    data = mujoco.MjData(model)
    data.qpos[:] = rec.qpos[0]
    mujoco.mj_kinematics(model, data)
    far_goal = np.array([12.0, -9.0, 0.94])
    dists = {}
    for camera in ("team", "follow"):
        tracker = V.TrackingCamera(camera, model.vis.global_.fovy, WIDTH / HEIGHT)
        dists[camera] = tracker.aim(
            *V.view_spheres(model, data, agent_geoms, table_geoms, far_goal, with_goal=camera != "team")
        )[1]
    assert dists["team"] < 0.7 * dists["follow"], dists


def test_the_fit_is_tight_and_holds_for_any_aspect():
    rng = np.random.default_rng(0)
    model, _, _, _ = V.render_model(1, "square", "humanoid")
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    for aspect in (16 / 9, 1.0, 0.5):
        centres = rng.uniform([-5, -5, 0], [5, 5, 2], size=(12, 3))
        radii = rng.uniform(0.05, 0.4, size=12)
        look, dist = V.fit_free_camera(centres, radii, V.AZIMUTH, V.ELEVATION, 45.0, aspect)
        gl = _gl_camera(model, data, look, dist, V.AZIMUTH, V.ELEVATION)
        pos, fwd, up = (np.array(v, dtype=np.float64) for v in (gl.pos, gl.forward, gl.up))
        right = np.cross(fwd, up)
        d = centres - pos
        depth = d @ fwd
        tan_y = gl.frustum_top / gl.frustum_near
        # angular extent of each sphere seen from the camera, against the half field of view
        xs = (np.abs(d @ right) + radii) / (depth - radii) / (tan_y * aspect)
        ys = (np.abs(d @ up) + radii) / (depth - radii) / tan_y
        worst = max(xs.max(), ys.max())
        assert worst <= 1.0 / V.FIT_MARGIN + 1e-6 and worst > 0.8 / V.FIT_MARGIN, (aspect, worst)


def test_grid_and_light_are_on_the_render_model_only():
    from teamhoi.sim.bodies import build_scene

    train = build_scene(3, "round", "humanoid")
    model, *_ = V.render_model(3, "round", "humanoid")
    assert (train.ntex, train.nmat, train.nlight) == (0, 0, 0)
    assert model.ntex == 1 and model.nmat == 1 and model.nlight == 1 and model.light_castshadow[0]
    floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    assert model.geom_matid[floor] == 0
    # the same physics: bodies, masses, joints, geoms' contact parameters
    for field in ("body_mass", "body_inertia", "jnt_range", "geom_friction", "geom_type", "dof_damping"):
        assert np.array_equal(getattr(train, field), getattr(model, field)), field
    assert train.opt.timestep == model.opt.timestep


@pytest.mark.parametrize(
    "metrics, z, length, want",
    [
        ({"success": True, "fell": True, "length": 30}, 0.9, 600, "SUCCESS"),
        ({"success": False, "fell": True, "length": 14}, 0.85, 600, "FELL"),
        ({"success": False, "fell": False, "length": 50}, 0.4, 600, "TABLE OUT"),
        ({"success": False, "fell": False, "length": 600}, 0.85, 600, "TIMEOUT"),
        ({"success": False, "fell": False, "length": 60}, 0.85, None, "TIMEOUT"),
        ({"success": False, "fell": False, "length": 60}, 0.85, 600, "ENDED"),
    ],
)
def test_episode_outcome(metrics, z, length, want):
    assert V.episode_outcome(metrics, z, length) == want
    text = V.outcome_text(want, metrics | {"distance": 2.345})
    assert text.startswith(want + ":") and f"step {metrics['length']}" in text
    assert ("2.35 m" in text) == (want != "SUCCESS")
    assert not math.isnan(len(text))
