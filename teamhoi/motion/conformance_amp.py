"""Our AMP outputs for the conformance file `amp_features.npz` (conformance README).

For each reference clip {walk, run, hop} (`amp_humanoid_{clip}.npy` in `clips_dir`) and the
file's `{clip}_times`, compute with OUR code: the 625-value windows (newest first, frames
1/30 s apart), their masked version, and the state at t0. `{clip}_dof_pos` is given in the
reference's joint-value convention (exp map for 3-DoF joints), because that is what the
vectors hold; our own hinge values of the same rotation are `ClipSample.dof_pos`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from teamhoi import rotations as R
from teamhoi.motion import skeleton as S
from teamhoi.motion.amp import mask_arm_features
from teamhoi.motion.dataset import clip_windows
from teamhoi.motion.formats import poselib

CONFORMANCE_CLIPS = ("walk", "run", "hop")


def amp_conformance_outputs(data: dict[str, np.ndarray], clips_dir: Path) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    clips_dir = Path(clips_dir)
    for name in CONFORMANCE_CLIPS:
        key = f"{name}_times"
        if key not in data:
            raise KeyError(f"amp_features.npz lacks '{key}'")
        clip = poselib.load(clips_dir / f"amp_humanoid_{name}.npy")
        times = np.asarray(data[key], dtype=np.float64)
        windows = clip_windows(clip, times)
        state = clip.sample(times)
        out[f"{name}_features"] = windows
        out[f"{name}_masked"] = mask_arm_features(windows)
        out[f"{name}_dof_pos"] = S.joint_quat_to_reference_dof(state.joint_quat).astype(np.float32)
        out[f"{name}_root_pos"] = state.root_pos.astype(np.float32)
        # The vectors store the slerped root rotation; pick the hemisphere of the expected
        # value when it is given so q and -q (the same rotation) compare equal.
        q = R.quat_canonical(state.root_quat)
        ref_key = f"{name}_root_rot"
        if ref_key in data:
            ref = np.asarray(data[ref_key], dtype=np.float64)
            q = np.where(np.sum(q * ref, axis=-1, keepdims=True) < 0, -q, q)
        out[f"{name}_root_rot"] = q.astype(np.float32)
    return out
