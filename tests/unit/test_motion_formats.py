"""Importers / exporters and clip operations: round trips, reference files, bad input."""

import shutil
from pathlib import Path

import numpy as np
import pytest

from teamhoi import rotations as R
from teamhoi.motion import ops
from teamhoi.motion import skeleton as S
from teamhoi.motion.clip import MotionError
from teamhoi.motion.dataset import MotionDataset
from teamhoi.motion.formats import amass, bvh, load_clip, npz, poselib
from teamhoi.sim import humanoid_spec as H

REPO = Path(__file__).resolve().parents[2]
CMU = REPO.parent / "shared" / "motions" / "cmu_amp"
WALK = CMU / "amp_humanoid_walk.npy"
needs_cmu = pytest.mark.skipif(not WALK.exists(), reason=f"reference clips not found at {CMU}")
BUILTIN = REPO / "assets" / "motions"


def _clip():
    return load_clip(BUILTIN / "turn_left_walk.npz")


@needs_cmu
def test_poselib_import_reproduces_local_rotations():
    for name in ("walk", "run", "hop"):
        path = CMU / f"amp_humanoid_{name}.npy"
        clip = poselib.load(path)
        local = R.quat_normalize(poselib.local_rotations(path))
        ours = S.joint_quat_to_local_rot(clip.joint_quat, clip.root_quat)
        _, ang = R.quat_to_axis_angle(R.quat_mul(R.quat_conjugate(local), ours))
        assert ang.max() < 1e-5, name
        assert clip.fps == 60 and clip.num_frames == local.shape[0]


@needs_cmu
def test_reference_dataset_yaml_layout_loads_unchanged(tmp_path):
    # the reference's layout: YAML next to the .npy clips, relative file names
    for name in ("walk", "run"):
        shutil.copy(CMU / f"amp_humanoid_{name}.npy", tmp_path / f"amp_humanoid_{name}.npy")
    (tmp_path / "dataset_amp_humanoid.yaml").write_text(
        'motions:\n  - file: "amp_humanoid_walk.npy"\n    weight: 0.5\n  - file: "amp_humanoid_run.npy"\n    weight: 1.5\n'
    )
    ds = MotionDataset.from_yaml(tmp_path / "dataset_amp_humanoid.yaml")
    assert len(ds) == 2
    np.testing.assert_allclose(ds.probs, [0.25, 0.75])
    ids, _ = ds.sample_times(4000, np.random.default_rng(0))
    assert abs(np.mean(ids == 1) - 0.75) < 0.03


@pytest.mark.parametrize("ext", [".bvh", ".npz", ".npy"])
def test_export_import_round_trip(tmp_path, ext):
    clip = _clip()
    path = tmp_path / f"clip{ext}"
    from teamhoi.motion.formats import save_clip

    save_clip(clip, path)
    back = load_clip(path)
    assert back.num_frames == clip.num_frames and abs(back.fps - clip.fps) < 1e-9
    np.testing.assert_allclose(back.dof_pos, clip.dof_pos, atol=1e-5)
    np.testing.assert_allclose(back.body_pos, clip.body_pos, atol=1e-5)


@needs_cmu
def test_bvh_round_trip_of_mocap_joint_angles(tmp_path):
    clip = poselib.load(WALK)
    bvh.save(clip, tmp_path / "walk.bvh")
    back = bvh.load(tmp_path / "walk.bvh")
    np.testing.assert_allclose(back.dof_pos, clip.dof_pos, atol=1e-5)


def test_npz_team_rollout_export_and_agent_import(tmp_path):
    a, b = _clip(), ops.mirror(_clip())
    pos = np.stack((a.body_pos, b.body_pos), axis=1)
    quat = np.stack((a.body_quat, b.body_quat), axis=1)
    npz.save_rollout(tmp_path / "team.npz", a.fps, pos, quat)
    with pytest.raises(MotionError, match="agent"):
        npz.load(tmp_path / "team.npz")
    back = npz.load(tmp_path / "team.npz", agent=1)  # joints recovered from body rotations
    np.testing.assert_allclose(back.body_pos, b.body_pos, atol=1e-4)
    files = bvh.save_rollout(tmp_path / "team.bvh", a.fps, pos, quat)
    assert [f.name for f in files] == ["team_agent0.bvh", "team_agent1.bvh"]
    np.testing.assert_allclose(bvh.load(files[0]).dof_pos, a.dof_pos, atol=1e-4)


def test_bvh_foreign_convention_with_mapping(tmp_path):
    # A y-up BVH, centimetres, other joint names, one frame with the left knee bent 40 deg
    # about the BVH's lateral axis (x when facing +z with y up).
    names = {j.name: f"J_{j.body}" for j in H.JOINTS}
    lines = [
        "HIERARCHY",
        "ROOT Hips",
        "{",
        "  OFFSET 0 0 0",
        "  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation",
    ]

    def joint(name, children, depth):
        ind = "  " * depth
        out = [
            f"{ind}JOINT {name}",
            f"{ind}{{",
            f"{ind}  OFFSET 0 -10 0",
            f"{ind}  CHANNELS 3 Zrotation Xrotation Yrotation",
        ]
        for c in children:
            out += joint(c, [], depth + 1)
        if not children:
            out += [f"{ind}  End Site", f"{ind}  {{", f"{ind}    OFFSET 0 -10 0", f"{ind}  }}"]
        return out + [f"{ind}}}"]

    order = [j.body for j in H.JOINTS]
    for body in order:  # flat hierarchy is enough for mapping local rotations
        lines += joint(f"J_{body}", [], 1)
    lines += ["}", "MOTION", "Frames: 1", "Frame Time: 0.033333"]
    vals = [0.0, 85.0, 0.0, 0.0, 0.0, 0.0]
    for body in order:
        vals += [0.0, 40.0 if body == "left_shin" else 0.0, 0.0]
    lines.append(" ".join(str(v) for v in vals))
    (tmp_path / "foreign.bvh").write_text("\n".join(lines) + "\n")
    mapping = ["up_axis: y", "forward_axis: z", "scale: 0.01", "root: Hips", "joints:"]
    mapping += [f"  {j}: [{n}]" for j, n in names.items()]
    (tmp_path / "map.yaml").write_text("\n".join(mapping) + "\n")
    clip = bvh.load(tmp_path / "foreign.bvh", mapping=tmp_path / "map.yaml")
    assert clip.fps == 30
    np.testing.assert_allclose(clip.root_pos[0], [0.0, 0.0, 0.85], atol=1e-9)  # y-up 85 cm -> z 0.85 m
    knee = H.DOF_NAMES.index("left_knee")
    assert abs(clip.dof_pos[0, knee] - np.deg2rad(40.0)) < 1e-9
    assert np.abs(np.delete(clip.dof_pos[0], knee)).max() < 1e-9
    with pytest.raises(MotionError, match="wrong skeleton"):
        bvh.load(tmp_path / "foreign.bvh")  # default mapping: our names are not in this file


def test_amass_frames_rest_pose_and_knee():
    T = 3
    poses = np.zeros((T, 156))
    poses[:, 0:3] = [np.pi / 2, 0.0, 0.0]  # SMPL y-up body -> z-up world (AMASS convention)
    poses[1, 3 * amass._J["left_knee"]] = 0.7  # flexion about SMPL x (subject's left)
    trans = np.tile([0.0, 0.0, 0.9], (T, 1))
    clip = amass.smpl_to_clip(poses, trans, fps=120.0, ground=False)
    root_x = R.quat_rotate(clip.root_quat[0], np.array([1.0, 0.0, 0.0]))
    root_z = R.quat_rotate(clip.root_quat[0], np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(root_z, [0, 0, 1], atol=1e-9)  # upright
    np.testing.assert_allclose(root_x, [0, -1, 0], atol=1e-9)  # SMPL faces +z_smpl -> -y world
    # T-pose: arms horizontal sideways (hands at shoulder height)
    p = clip.body_pos[0]
    for side in ("right", "left"):
        sh, hand = p[H.BODY_NAMES.index(f"{side}_upper_arm")], p[H.BODY_NAMES.index(f"{side}_hand")]
        assert abs(hand[2] - sh[2]) < 1e-9 and np.linalg.norm(hand - sh) > 0.5
    assert abs(clip.dof_pos[1, H.DOF_NAMES.index("left_knee")] - 0.7) < 1e-9
    grounded = ops.ground_align(clip, mode="min")
    assert abs(ops.lowest_foot_heights(grounded).min()) < 1e-9


def _write_poselib(path, d):
    np.save(path, d, allow_pickle=True)


@needs_cmu
@pytest.mark.parametrize("problem", ["nan", "zero_frames", "wrong_skeleton", "wrong_offsets", "not_motion"])
def test_corrupt_poselib_files_fail_with_file_and_problem(tmp_path, problem):
    d = np.load(WALK, allow_pickle=True).item()
    if problem == "nan":
        d["rotation"]["arr"] = d["rotation"]["arr"].copy()
        d["rotation"]["arr"][5, 3, 0] = np.nan
        expect = "NaN"
    elif problem == "zero_frames":
        d["rotation"]["arr"] = d["rotation"]["arr"][:0]
        d["root_translation"]["arr"] = d["root_translation"]["arr"][:0]
        expect = "zero frames"
    elif problem == "wrong_skeleton":
        d["skeleton_tree"] = dict(d["skeleton_tree"], node_names=["hips"] + d["skeleton_tree"]["node_names"][1:])
        expect = "wrong skeleton"
    elif problem == "wrong_offsets":
        lt = d["skeleton_tree"]["local_translation"]["arr"].copy()
        lt[10, 2] = -0.5
        d["skeleton_tree"] = dict(d["skeleton_tree"], local_translation={"arr": lt})
        expect = "right_shin"
    else:
        d["__name__"] = "SkeletonState"
        expect = "SkeletonMotion"
    path = tmp_path / f"{problem}.npy"
    _write_poselib(path, d)
    with pytest.raises(MotionError, match=expect) as e:
        load_clip(path)
    assert str(path) in str(e.value)


def test_corrupt_npz_and_dataset_errors(tmp_path):
    clip = _clip()
    arrays = npz.clip_arrays(clip, with_bodies=False)
    arrays["dof_pos"] = arrays["dof_pos"].copy()
    arrays["dof_pos"][3, 7] = np.nan
    npz.write_npz_deterministic(tmp_path / "nan.npz", arrays)
    with pytest.raises(MotionError, match="nan.npz: dof_pos contains NaN"):
        load_clip(tmp_path / "nan.npz")
    arrays = npz.clip_arrays(clip, with_bodies=False)
    arrays["dof_pos"] = arrays["dof_pos"][:, :20]
    arrays.pop("dof_names")
    npz.write_npz_deterministic(tmp_path / "short.npz", arrays)
    with pytest.raises(MotionError, match=r"short.npz: dof_pos has shape \(301, 20\)"):
        load_clip(tmp_path / "short.npz")
    (tmp_path / "bad.yaml").write_text("motions:\n  - file: missing.npz\n    weight: -1\n")
    with pytest.raises(MotionError, match=r"bad.yaml: motions\[0\].weight must be a positive number"):
        MotionDataset.from_yaml(tmp_path / "bad.yaml")
    (tmp_path / "missing.yaml").write_text("motions:\n  - file: missing.npz\n    weight: 1\n")
    with pytest.raises(MotionError, match="missing.npz: file not found"):
        MotionDataset.from_yaml(tmp_path / "missing.yaml")


def test_ops_reverse_mirror_trim_resample():
    clip = _clip()
    np.testing.assert_allclose(ops.reverse(ops.reverse(clip)).dof_pos, clip.dof_pos)
    twice = ops.mirror(ops.mirror(clip))
    np.testing.assert_allclose(twice.dof_pos, clip.dof_pos, atol=1e-12)
    np.testing.assert_allclose(twice.body_pos, clip.body_pos, atol=1e-12)
    m = ops.mirror(clip)
    # mirrored bodies: y negated, left and right swapped
    swap = [
        H.BODY_NAMES.index(n.replace("right_", "X").replace("left_", "right_").replace("X", "left_"))
        for n in H.BODY_NAMES
    ]
    np.testing.assert_allclose(m.body_pos, clip.body_pos[:, swap] * [1, -1, 1], atol=1e-9)
    # a left turn mirrored turns right
    assert R.heading_angle(clip.root_quat[-1]) > 1.0 and R.heading_angle(m.root_quat[-1]) < -1.0
    rev = ops.reverse(clip)
    np.testing.assert_allclose(rev.root_lin_vel[::-1][5:-5], -clip.root_lin_vel[5:-5], atol=1e-9)
    tr = ops.trim(clip, 1.0, 2.5)
    assert abs(tr.duration - 1.5) < 1e-9
    rs = ops.resample(clip, 30.0)
    assert rs.fps == 30 and rs.num_frames == int(clip.duration * 30) + 1
    np.testing.assert_allclose(rs.body_pos[::3], clip.body_pos[::6][: len(rs.body_pos[::3])], atol=1e-6)
    with pytest.raises(MotionError, match="trim"):
        ops.trim(clip, 2.0, 1.0)


def test_example_bvh_mapping_parses_and_bad_mapping_is_reported(tmp_path):
    m = bvh.read_mapping(BUILTIN / "bvh_maps" / "example_yup_tpose.yaml")
    np.testing.assert_allclose(m.axis_change(), [[0, 0, 1], [1, 0, 0], [0, 1, 0]])
    assert m.joints["abdomen"] == ["Spine", "Spine1"] and m.scale == 0.01
    (tmp_path / "bad.yaml").write_text("up_axis: y\nforward_axis: z\njoints:\n  abdomen: [Spine]\n")
    with pytest.raises(MotionError, match="must map every one of our joints"):
        bvh.read_mapping(tmp_path / "bad.yaml")
