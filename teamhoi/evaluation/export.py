"""Team motion out of an evaluation: scene npz, one BVH per agent, the table's trajectory.

Recording. `RecordingCarryEnv` is a CarryEnv that keeps every environment's MuJoCo qpos after
the reset and after every control step, and, in `_reset_envs` (called inside `step()` after
the physics and before the auto-reset overwrites the state), the final state of the episodes
that just ended. It changes nothing in the simulation (same random streams, same steps), so an
evaluation with `--export` or `--video` gives the same figures as one without. qpos is the
whole state the kinematics depend on: body positions and rotations are recomputed from it
exactly (`mj_kinematics`) when the files are written.

Files of one episode (`write_episode`), in `<out>/<table>_n<N>/episode_<index>/`:
    scene.npz     the whole scene (`SCENE_KEYS`): per agent root_pos (T, n, 3), root_quat
                  (T, n, 4) xyzw, dof_pos (T, n, 28) and body_pos / body_quat (T, n, 15, .),
                  table_pos (T, 3), table_quat (T, 4), target_pos (3,), team_size, table_name,
                  body, fps, qpos (T, nq), the episode's metrics (JSON). For humanoids it is
                  also a team rollout of teamhoi.motion.formats.npz ("teamhoi-motion-v1"), so
                  `teamhoi motions export|play scene.npz --agent i` read one agent of it, and
                  `teamhoi motions export|play scene.npz` (no --agent) the whole team.
    agent_<i>.bvh one per agent: our humanoid skeleton (teamhoi.motion.formats.bvh), its root
                  channels the agent's world position and rotation (all agents share one world
                  frame: imported together they stand where they stood), z up, metres, 30 fps.
    table.bvh     the table as a one-joint BVH (world position + rotation of the top's centre).
    table.csv     the same trajectory as text: step, time, x, y, z, qx, qy, qz, qw.
The mover test body has no humanoid skeleton: its scene.npz holds root and hand positions, and
no BVH is written for its agents (logged).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from teamhoi.constants import body_kind
from teamhoi.evaluation.runner import json_safe
from teamhoi.motion.clip import Clip
from teamhoi.motion.formats import bvh, npz
from teamhoi.motion.formats.bvh import save_rigid
from teamhoi.motion.formats.npz import write_npz_deterministic
from teamhoi.sim.bodies import body_class, build_scene
from teamhoi.sim.raw_state import wxyz_to_xyzw
from teamhoi.sim.tables import load_table, table_label
from teamhoi.task.env import CarryEnv

log = logging.getLogger(__name__)

SCENE_FORMAT = "teamhoi-scene-v1"
FPS = 30.0  # spec 1: one frame per control step


@dataclass
class SceneRecording:
    """One episode's motion: qpos per control step (frame 0 = the reset state) and its target."""

    table: str
    team_size: int
    body: str
    qpos: np.ndarray  # (T, nq) float64
    target: np.ndarray  # (3,)
    fps: float = FPS
    metrics: dict[str, Any] = field(default_factory=dict)  # set by the evaluation (EpisodeMetrics)

    @property
    def num_frames(self) -> int:
        return int(self.qpos.shape[0])


class RecordingCarryEnv(CarryEnv):
    """CarryEnv that records qpos per environment and control step (module docstring)."""

    def __init__(self, cfg):
        if not cfg.auto_reset:
            raise ValueError("RecordingCarryEnv records through the auto-reset: EnvConfig.auto_reset must be True")
        super().__init__(cfg)
        self._frames: list[list[np.ndarray]] = [[] for _ in range(self.num_envs)]
        self._targets = np.zeros((self.num_envs, 3))
        self._finished: dict[int, SceneRecording] = {}

    def _reset_envs(self, envs: np.ndarray) -> None:
        for e in np.asarray(envs).tolist():
            if self._frames[e]:  # an episode was running: datas[e] still holds its final state
                self._frames[e].append(self.datas[e].qpos.copy())
                # cfg.table, not the spec's name: a table file's path, so the scene can be rebuilt
                self._finished[e] = SceneRecording(
                    self.cfg.table, self.team_size, self.cfg.body, np.stack(self._frames[e]), self._targets[e].copy()
                )
        super()._reset_envs(envs)
        for e in np.asarray(envs).tolist():
            self._frames[e] = [self.datas[e].qpos.copy()]
            self._targets[e] = self.target[e]

    def step(self, actions: np.ndarray):
        out = super().step(actions)
        for e in np.flatnonzero(~out.done):  # ended ones were recorded (and restarted) in _reset_envs
            self._frames[e].append(self.datas[e].qpos.copy())
        return out

    def take_recording(self, env_index: int) -> SceneRecording:
        """The motion of the episode of `env_index` that ended in the last step."""
        return self._finished.pop(int(env_index))

    def discard_finished(self) -> None:
        self._finished.clear()


# ---- kinematic replay ---------------------------------------------------------------------------


@lru_cache(maxsize=8)
def scene_model(team_size: int, table: str, body: str):
    """(MjModel, layout) of a scene, as CarryEnv builds it (masses do not enter kinematics)."""

    model = build_scene(team_size, table, body)
    return model, body_class(body).scene_layout(model, team_size)


def scene_arrays(rec: SceneRecording) -> dict[str, np.ndarray]:
    """Semantic arrays of a recording (module docstring, scene.npz), by replaying its qpos:
    the table's and the target here, the agents' by their body (`AgentBody.replay_arrays`)."""

    model, lay = scene_model(rec.team_size, rec.table, rec.body)
    if rec.qpos.shape[1] != model.nq:
        raise ValueError(
            f"recording has qpos of width {rec.qpos.shape[1]}, the {rec.table} n={rec.team_size} "
            f"{rec.body} scene {model.nq}"
        )
    tq = lay.table_qpos
    out = {
        "table_pos": rec.qpos[:, tq : tq + 3].copy(),
        "table_quat": wxyz_to_xyzw(rec.qpos[:, tq + 3 : tq + 7]),
        "target_pos": np.asarray(rec.target, dtype=np.float64),
    }
    out.update(body_class(rec.body).replay_arrays(model, lay, rec.qpos))
    return out


# ---- writing ------------------------------------------------------------------------------------


def scene_npz_arrays(rec: SceneRecording, arrays: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:

    a = scene_arrays(rec) if arrays is None else arrays
    skeleton = body_kind(rec.body).skeleton
    out = {
        "scene_format": np.array(SCENE_FORMAT),
        # a team rollout of teamhoi.motion.formats.npz too where the body has the skeleton
        "format": np.array(npz.FORMAT if skeleton else SCENE_FORMAT),
        "fps": np.array(float(rec.fps)),
        "team_size": np.array(int(rec.team_size)),
        "table_name": np.array(rec.table),
        "body": np.array(rec.body),
        "qpos": rec.qpos.astype(np.float64),
        "metrics_json": np.array(json.dumps(json_safe(rec.metrics), sort_keys=True)),
    }
    out.update({k: v.astype(np.float32) for k, v in a.items()})  # the table's, the target's and the agents' arrays
    out.update(body_class(rec.body).scene_names())
    return out


def agent_clips(arrays: dict[str, np.ndarray], fps: float, name: str = "agent") -> list:
    """One teamhoi.motion.clip.Clip per humanoid agent (float64, exact hinge values)."""

    n = arrays["root_pos"].shape[1]
    return [
        Clip(
            fps=fps,
            root_pos=np.asarray(arrays["root_pos"][:, i], dtype=np.float64),
            root_quat=np.asarray(arrays["root_quat"][:, i], dtype=np.float64),
            dof_pos=np.asarray(arrays["dof_pos"][:, i], dtype=np.float64),
            name=f"{name}_{i}",
        )
        for i in range(n)
    ]


def write_table_files(
    folder: Path, fps: float, pos: np.ndarray, quat: np.ndarray, size: tuple[float, ...], stem: str = "table"
) -> list[Path]:
    """`<stem>.bvh` (one joint) and `<stem>.csv` of the table's trajectory."""

    folder.mkdir(parents=True, exist_ok=True)
    bvh_path, csv_path = folder / f"{stem}.bvh", folder / f"{stem}.csv"
    save_rigid(bvh_path, "table", fps, pos, quat, end_site=(0.5 * float(size[0]), 0.0, 0.0))
    lines = ["step,time_s,x,y,z,qx,qy,qz,qw"]
    for t in range(pos.shape[0]):
        lines.append(f"{t},{t / fps:.6f}," + ",".join(f"{v:.6f}" for v in (*pos[t], *quat[t])))
    csv_path.write_text("\n".join(lines) + "\n")
    return [bvh_path, csv_path]


def write_episode(rec: SceneRecording, folder: str | Path) -> dict[str, Any]:
    """Write one episode's files (module docstring) into `folder`; returns the manifest entry."""

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    arrays = scene_arrays(rec)
    write_npz_deterministic(folder / "scene.npz", scene_npz_arrays(rec, arrays))
    files = ["scene.npz"]
    if body_kind(rec.body).skeleton:
        for i, clip in enumerate(agent_clips(arrays, rec.fps)):
            bvh.save(clip, folder / f"agent_{i}.bvh")
            files.append(f"agent_{i}.bvh")
    else:
        log.info(
            "%s: %s bodies have no humanoid skeleton; no agent BVH written (scene.npz has their root "
            "and their own arrays)",
            folder,
            rec.body,
        )
    table_paths = write_table_files(
        folder, rec.fps, arrays["table_pos"], arrays["table_quat"], load_table(rec.table).size
    )
    files += [p.name for p in table_paths]
    return {
        "path": str(folder),
        "files": files,
        "frames": rec.num_frames,
        "table": rec.table,
        "team_size": rec.team_size,
        "body": rec.body,
        "metrics": json_safe(rec.metrics),
    }


def episode_folder(out: str | Path, table: str, team_size: int, index: int, policy_tag: str = "") -> Path:

    sub = f"{table_label(table)}_n{team_size}" + (f"_{policy_tag}" if policy_tag else "")
    return Path(out) / sub / f"episode_{index:05d}"


# ---- reading back -------------------------------------------------------------------------------


def is_scene_file(path: str | Path) -> bool:
    p = Path(path)
    if p.suffix.lower() != ".npz" or not p.is_file():
        return False
    try:
        with np.load(p, allow_pickle=False) as f:
            return "scene_format" in f.files and str(f["scene_format"]) == SCENE_FORMAT
    except Exception:  # noqa: BLE001 - not an npz: not a scene file
        return False


def load_scene(path: str | Path) -> SceneRecording:
    """A scene.npz back as a SceneRecording (qpos, target, table, team size, body, metrics)."""
    p = Path(path)
    with np.load(p, allow_pickle=False) as f:
        d = {k: f[k] for k in f.files}
    if str(d.get("scene_format", "")) != SCENE_FORMAT:
        raise ValueError(f"{p}: not a TeamHOI scene file (scene_format {SCENE_FORMAT!r} missing)")
    for key in ("qpos", "target_pos", "team_size", "table_name", "body", "fps"):
        if key not in d:
            raise ValueError(f"{p}: scene file lacks {key!r}")
    return SceneRecording(
        table=str(d["table_name"]),
        team_size=int(d["team_size"]),
        body=str(d["body"]),
        qpos=d["qpos"].astype(np.float64),
        target=d["target_pos"].astype(np.float64),
        fps=float(d["fps"]),
        metrics=json.loads(str(d.get("metrics_json", "{}"))),
    )


def export_scene_bvh(scene_path: str | Path, dst: str | Path) -> list[Path]:
    """`teamhoi motions export scene.npz DST.bvh`: `<DST stem>_agent<i>.bvh` for every agent and
    `<DST stem>_table.bvh` / `.csv` next to DST."""

    rec = load_scene(scene_path)
    if not body_kind(rec.body).skeleton:
        raise ValueError(f"{scene_path}: a {rec.body} scene has no humanoid skeleton to write as BVH")
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    arrays = scene_arrays(rec)
    out = []
    for i, clip in enumerate(agent_clips(arrays, rec.fps)):
        p = dst.with_name(f"{dst.stem}_agent{i}.bvh")
        bvh.save(clip, p)
        out.append(p)
    out += write_table_files(
        dst.parent,
        rec.fps,
        arrays["table_pos"],
        arrays["table_quat"],
        load_table(rec.table).size,
        stem=f"{dst.stem}_table",
    )
    return out
