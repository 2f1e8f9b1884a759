"""Built-in reference set: quality, determinism, dataset files, window sampling."""

import hashlib
from pathlib import Path

import numpy as np
import pytest

from teamhoi.motion import synth
from teamhoi.motion.amp import AMP_FRAME_DIM, amp_frames_from_clip_sample
from teamhoi.motion.dataset import MotionDataset, clip_windows, read_dataset_yaml
from teamhoi.motion.formats import load_clip
from teamhoi.motion.quality import evaluate, foot_corners_world

REPO = Path(__file__).resolve().parents[2]
BUILTIN = REPO / "assets" / "motions"
SETS = ("far_table", "near_table", "far_table_stage1", "near_table_stage1")


def _md5(p: Path) -> str:
    return hashlib.md5(p.read_bytes()).hexdigest()


def _same_npz(a: Path, b: Path) -> str | None:
    """None when the two archives hold the same arrays: same keys, shapes and dtypes, integer
    and text arrays identical, floats within 1e-12. Not bit identity: numpy's vectorised sin /
    cos / exp differ in the last bit between CPUs (an AVX-512 box and an AMD EPYC without it
    differed by 1.8e-17 in one clip's dof_pos), so a byte hash fails on some machines."""
    x, y = np.load(a), np.load(b)
    if sorted(x.files) != sorted(y.files):
        return f"keys {sorted(x.files)} != {sorted(y.files)}"
    for k in x.files:
        u, v = x[k], y[k]
        if u.shape != v.shape or u.dtype != v.dtype:
            return f"{k}: {u.shape} {u.dtype} != {v.shape} {v.dtype}"
        if np.issubdtype(u.dtype, np.floating):
            if not np.allclose(u, v, rtol=0.0, atol=1e-12):
                return f"{k}: max difference {np.abs(u - v).max():.3g}"
        elif not np.array_equal(u, v):
            return f"{k}: values differ"
    return None


def test_synth_rebuilds_the_committed_assets(tmp_path):
    written = synth.write_builtin_set(tmp_path)
    assert {p.name for p in written} == {p.name for p in BUILTIN.iterdir() if p.suffix in (".npz", ".yaml")}
    for p in written:
        hint = f"{p.name} differs from the committed asset: run `{synth.SYNTH_COMMAND}`"
        if p.suffix == ".npz":
            diff = _same_npz(p, BUILTIN / p.name)
            assert diff is None, f"{hint} ({diff})"
        else:
            assert _md5(p) == _md5(BUILTIN / p.name), hint
    total = sum(p.stat().st_size for p in written)
    assert total < 3_000_000


@pytest.mark.parametrize("name", sorted(p.stem for p in BUILTIN.glob("*.npz")))
def test_builtin_clip_quality(name):
    clip = load_clip(BUILTIN / f"{name}.npz")
    q = evaluate(clip)
    assert q.ok, f"{name}: {q.failures()}"
    assert q.max_skate < 0.02 and q.min_foot_height >= -0.01 and q.limit_violation_frames == 0
    if "walk" in name or "sidestep" in name:
        assert q.steps >= 6  # the feet really step (contact segments detected)


def test_quality_check_detects_skating_and_penetration():
    clip = load_clip(BUILTIN / "walk_forward_1.0.npz")
    # drag the whole body forward twice as fast as the feet step: planted feet slide
    slide = clip.with_arrays(root_pos=clip.root_pos * np.array([2.0, 1.0, 1.0]))
    assert not evaluate(slide).skating_ok
    sunk = clip.with_arrays(root_pos=clip.root_pos - np.array([0.0, 0.0, 0.03]))
    assert not evaluate(sunk).ground_ok
    elbow = 9  # right_elbow, range -160..0 deg
    bent = clip.with_arrays(dof_pos=clip.dof_pos + np.eye(28)[elbow] * 1.0)  # hyperextended
    q = evaluate(bent)
    assert not q.limits_ok and q.worst_dof == "right_elbow" and q.max_limit_violation_deg > 30


def test_dataset_sets_follow_spec_split():
    entries = {s: {e.file.stem: e.weight for e in read_dataset_yaml(BUILTIN / f"{s}.yaml")} for s in SETS}
    assert not any("backward" in n or "lift" in n for n in entries["far_table"])
    assert any("backward" in n for n in entries["near_table"])
    assert not any("backward" in n for n in entries["near_table_stage1"])
    assert entries["near_table"]["lift"] == 2.0 and entries["near_table_stage1"]["lift_reversed"] == 2.0
    # no standing clip: neither spec 6 nor the reference's near_table*.yaml has one (issue 33)
    assert not any("stand" == n for s in SETS for n in entries[s])
    assert any("sidestep" in n for n in entries["far_table_stage1"])


def test_sample_windows_are_newest_first_and_follow_the_rule():
    ds = MotionDataset.from_yaml(BUILTIN / "near_table.yaml")
    rng = np.random.default_rng(0)
    w = ds.sample_windows(2000, rng)
    assert w.shape == (2000, 625) and w.dtype == np.float32 and np.all(np.isfinite(w))
    masked = ds.sample_windows(10, rng, masked=True)
    assert np.all(masked.reshape(10, 5, 125)[..., 113:119] == 0)
    clip = ds.clips[0]
    t0 = np.array([1.0, 2.5])
    win = clip_windows(clip, t0).reshape(2, 5, AMP_FRAME_DIM)
    for k in range(5):
        np.testing.assert_allclose(win[:, k], amp_frames_from_clip_sample(clip.sample(t0 - k / 30.0)), atol=1e-6)
    # windows stay inside the clip: t0 in [4/30, duration]
    ids, times = ds.sample_times(5000, rng)
    assert times.min() >= 4 / 30 - 1e-9 and np.all(times <= ds.table.duration[ids] + 1e-9)


def test_lift_clip_reaches_table_edge_then_lift_height():
    clip = load_clip(BUILTIN / "lift.npz")
    hands = clip.body_pos[:, [5, 8]]
    lowest_reach = hands[:, :, 2].min(axis=1)
    assert 0.75 <= lowest_reach.min() <= 0.85
    assert 0.9 <= hands[-1, :, 2].min() <= 0.97
    assert hands[int(1.8 * clip.fps), :, 0].min() > 0.3  # in front of the body
    feet = foot_corners_world(clip)[..., :2]
    assert np.abs(feet - feet[:1]).max() < 1e-3  # feet planted throughout
