"""`teamhoi eval --export` and `--video` (issue 26): the team's motion out as scene npz, one BVH
per agent and the table's trajectory; read back by our BVH importer (joint angles within
1e-5 rad), by a third-party BVH reader (bvhio: world joint positions = MuJoCo's bodies), and by
`teamhoi motions export|play`; recording changes no figure; multi-episode videos.

Subprocesses set MUJOCO_GL before MuJoCo is imported (as test_eval_command); the video checks
skip with the reason when no offscreen GL backend works."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from teamhoi.evaluation import video as V

REPO = Path(__file__).resolve().parents[2]
ENV = dict(
    os.environ,
    MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
    OMP_NUM_THREADS="1",
    PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
)


def teamhoi(*args, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "teamhoi.cli", *map(str, args)],
        cwd=REPO,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def skip_without_gl(r):
    if r.returncode != 0 and "offscreen rendering failed" in r.stderr:
        pytest.skip(f"no offscreen GL backend ({ENV['MUJOCO_GL']}): {r.stderr.strip().splitlines()[-1]}")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    r = teamhoi(
        "eval",
        "--random-policy",
        "--tables",
        "rectangle",
        "--team-sizes",
        "3",
        "--episodes",
        "3",
        "--episode-length",
        "40",
        "--num-envs",
        "2",
        "--export",
        out / "motion",
        "--json",
        out / "eval.json",
        "--no-progress",
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return out


def test_export_writes_every_episode_and_bvh_round_trips(exported):
    from teamhoi.evaluation.export import load_scene, scene_arrays
    from teamhoi.motion.formats import bvh, npz
    from teamhoi.sim import humanoid_spec as H

    manifest = json.loads((exported / "motion" / "export.json").read_text())
    doc = json.loads((exported / "eval.json").read_text())
    assert [e["episode"] for e in manifest["episodes"]] == [0, 1, 2]
    # the exported episodes are the evaluated ones: same metrics, same order
    assert [e["metrics"] for e in manifest["episodes"]] == doc["episodes"]
    folder = exported / "motion" / "rectangle_n3" / "episode_00001"
    assert sorted(p.name for p in folder.iterdir()) == [
        "agent_0.bvh",
        "agent_1.bvh",
        "agent_2.bvh",
        "scene.npz",
        "table.bvh",
        "table.csv",
    ]
    rec = load_scene(folder / "scene.npz")
    assert (rec.team_size, rec.table, rec.body) == (3, "rectangle", "humanoid")
    assert rec.num_frames == rec.metrics["length"] + 1  # the reset state and every step's
    arr = scene_arrays(rec)
    with np.load(folder / "scene.npz") as f:
        assert str(f["table_name"]) == "rectangle" and int(f["team_size"]) == 3
        np.testing.assert_allclose(f["body_pos"], arr["body_pos"], atol=1e-6)
        np.testing.assert_allclose(f["table_pos"][0], [0.0, 0.0, 0.85], atol=1e-6)  # spec 3 reset pose
    for i in range(3):
        clip = bvh.load(folder / f"agent_{i}.bvh")  # our importer, default mapping
        assert clip.num_frames == rec.num_frames and clip.fps == 30
        assert np.abs(clip.dof_pos - arr["dof_pos"][:, i]).max() < 1e-5  # joint angles (rad)
        assert np.abs(clip.root_pos - arr["root_pos"][:, i]).max() < 1e-5  # world-placed
        assert np.abs(clip.body_pos - arr["body_pos"][:, i]).max() < 1e-5  # its FK = MuJoCo's bodies
        one = npz.load(folder / "scene.npz", agent=i)  # the scene is a team rollout of our npz format
        assert np.abs(one.dof_pos - arr["dof_pos"][:, i]).max() < 1e-5
    # the table's trajectory: the BVH's root channels are its pose
    table = bvh.parse((folder / "table.bvh").read_text())
    np.testing.assert_allclose(table.frames[:, :3], arr["table_pos"], atol=1e-6)
    csv = np.loadtxt(folder / "table.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(csv[:, 2:5], arr["table_pos"], atol=1e-6)
    np.testing.assert_allclose(np.abs((csv[:, 5:9] * arr["table_quat"]).sum(-1)), 1.0, atol=1e-5)
    assert H.NUM_BODIES == arr["body_pos"].shape[2]


def test_bvh_parses_with_a_third_party_reader(exported):
    """bvhio (PyPI) reads our BVH; its world joint positions are MuJoCo's body positions."""
    bvhio = pytest.importorskip("bvhio")
    from teamhoi.evaluation.export import load_scene, scene_arrays
    from teamhoi.sim import humanoid_spec as H

    folder = exported / "motion" / "rectangle_n3" / "episode_00000"
    arr = scene_arrays(load_scene(folder / "scene.npz"))
    root = bvhio.readAsHierarchy(str(folder / "agent_2.bvh"))
    joints = [j for j, _, _ in root.layout()]
    assert len(joints) == 13 and joints[0].Name == "pelvis"  # 15 bodies less the hands (End Sites)
    worst = 0.0
    for t in range(arr["body_pos"].shape[0]):
        root.loadPose(t)
        for j in joints:
            ours = arr["body_pos"][t, 2, H.BODY_NAMES.index(j.Name)]
            worst = max(worst, float(np.abs(np.array(j.PositionWorld) - ours).max()))
    assert worst < 1e-5, worst


def test_motions_export_and_play_read_the_scene(exported, tmp_path):
    folder = exported / "motion" / "rectangle_n3" / "episode_00002"
    r = teamhoi("motions", "export", folder / "scene.npz", tmp_path / "team.bvh")
    assert r.returncode == 0, r.stderr
    for i in range(3):  # the whole team: the same files eval wrote
        assert (tmp_path / f"team_agent{i}.bvh").read_text() == (folder / f"agent_{i}.bvh").read_text()
    assert (tmp_path / "team_table.bvh").read_text() == (folder / "table.bvh").read_text()
    r = teamhoi("motions", "export", folder / "scene.npz", tmp_path / "one.bvh", "--agent", "1")
    assert r.returncode == 0, r.stderr
    from teamhoi.motion.formats import bvh

    a, b = bvh.load(tmp_path / "one.bvh"), bvh.load(folder / "agent_1.bvh")
    assert np.abs(a.dof_pos - b.dof_pos).max() < 1e-5
    r = teamhoi(
        "motions",
        "play",
        folder / "scene.npz",
        "--out",
        tmp_path / "team.mp4",
        "--width",
        "96",
        "--height",
        "64",
        "--camera",
        "top",
    )
    skip_without_gl(r)
    assert r.returncode == 0, r.stderr
    import imageio.v2 as imageio

    from teamhoi.evaluation.export import load_scene

    frames = [f for f in imageio.get_reader(str(tmp_path / "team.mp4"))]
    # every recorded frame, then the last one held 1 s (30 frames at the default 30 fps) with the outcome
    assert len(frames) == load_scene(folder / "scene.npz").num_frames + 30 and frames[0].shape == (64, 96, 3)


def test_recording_changes_no_figure():
    """RecordingCarryEnv steps exactly as CarryEnv: --export / --video leave the figures alone."""
    from teamhoi.evaluation.export import RecordingCarryEnv
    from teamhoi.evaluation.policy import RandomPolicy
    from teamhoi.evaluation.runner import EvalSettings, run_episode_results

    s = EvalSettings(team_size=2, table="round", episodes=5, body="mover", episode_length=25, num_envs=2, seed=4)
    plain = run_episode_results(RandomPolicy(4, seed=2), s)
    rec = run_episode_results(RandomPolicy(4, seed=2), s, recording_env=RecordingCarryEnv)
    assert json.dumps([asdict(r.metrics) for r in plain]) == json.dumps([asdict(r.metrics) for r in rec])
    assert all(r.recording.num_frames == r.metrics.length + 1 for r in rec)
    assert all(r.recording is None for r in plain)


def test_video_tiles_and_sequences_several_episodes(tmp_path):
    import imageio.v2 as imageio

    for layout in ("tile", "sequence"):
        out_mp4, out_json = tmp_path / f"{layout}.mp4", tmp_path / f"{layout}.json"
        r = teamhoi(
            "eval",
            "--random-policy",
            "--tables",
            "square",
            "--team-sizes",
            "2",
            "--episodes",
            "3",
            "--episode-length",
            "20",
            "--num-envs",
            "3",
            "--video",
            out_mp4,
            "--video-episodes",
            "3",
            "--video-layout",
            layout,
            "--camera",
            "fixed",
            "--video-size",
            "128x96",
            "--json",
            out_json,
            "--no-progress",
        )
        skip_without_gl(r)
        assert r.returncode == 0, r.stderr[-2000:]
        episodes = json.loads(out_json.read_text())["episodes"]
        lengths = [e["length"] for e in episodes]
        frames = [f for f in imageio.get_reader(str(out_mp4))]
        hold = 30  # 1 s at 30 fps: the last frame held with the outcome
        expected = max(lengths) + 1 + hold if layout == "tile" else sum(n + 1 + hold for n in lengths)
        assert len(frames) == expected, (layout, lengths)
        # the held frames: all alike, the outcome written across the middle in its colour
        held = np.stack(frames[-hold:]).astype(np.int16)
        assert np.abs(held - held[0]).max() <= 12  # (H.264 noise)
        outcome = "FELL" if episodes[-1]["fell"] else "TIMEOUT"  # random policy: never a success
        colour = np.array(V.OUTCOME_COLOURS[outcome])
        middle = held[0][40:56] if layout == "sequence" else held[0][:48][16:32]
        assert (np.abs(middle - colour).sum(axis=-1) < 90).any(), (layout, outcome)
        assert not (np.abs(frames[0][40:56].astype(np.int16) - colour).sum(axis=-1) < 40).all()
        assert frames[0].shape == (96, 128, 3) and frames[-1].std() > 1.0
        # a caption: white text on a dark band at the top left
        band = frames[0][: 96 // 12, : 128 // 3].max(axis=-1)
        assert (band > 180).any() and (band < 60).any()
        if layout == "tile":  # 3 episodes in a 2 x 2 grid: three scenes and an empty (black) tile
            assert frames[-1][48:, 64:].max() < 20 and frames[-1][:48, 64:].std() > 1.0
