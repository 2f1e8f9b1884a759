"""`teamhoi play` (issue 37): a checkpoint's policy on one team size rendered to an MP4 through
`teamhoi eval`'s video path; `--viewer` without a display is refused in one line before any
episode runs. Subprocesses set MUJOCO_GL before MuJoCo is imported (as test_eval_export); the
video check skips with the reason when no offscreen GL backend works."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
ENV = dict(
    os.environ,
    MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
    OMP_NUM_THREADS="1",
    PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
)


def teamhoi(cwd, *args, env=ENV, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "teamhoi.cli", *map(str, args)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    cwd = tmp_path_factory.mktemp("play")
    r = teamhoi(cwd, "train", "--single-process", "--preset", "smoke", "--iterations", "1", "--output", "runs/one")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return cwd


def test_play_renders_the_policy_to_an_mp4(run_dir):
    import imageio.v3 as iio

    r = teamhoi(
        run_dir, "play", "--checkpoint", "runs/one", "--team-size", "2", "--episode-length", "30", "--out", "two.mp4"
    )
    if r.returncode != 0 and "offscreen rendering failed" in r.stderr:
        pytest.skip(f"no offscreen GL backend ({ENV['MUJOCO_GL']}): {r.stderr.strip().splitlines()[-1]}")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    frames = iio.imread(run_dir / "two.mp4")
    line = next(x for x in r.stdout.splitlines() if x.startswith("video: "))
    assert line.startswith(f"video: {len(frames)} frames of 1 episode(s) of square:2 ")
    # at most the 31 frames of a 30-step episode, then its last frame held (teamhoi.evaluation.video.HOLD_S)
    from teamhoi.evaluation.video import HOLD_S

    assert frames.shape[1:] == (360, 640, 3) and 2 <= len(frames) <= 31 + round(HOLD_S * 30)
    assert "square        2        1" in r.stdout  # the episode's figures, eval's table row


def test_viewer_without_a_display_is_refused_before_anything_runs(run_dir):
    env = {k: v for k, v in ENV.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = teamhoi(run_dir, "play", "--checkpoint", "runs/one", "--team-size", "2", "--viewer", "--out", "v.mp4", env=env)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == (
        "teamhoi play: error: --viewer: no display ($DISPLAY / $WAYLAND_DISPLAY unset); the "
        "MP4 (--out) is the way to watch here (--debug for the traceback)"
    )
    assert not (run_dir / "v.mp4").exists()


def test_eval_and_play_on_a_table_file_outside_the_assets(run_dir):
    """A table given by path (issue 37): evaluated, exported and rebuilt from its recording."""
    import json

    from teamhoi.evaluation.export import load_scene, scene_arrays
    from teamhoi.sim.tables import TABLES_DIR, table_label

    (run_dir / "mine").mkdir(exist_ok=True)
    text = (TABLES_DIR / "square.yaml").read_text().replace("name: square", "name: desk")
    (run_dir / "mine" / "desk.yaml").write_text(text)
    desk = str((run_dir / "mine" / "desk.yaml").resolve())
    r = teamhoi(
        run_dir,
        "eval",
        "--checkpoint",
        "runs/one",
        "--tables",
        "mine/desk.yaml",
        "--team-sizes",
        "2",
        "--episodes",
        "2",
        "--episode-length",
        "30",
        "--out",
        "ev",
        "--export",
        "ev/motion",
        "--no-progress",
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    doc = json.loads((run_dir / "ev" / "tables.json").read_text())
    assert desk in json.dumps(doc)
    scenes = sorted((run_dir / "ev" / "motion" / f"{table_label(desk)}_n2").glob("episode_*/scene.npz"))
    assert len(scenes) == 2 and table_label(desk).startswith("desk-")
    rec = load_scene(scenes[0])
    assert rec.table == desk and scene_arrays(rec)["table_pos"].shape == (rec.num_frames, 3)
