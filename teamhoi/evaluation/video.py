"""MP4 of recorded team episodes (MuJoCo offscreen rendering + imageio), for `teamhoi eval
--video` and `teamhoi motions play scene.npz`.

What is drawn: the whole scene of each episode replayed from its recorded qpos (every agent,
the table), each agent in its own colour (`AGENT_COLOURS`, the same agent index always the same
colour), the table-centre goal as a green disc on the floor (a decoration added to the rendered
scene only), a checker floor of 1 m squares and shadows from a light that follows the table
(teamhoi.sim.scene.decorate_for_rendering: visual only, on the renderer's own model; the
training scenes are not touched), and a caption: team size, table, control step, and the
success rate so far over the episodes of the video that have ended (with the outcome of each
ended episode). After an episode's last frame, that frame is held for `hold_s` seconds (1 s)
with its outcome written large (`episode_outcome`): SUCCESS, FELL (an agent fell), TABLE OUT
(the table centre left 0.70-1.30 m), TIMEOUT (the episode's length ran out) or ENDED.

Cameras (`CAMERAS`), all with the same azimuth and elevation except "top": "follow" keeps every
agent, the table and the goal in the image, "team" keeps every agent and the table (not the
goal: closer, the bodies larger), both tracking the scene frame by frame; "top" is "follow"
seen from straight above; "fixed" is the follow camera's view of the first frame (the spawn
circle, the table and the goal), kept for the whole episode. The fit (`fit_free_camera`)
projects every geom's bounding sphere through the camera's perspective (vertical field of
view and the image's aspect ratio) and takes the smallest distance at which all of them are
inside the image with a margin; the camera's target is smoothed exponentially so the view
does not jump when an agent falls, and the distance is never less than the fit of the
current frame needs, so no agent leaves the image.

Several episodes: "tile" renders them side by side in a grid (all start together; one that
has ended holds its last frame, captioned with its outcome), "sequence" one after another.

MuJoCo chooses its GL backend when it is first imported; set MUJOCO_GL (egl on a GPU or
headless EGL machine, osmesa with libosmesa6) before anything imports MuJoCo. The `teamhoi
eval` and `teamhoi motions play` commands set MUJOCO_GL=egl when it is unset and say so.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from teamhoi.constants import VIDEO_CAMERAS
from teamhoi.motion.play import offscreen_mujoco

log = logging.getLogger(__name__)

CAMERAS = VIDEO_CAMERAS
LAYOUTS = ("tile", "sequence")
FIT_MARGIN = 1.08  # every bounding sphere within 1 / 1.08 of the image's half width / height
MIN_DISTANCE = {"follow": 4.0, "team": 2.5, "top": 4.0, "fixed": 4.0}  # m
SMOOTHING = 0.15  # per frame, of the camera target and distance
ELEVATION = -30.0  # degrees
AZIMUTH = 135.0
GOAL_RADIUS = 0.3  # m, the goal disc drawn on the floor (a point of the follow camera's fit)
HOLD_S = 1.0  # s the last frame of an episode is held with its outcome
# episode outcomes, with the colour of their caption (RGB)
OUTCOME_COLOURS = {
    "SUCCESS": (90, 230, 110),
    "FELL": (255, 90, 80),
    "TABLE OUT": (255, 150, 60),
    "TIMEOUT": (255, 210, 80),
    "ENDED": (220, 220, 220),
}
# 16 distinguishable colours (one per agent, up to MAX_TEAM_SIZE), RGBA
AGENT_COLOURS = np.array(
    [
        (0.90, 0.20, 0.20),
        (0.20, 0.45, 0.90),
        (0.95, 0.75, 0.10),
        (0.20, 0.70, 0.30),
        (0.65, 0.30, 0.80),
        (0.95, 0.50, 0.10),
        (0.10, 0.75, 0.80),
        (0.90, 0.40, 0.70),
        (0.55, 0.35, 0.15),
        (0.60, 0.80, 0.20),
        (0.15, 0.25, 0.55),
        (0.85, 0.85, 0.85),
        (0.50, 0.10, 0.20),
        (0.10, 0.45, 0.35),
        (0.75, 0.60, 0.45),
        (0.35, 0.35, 0.35),
    ],
    dtype=np.float32,
)


def camera_axes(azimuth_deg: float, elevation_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(forward, up, right) unit vectors of MuJoCo's free camera at this azimuth / elevation
    (mjv_updateCamera: forward = (ce ca, ce sa, se), up = (-se ca, -se sa, ce))."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    forward = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    up = np.array([-math.sin(e) * math.cos(a), -math.sin(e) * math.sin(a), math.cos(e)])
    return forward, up, np.cross(forward, up)


def fit_distance(
    centres: np.ndarray,
    radii: np.ndarray,
    lookat: np.ndarray,
    axes,
    fovy_deg: float,
    aspect: float,
    margin: float = FIT_MARGIN,
) -> float:
    """The smallest distance from `lookat` (along -forward) at which every sphere (centres
    (k, 3), radii (k,)) is inside the image: for each, |lateral offset| + r <= tan(half fov) /
    margin * (depth - r), vertically with fovy and horizontally with aspect * tan(fovy / 2)."""
    forward, up, right = axes
    d = np.asarray(centres, dtype=np.float64) - lookat
    along, x, y = d @ forward, np.abs(d @ right), np.abs(d @ up)
    tan_y = math.tan(math.radians(0.5 * fovy_deg)) / margin
    tan_x = tan_y * aspect
    need = np.maximum((x + radii) / tan_x, (y + radii) / tan_y) - along + radii
    return float(need.max())


def fit_free_camera(
    centres: np.ndarray,
    radii: np.ndarray,
    azimuth_deg: float,
    elevation_deg: float,
    fovy_deg: float,
    aspect: float,
    lookat: np.ndarray | None = None,
    min_distance: float = 0.0,
) -> tuple[np.ndarray, float]:
    """(lookat (3,), distance) of a free camera at this azimuth / elevation that keeps every
    sphere in the image (`fit_distance`). Without `lookat`, the target is the spheres' bounding
    box centre moved so that their projection is centred in the image (two refinements)."""
    axes = camera_axes(azimuth_deg, elevation_deg)
    forward, up, right = axes
    centres = np.asarray(centres, dtype=np.float64)
    fixed = lookat is not None
    look = np.asarray(lookat, dtype=np.float64) if fixed else 0.5 * (centres.min(axis=0) + centres.max(axis=0))
    dist = max(min_distance, fit_distance(centres, radii, look, axes, fovy_deg, aspect))
    for _ in range(0 if fixed else 2):
        d = centres - look
        depth = dist + d @ forward
        u = np.concatenate([(d @ right - radii) / depth, (d @ right + radii) / depth])
        v = np.concatenate([(d @ up - radii) / depth, (d @ up + radii) / depth])
        look = look + dist * (0.5 * (u.min() + u.max()) * right + 0.5 * (v.min() + v.max()) * up)
        dist = max(min_distance, fit_distance(centres, radii, look, axes, fovy_deg, aspect))
    return look, dist


class TrackingCamera:
    """The free camera's target, distance and angles for each frame (no rendering: module
    docstring, "Cameras"). `aim(centres, radii)` with the bounding spheres to keep in view."""

    def __init__(self, mode: str, fovy_deg: float, aspect: float):
        if mode not in CAMERAS:
            raise ValueError(f"camera must be one of {list(CAMERAS)}, got {mode!r}")
        self.mode, self.fovy, self.aspect = mode, float(fovy_deg), float(aspect)
        top = mode == "top"
        self.azimuth, self.elevation = (90.0, -89.9) if top else (AZIMUTH, ELEVATION)
        self.reset()

    def reset(self) -> None:
        self.lookat: np.ndarray | None = None
        self.distance: float | None = None

    def aim(self, centres: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, float]:
        if self.lookat is not None and self.mode == "fixed":
            return self.lookat, self.distance
        args = (self.azimuth, self.elevation, self.fovy, self.aspect)
        min_d = MIN_DISTANCE[self.mode]
        look, dist = fit_free_camera(centres, radii, *args, min_distance=min_d)
        if self.lookat is not None and self.mode in ("follow", "team"):
            look = (1 - SMOOTHING) * self.lookat + SMOOTHING * look
            # smoothed, but never closer than this frame's fit from the smoothed target needs
            need = fit_free_camera(centres, radii, *args, lookat=look, min_distance=min_d)[1]
            dist = max(need, (1 - SMOOTHING) * self.distance + SMOOTHING * dist)
        self.lookat, self.distance = look, dist
        return look, dist


def view_spheres(
    model, data, agent_geoms: list[np.ndarray], table_geoms: np.ndarray, target: np.ndarray, with_goal: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Bounding spheres (centres (k, 3), radii (k,)) a camera keeps in view: every agent's
    geoms and the table's (at `data`'s pose), and with `with_goal` the goal disc."""
    geoms = np.concatenate(list(agent_geoms) + [table_geoms])
    centres, radii = data.geom_xpos[geoms], model.geom_rbound[geoms]
    if with_goal:
        goal = np.array([target[0], target[1], 0.0])
        centres, radii = np.vstack([centres, goal]), np.append(radii, GOAL_RADIUS)
    return centres, radii


def render_model(team_size: int, table: str, body: str):
    """(model, layout, agent geom ids per agent, table geom ids) of the scene compiled for
    rendering only: the training scene's spec with teamhoi.sim.scene.decorate_for_rendering
    (floor grid, shadow light), each agent in its AGENT_COLOURS colour, a far clipping plane
    beyond the wide floor, the shadow map kept around the table and a dim headlight."""
    # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
    import mujoco

    from teamhoi.evaluation.export import scene_model
    from teamhoi.sim.bodies import build_scene_spec
    from teamhoi.sim.scene import agent_prefix, decorate_for_rendering, limit_shadow_area

    spec = build_scene_spec(team_size, table, body)
    decorate_for_rendering(spec)
    m = spec.compile()
    _, layout = scene_model(team_size, table, body)
    m.vis.map.zfar = max(float(m.vis.map.zfar), 1500.0 / max(float(m.stat.extent), 1e-3))
    limit_shadow_area(m)
    # a dimmer headlight than MuJoCo's default beside the shadow-casting light of the scene
    m.vis.headlight.ambient[:] = 0.25
    m.vis.headlight.diffuse[:] = 0.25
    agent_geoms = []
    for i in range(team_size):
        prefix = agent_prefix(i)
        bodies = [b for b in range(m.nbody) if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b).startswith(prefix)]
        geoms = np.flatnonzero(np.isin(m.geom_bodyid, bodies))
        m.geom_rgba[geoms, :3] = AGENT_COLOURS[i % len(AGENT_COLOURS)]
        m.geom_rgba[geoms, 3] = 1.0
        agent_geoms.append(geoms)
    return m, layout, agent_geoms, np.flatnonzero(m.geom_bodyid == layout.table_body)


class SceneRenderer:
    """Renders frames of one scene (team size, table, body) from qpos, at one image size."""

    def __init__(self, team_size: int, table: str, body: str, width: int, height: int, camera: str = "follow"):
        if camera not in CAMERAS:
            raise ValueError(f"camera must be one of {list(CAMERAS)}, got {camera!r}")

        mujoco = self.mujoco = offscreen_mujoco()
        self.model, self.layout, self.agent_geoms, self.table_geoms = render_model(team_size, table, body)
        m = self.model
        m.vis.global_.offwidth = max(int(m.vis.global_.offwidth), width)
        m.vis.global_.offheight = max(int(m.vis.global_.offheight), height)
        self.table_body = self.layout.table_body
        self.table_qpos = int(self.layout.table_qpos)
        self.data = mujoco.MjData(m)
        try:
            self.renderer = mujoco.Renderer(m, height=height, width=width)
        except Exception as e:  # noqa: BLE001 - GL backend problems are reported clearly
            raise RuntimeError(
                f"offscreen rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} "
                f"(try MUJOCO_GL=egl or MUJOCO_GL=osmesa): {e}"
            ) from e
        self.camera_mode = camera
        self.tracker = TrackingCamera(camera, float(m.vis.global_.fovy), width / height)
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FREE

    def reset_camera(self) -> None:
        self.tracker.reset()

    def _aim(self, target: np.ndarray) -> None:
        centres, radii = view_spheres(
            self.model, self.data, self.agent_geoms, self.table_geoms, target, with_goal=self.camera_mode != "team"
        )
        look, dist = self.tracker.aim(centres, radii)
        self.cam.azimuth, self.cam.elevation = self.tracker.azimuth, self.tracker.elevation
        self.cam.lookat[:] = look
        self.cam.distance = dist

    def render(self, qpos: np.ndarray, target: np.ndarray) -> np.ndarray:
        mujoco = self.mujoco
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)  # the light that follows the table (mj_kinematics leaves it)
        self._aim(target)
        self.renderer.update_scene(self.data, camera=self.cam)
        _add_goal_marker(mujoco, self.renderer.scene, target)
        return self.renderer.render().copy()

    def table_height(self, qpos: np.ndarray) -> float:
        """The table centre's height (m) in the pose `qpos`."""
        return float(qpos[self.table_qpos + 2])

    def close(self) -> None:
        self.renderer.close()


def _add_goal_marker(mujoco, scene, target: np.ndarray) -> None:
    if scene.ngeom >= scene.maxgeom:
        return
    g = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(
        g,
        int(mujoco.mjtGeom.mjGEOM_CYLINDER),
        np.array([0.3, 0.005, 0.0]),
        np.array([target[0], target[1], 0.005]),
        np.eye(3).reshape(-1),
        np.array([0.1, 0.9, 0.2, 0.8], dtype=np.float32),
    )
    scene.ngeom += 1


# ---- captions ----------------------------------------------------------------------------------


def _font(size: int):
    # deferred: PIL (optional, heavy), loaded only where this runs
    from PIL import ImageFont

    try:
        import matplotlib

        path = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
        return ImageFont.truetype(str(path), size)
    except (ImportError, OSError):
        log.info("DejaVuSans.ttf not found: captions use PIL's default font")
        return ImageFont.load_default()


def draw_caption(frame: np.ndarray, lines: list[str], bottom: bool = False, colour=(255, 255, 255)) -> np.ndarray:
    """The lines written at the top-left (or bottom-left) on a dark band, in a font scaled to
    the frame height."""
    # deferred: PIL: heavy, loaded only where this runs (the module imports without it)
    from PIL import Image, ImageDraw

    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img, "RGBA")
    size = max(8, frame.shape[0] // 24)
    font = _font(size)
    pad = max(2, size // 4)
    widths = [draw.textlength(t, font=font) for t in lines]
    band_h = pad + len(lines) * (size + pad)
    y0 = frame.shape[0] - band_h if bottom else 0
    draw.rectangle([0, y0, int(max(widths, default=0)) + 2 * pad, y0 + band_h], fill=(0, 0, 0, 150))
    for k, t in enumerate(lines):
        draw.text((pad, y0 + pad + k * (size + pad)), t, font=font, fill=colour)
    return np.asarray(img)


def episode_outcome(metrics: dict[str, Any], final_table_height: float, episode_length: int | None = None) -> str:
    """Why an episode ended (a key of OUTCOME_COLOURS), from its metrics (EpisodeMetrics as a
    dict) and the table centre's height in its last frame: SUCCESS; else FELL (an agent fell,
    spec 3's termination); else TABLE OUT (the centre below 0.70 m or above 1.30 m); else
    TIMEOUT when the episode ran its full length (`episode_length`, or unknown); else ENDED
    (an early end with neither, e.g. diverged physics)."""
    # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
    from teamhoi.task.env import TABLE_MAX_HEIGHT, TABLE_MIN_HEIGHT

    if metrics.get("success"):
        return "SUCCESS"
    if metrics.get("fell"):
        return "FELL"
    if not TABLE_MIN_HEIGHT <= final_table_height <= TABLE_MAX_HEIGHT:
        return "TABLE OUT"
    if episode_length is None or int(metrics.get("length", 0)) >= episode_length:
        return "TIMEOUT"
    return "ENDED"


def outcome_text(outcome: str, metrics: dict[str, Any]) -> str:
    """The held frame's caption: the outcome, the step it ended at and the final distance."""
    steps = metrics.get("length")
    d = metrics.get("distance")
    detail = {
        "SUCCESS": "table at the goal",
        "FELL": "an agent fell",
        "TABLE OUT": "table dropped or lifted too high",
        "TIMEOUT": "time limit reached",
        "ENDED": "episode ended early",
    }[outcome]
    where = f" at step {steps}" if steps is not None else ""
    dist = (
        f", {d:.2f} m from the goal"
        if isinstance(d, (int, float)) and math.isfinite(d) and outcome != "SUCCESS"
        else ""
    )
    return f"{outcome}: {detail}{where}{dist}"


def draw_outcome(frame: np.ndarray, text: str, outcome: str) -> np.ndarray:
    """`text` large, centred on a dark band across the middle of the frame, in the outcome's colour."""
    # deferred: PIL: heavy, loaded only where this runs (the module imports without it)
    from PIL import Image, ImageDraw

    img = Image.fromarray(frame)
    draw = ImageDraw.Draw(img, "RGBA")
    h, w = frame.shape[:2]
    size = max(8, h // 14)
    font = _font(size)
    while size > 8 and draw.textlength(text, font=font) > 0.94 * w:
        size -= 1
        font = _font(size)
    tw = draw.textlength(text, font=font)
    pad = max(2, size // 3)
    y0 = h // 2 - size // 2 - pad
    draw.rectangle([0, y0, w, y0 + size + 2 * pad], fill=(0, 0, 0, 170))
    draw.text(((w - tw) / 2, y0 + pad), text, font=font, fill=OUTCOME_COLOURS[outcome])
    return np.asarray(img)


def _sr_text(ended: list[bool]) -> str:
    if not ended:
        return "SR so far -- (no episode ended)"
    k = sum(ended)
    return f"SR so far {100.0 * k / len(ended):.0f}% ({k}/{len(ended)})"


# ---- videos ------------------------------------------------------------------------------------


def _grid(k: int) -> tuple[int, int]:
    cols = math.ceil(math.sqrt(k))
    return math.ceil(k / cols), cols


def render_recordings(
    recordings: list[Any],
    out: str | Path,
    width: int = 640,
    height: int = 360,
    fps: float = 30.0,
    camera: str = "follow",
    layout: str = "tile",
    title: str = "",
    hold_s: float = HOLD_S,
    episode_length: int | None = None,
) -> dict[str, Any]:
    """Write the episodes (teamhoi.evaluation.export.SceneRecording, all of one scene: same
    team size, table and body) as one MP4 (module docstring). After each episode's last frame
    ("sequence") or after the last frame of the longest ("tile"), round(hold_s * fps) more
    frames hold it with the outcome written large; `episode_length`: the episodes' step limit,
    which tells TIMEOUT from an early end (unknown: an end with no other cause is a TIMEOUT).
    Returns path, frames, layout, camera, episodes, hold_frames, outcomes."""
    # deferred: imageio: heavy, loaded only where this runs (the module imports without it)
    import imageio.v2 as imageio

    scene = _check_recordings(recordings, layout, hold_s)
    n, table, _ = scene
    rows, cols = _grid(len(recordings)) if layout == "tile" else (1, 1)
    tw, th = width // cols, height // rows
    tw, th = tw - tw % 2, th - th % 2  # even tiles (H.264 with 4:2:0 chroma)
    renderers = [SceneRenderer(*scene, tw, th, camera) for _ in range(len(recordings) if layout == "tile" else 1)]
    outcomes = [episode_outcome(r.metrics, renderers[0].table_height(r.qpos[-1]), episode_length) for r in recordings]
    hold = int(round(hold_s * fps))
    head = (title + " | " if title else "") + f"n={n} | {table}"
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        with imageio.get_writer(str(out), fps=fps, codec="libx264", macro_block_size=1) as writer:
            if layout == "sequence":
                frames = _write_sequence(writer, recordings, renderers[0], outcomes, head, hold)
            else:
                frames = _write_tiles(writer, recordings, renderers, outcomes, head, hold, (rows, cols), (tw, th))
    finally:
        for ren in renderers:
            ren.close()
    log.info("video: %d frames of %d episode(s) written to %s", frames, len(recordings), out)
    return {
        "path": str(out),
        "frames": frames,
        "layout": layout,
        "camera": camera,
        "episodes": len(recordings),
        "hold_frames": hold,
        "outcomes": outcomes,
    }


def _check_recordings(recordings: list[Any], layout: str, hold_s: float) -> tuple[int, str, str]:
    """The recordings' one scene (team size, table, body); ValueError for arguments no video is made of."""
    if not recordings:
        raise ValueError("render_recordings needs at least one recording")
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {list(LAYOUTS)}, got {layout!r}")
    if not (math.isfinite(hold_s) and hold_s >= 0):
        raise ValueError(f"hold_s must be a number of seconds >= 0, got {hold_s!r}")
    first = recordings[0]
    scene = (first.team_size, first.table, first.body)
    if any((r.team_size, r.table, r.body) != scene for r in recordings):
        raise ValueError("render_recordings: every recording must be of the same team size, table and body")
    return scene


def _write_sequence(
    writer: Any, recordings: list[Any], renderer: SceneRenderer, outcomes: list[str], head: str, hold: int
) -> int:
    """The "sequence" layout: one episode after another, each held `hold` frames with its
    outcome; returns the frames written."""
    frames = 0
    ended: list[bool] = []
    for k, rec in enumerate(recordings):
        renderer.reset_camera()
        for t in range(rec.num_frames):
            last = t == rec.num_frames - 1
            img = renderer.render(rec.qpos[t], rec.target)
            shown = ended + [bool(rec.metrics.get("success"))] if last else ended
            lines = [
                head,
                f"episode {k + 1}/{len(recordings)} | step {t}/{rec.num_frames - 1}",
                _sr_text(shown) + (f" | {outcomes[k]}" if last else ""),
            ]
            frame = draw_caption(img, lines)
            writer.append_data(frame)
            frames += 1
        held = draw_outcome(frame, outcome_text(outcomes[k], rec.metrics), outcomes[k])
        for _ in range(hold):
            writer.append_data(held)
        frames += hold
        ended.append(bool(rec.metrics.get("success")))
    return frames


def _write_tiles(
    writer: Any,
    recordings: list[Any],
    renderers: list[SceneRenderer],
    outcomes: list[str],
    head: str,
    hold: int,
    grid: tuple[int, int],
    tile_size: tuple[int, int],
) -> int:
    """The "tile" layout: the episodes side by side on a (rows, cols) grid of (width, height)
    tiles, each showing its last frame once it ended, all held `hold` frames with their outcomes
    after the longest; returns the frames written."""
    rows, cols = grid
    tw, th = tile_size
    frames = 0
    T = max(r.num_frames for r in recordings)
    canvas = np.zeros((rows * th, cols * tw, 3), dtype=np.uint8)
    latest: list[np.ndarray | None] = [None] * len(recordings)  # each tile's latest render
    for t in range(T + (1 if hold else 0)):
        holding = t == T  # the hold: every tile's last frame with its outcome, written once
        ended = [bool(r.metrics.get("success")) for r in recordings if min(t, T - 1) >= r.num_frames - 1]
        for k, (rec, ren) in enumerate(zip(recordings, renderers)):
            if not holding:
                latest[k] = ren.render(rec.qpos[min(t, rec.num_frames - 1)], rec.target)
            img = latest[k]
            label = [f"episode {k + 1}" + (f": {outcomes[k]}" if t >= rec.num_frames - 1 else "")]
            tile = draw_caption(img, label, bottom=True)
            if holding:
                tile = draw_outcome(
                    tile,
                    outcomes[k] if len(recordings) > 1 else outcome_text(outcomes[k], rec.metrics),
                    outcomes[k],
                )
            r_, c_ = divmod(k, cols)
            canvas[r_ * th : (r_ + 1) * th, c_ * tw : (c_ + 1) * tw] = tile
        banner = [f"{head} | step {min(t, T - 1)}/{T - 1}", _sr_text(ended)]
        frame = draw_caption(canvas, banner)
        for _ in range(hold if holding else 1):
            writer.append_data(frame)
        frames += hold if holding else 1
    return frames
