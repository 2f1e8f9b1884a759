"""The MuJoCo humanoid driven by clip joint angles reproduces the clip's FK; CLI commands."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
WALK = REPO.parent / "shared" / "motions" / "cmu_amp" / "amp_humanoid_walk.npy"
HUMANOID_XML = REPO / "assets" / "humanoid.xml"


@pytest.mark.skipif(not WALK.exists(), reason=f"reference clip not found at {WALK}")
@pytest.mark.skipif(not HUMANOID_XML.exists(), reason="assets/humanoid.xml not written yet")
def test_mujoco_playback_matches_clip_forward_kinematics():
    from teamhoi.motion.formats import poselib
    from teamhoi.motion.play import KinematicHumanoid, fk_errors

    clip = poselib.load(WALK)
    humanoid = KinematicHumanoid()
    err = fk_errors(clip, humanoid)  # every frame, every body
    assert err.shape == (clip.num_frames, 15)
    assert err.max() < 0.01, f"max body position error {err.max():.4f} m"
    # rotations too: MuJoCo's body frames equal the clip's FK frames
    humanoid.set_pose(clip.root_pos[40], clip.root_quat[40], clip.dof_pos[40])
    dots = np.abs(np.sum(humanoid.body_quat_xyzw() * clip.body_quat[40], axis=-1))
    assert dots.min() > 1 - 1e-6


def _run_cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "teamhoi.cli", "motions", *args], cwd=REPO, capture_output=True, text=True,
                          env=env, timeout=300)


def test_cli_info_strict_builtin_sets():
    from teamhoi import cli

    for name in ("near_table.yaml", "far_table.yaml"):
        assert cli.main(["motions", "info", "--strict", str(REPO / "assets" / "motions" / name)]) == 0


def test_cli_info_fails_on_corrupt_file(tmp_path, capsys):
    from teamhoi import cli

    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    (tmp_path / "set.yaml").write_text(f"motions:\n  - file: bad.npz\n    weight: 1\n  - file: {REPO / 'assets' / 'motions' / 'stand.npz'}\n    weight: 1\n")
    assert cli.main(["motions", "info", str(tmp_path / "set.yaml")]) == 1
    out = capsys.readouterr().out
    assert "LOAD ERROR" in out and "bad.npz" in out


@pytest.mark.skipif(not HUMANOID_XML.exists(), reason="assets/humanoid.xml not written yet")
def test_cli_play_writes_mp4(tmp_path):
    # a short clip, tiny frames; a separate process so MUJOCO_GL applies before MuJoCo loads
    short = tmp_path / "short.npz"
    r = _run_cli("import", str(REPO / "assets" / "motions" / "lift.npz"), str(short), "--trim", "1.0", "1.5")
    assert r.returncode == 0, r.stderr
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    out = tmp_path / "lift.mp4"
    r = _run_cli("play", str(short), "--out", str(out), "--width", "160", "--height", "120", env=env)
    if r.returncode != 0 and ("offscreen rendering failed" in r.stderr or "gl" in r.stderr.lower()):
        pytest.skip(f"no offscreen GL backend ({env['MUJOCO_GL']}): {r.stderr.strip().splitlines()[-1]}")
    assert r.returncode == 0, r.stderr
    assert out.stat().st_size > 1000
    assert "max FK error 0.000 cm" in r.stdout
