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
    return subprocess.run(
        [sys.executable, "-m", "teamhoi.cli", "motions", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )


def test_cli_info_strict_builtin_sets():
    from teamhoi import cli

    for name in ("near_table.yaml", "far_table.yaml"):
        assert cli.main(["motions", "info", "--strict", str(REPO / "assets" / "motions" / name)]) == 0


def test_cli_info_fails_on_corrupt_file(tmp_path, capsys):
    from teamhoi import cli

    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    (tmp_path / "set.yaml").write_text(
        f"motions:\n  - file: bad.npz\n    weight: 1\n  - file: {REPO / 'assets' / 'motions' / 'stand.npz'}\n    weight: 1\n"
    )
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


def _sim_vs_clip_errors(clip, humanoid, every):
    """AMP frames from MuJoCo's own body state (qpos + hinge rates by forward differences)
    vs the clip's frames, at every `every`-th frame: abs errors (frames, 125)."""
    import mujoco

    from teamhoi import rotations as R
    from teamhoi.motion.amp import amp_frames_from_body_state, amp_frames_from_clip_sample
    from teamhoi.sim import humanoid_spec as H
    from teamhoi.sim.state import BodyState

    m, d = humanoid.model, humanoid.data
    dof_adr = np.array([m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in H.DOF_NAMES])
    root_dof = m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "root")]
    frames = np.arange(0, clip.num_frames - 1, every)
    hinge_rate = np.diff(clip.dof_pos, axis=0) * clip.fps
    pos, quat, lin, ang = [], [], [], []
    v6 = np.zeros(6)
    for t in frames:
        humanoid.set_pose(clip.root_pos[t], clip.root_quat[t], clip.dof_pos[t])
        d.qvel[:] = 0.0
        d.qvel[root_dof : root_dof + 3] = clip.root_lin_vel[t]  # free joint: world linear
        d.qvel[root_dof + 3 : root_dof + 6] = R.quat_rotate_inverse(
            clip.root_quat[t], clip.root_ang_vel[t]
        )  # local angular
        d.qvel[dof_adr] = hinge_rate[t]
        mujoco.mj_forward(m, d)
        a, v = [], []
        for b in humanoid.body_ids:
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, b, v6, 0)  # world orientation
            a.append(v6[:3].copy())
            v.append(v6[3:].copy())
        pos.append(humanoid.body_pos())
        quat.append(humanoid.body_quat_xyzw())
        ang.append(a)
        lin.append(v)
    bs = BodyState(
        *(np.asarray(x, dtype=np.float32)[None] for x in (pos, quat, lin, ang)),
        dof_pos=clip.dof_pos[frames][None].astype(np.float32),
        dof_vel=hinge_rate[frames][None].astype(np.float32),
    )
    sim = amp_frames_from_body_state(bs)[0]
    assert sim.shape == (len(frames), 125)
    return np.abs(sim - amp_frames_from_clip_sample(clip.sample(frames / clip.fps)))


@pytest.mark.skipif(not HUMANOID_XML.exists(), reason="assets/humanoid.xml not written yet")
def test_simulated_state_gives_the_clip_features():
    """spec 6: one joint-velocity definition for simulator and reference. MuJoCo driven by a
    clip's hinge values and rates yields the clip's features; the joint velocities differ
    only by the finite-difference error (hinges vs rotations), which shrinks with the step."""
    from teamhoi.motion import ops
    from teamhoi.motion.formats import load_clip
    from teamhoi.motion.play import KinematicHumanoid

    clip = load_clip(REPO / "assets" / "motions" / "turn_left_walk.npz")
    humanoid = KinematicHumanoid()
    err60 = _sim_vs_clip_errors(clip, humanoid, every=3)
    err240 = _sim_vs_clip_errors(ops.resample(clip, 240.0), humanoid, every=12)
    for err in (err60, err240):
        assert np.delete(err, np.r_[85:113], axis=1).max() < 1e-4
    jv60, jv240 = err60[:, 85:113].max(), err240[:, 85:113].max()
    assert jv60 < 0.25 and jv240 < 0.05 and jv240 < 0.35 * jv60, (jv60, jv240)
