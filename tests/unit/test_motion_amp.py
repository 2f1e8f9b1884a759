"""AMP features (spec 6): layout, mask, conformance, and simulator path == clip path."""

from pathlib import Path

import numpy as np
import pytest

from teamhoi import rotations as R
from teamhoi.motion import amp
from teamhoi.motion import skeleton as S
from teamhoi.motion.formats import load_clip
from teamhoi.sim import humanoid_spec as H
from teamhoi.sim.state import BodyState

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO.parent / "shared"
CMU = SHARED / "motions" / "cmu_amp"
CONFORMANCE = REPO / "tests" / "conformance" / "amp_features.npz"  # tracked with the project
# The CMU clips are not redistributed with the project: tests that need them skip without them.
needs_shared = pytest.mark.skipif(
    not CMU.is_dir(), reason=f"CMU reference clips not found at {CMU} (not shipped with the project)"
)


def test_arm_mask_indices_match_spec():
    assert amp.AMP_FRAME_DIM == 125 and amp.AMP_WINDOW == 5
    np.testing.assert_array_equal(amp.ARM_MASK_INDICES, np.r_[25:49, 91:99, 113:119])


def test_mask_arm_features_shapes_and_values():
    x = np.ones((3, 2, 625), dtype=np.float32)
    m = amp.mask_arm_features(x)
    assert m.shape == x.shape and m.dtype == np.float32
    frames = m.reshape(3, 2, 5, 125)
    assert np.all(frames[..., amp.ARM_MASK_INDICES] == 0)
    assert frames.sum() == 3 * 2 * 5 * (125 - len(amp.ARM_MASK_INDICES))
    assert amp.mask_arm_features(np.ones(125)).sum() == 125 - 38
    with pytest.raises(ValueError, match="125 or 625"):
        amp.mask_arm_features(np.ones(124))


def test_mask_arm_features_torch():
    torch = pytest.importorskip("torch")
    x = torch.ones(4, 625)
    m = amp.mask_arm_features(x)
    assert isinstance(m, torch.Tensor) and float(m.sum()) == 4 * 5 * (125 - 38)


@needs_shared
def test_conformance_vectors():
    from teamhoi.motion.conformance_amp import amp_conformance_outputs

    data = dict(np.load(CONFORMANCE))
    out = amp_conformance_outputs(data, CMU)
    vel = np.zeros(625, dtype=bool)
    for f in range(5):
        vel[f * 125 + 85 : f * 125 + 113] = True
    for clip in ("walk", "run", "hop"):
        for kind in ("features", "masked"):
            err = np.abs(out[f"{clip}_{kind}"] - data[f"{clip}_{kind}"])
            assert err[:, ~vel].max() < 2e-3, (clip, kind)
            assert err[:, vel].max() < 0.05, (clip, kind)
        for kind in ("dof_pos", "root_pos", "root_rot"):
            assert np.abs(out[f"{clip}_{kind}"] - data[f"{clip}_{kind}"]).max() < 2e-3, (clip, kind)


def _body_state_from_clip(clip, frames):
    """A BodyState built from a clip's kinematics, with body angular velocities composed
    from the root's and the joints' relative ones (child frame), as a simulator has them."""
    pos = clip.body_pos[frames]
    quat = clip.body_quat[frames]
    ang = np.zeros(pos.shape)
    ang[:, 0] = clip.root_ang_vel[frames]
    jv = clip.joint_ang_vel[frames]
    for j, b in enumerate(S.JOINT_BODY_IDS):
        p = H.BODY_PARENTS[b]
        ang[:, b] = ang[:, p] + R.quat_rotate(quat[:, b], jv[:, j])
    for b in (H.BODY_NAMES.index("right_hand"), H.BODY_NAMES.index("left_hand")):
        ang[:, b] = ang[:, H.BODY_PARENTS[b]]
    lin = np.zeros(pos.shape)
    lin[:, 0] = clip.root_lin_vel[frames]
    add = lambda a: a.reshape((2, -1) + a.shape[1:]).astype(np.float32)  # noqa: E731  (E=2, n=...)
    return BodyState(
        add(pos), add(quat), add(lin), add(ang), add(clip.dof_pos[frames]), add(np.zeros((len(frames), 28)))
    )


def test_simulator_path_equals_clip_path():
    clip = load_clip(REPO / "assets" / "motions" / "turn_left_walk.npz")
    frames = np.arange(10, 70)
    bs = _body_state_from_clip(clip, frames)
    sim = amp.amp_frames_from_body_state(bs)
    assert sim.shape == (2, 30, 125) and sim.dtype == np.float32
    ref = amp.amp_frames_from_clip_sample(clip.sample(frames / clip.fps)).reshape(2, 30, 125)
    np.testing.assert_allclose(sim, ref, atol=2e-4)


def test_features_are_heading_invariant_and_joint_features_are_the_joint_rotation():
    clip = load_clip(REPO / "assets" / "motions" / "walk_forward_1.0.npz")
    s = clip.sample(np.array([1.0, 2.0]))
    f = amp.amp_frames_from_clip_sample(s)
    yaw = R.quat_about_axis(np.array(1.1), 2)
    s.root_pos = R.quat_rotate(np.broadcast_to(yaw, (2, 4)), s.root_pos) + np.array([3.0, -2.0, 0.0])
    s.root_quat = R.quat_mul(np.broadcast_to(yaw, (2, 4)), s.root_quat)
    s.body_pos = R.quat_rotate(np.broadcast_to(yaw, (2, 15, 4)), s.body_pos) + np.array([3.0, -2.0, 0.0])
    s.root_lin_vel = R.quat_rotate(np.broadcast_to(yaw, (2, 4)), s.root_lin_vel)
    s.root_ang_vel = R.quat_rotate(np.broadcast_to(yaw, (2, 4)), s.root_ang_vel)
    np.testing.assert_allclose(amp.amp_frames_from_clip_sample(s), f, atol=1e-5)
    # right hip 6D = rotated x and z axes of Rx Ry Rz(hinges)
    hip = H.DOF_OFFSETS[6]
    q = R.hinge_xyz_to_quat(s.dof_pos[:, hip : hip + 3])
    np.testing.assert_allclose(f[:, 13 + 6 * 6 : 13 + 6 * 7], R.quat_to_tan_norm(q), atol=1e-5)


def test_joint_velocity_definition_is_child_frame_relative_angular_velocity():
    # a shoulder rotating about the parent's z at 1 rad/s while held at 90 deg about x:
    # in the child frame that angular velocity is along the child's -y... (R^T z)
    q0 = R.quat_about_axis(np.array(np.pi / 2), 0)
    dq = R.quat_about_axis(np.array(0.01), 2)
    q1 = R.quat_mul(dq, q0)  # rotated in the parent frame
    w = S.joint_ang_vel_from_joint_quats(q0, q1, dt=0.01)
    np.testing.assert_allclose(w, R.quat_rotate_inverse(q0, np.array([0.0, 0.0, 1.0])), atol=1e-6)
