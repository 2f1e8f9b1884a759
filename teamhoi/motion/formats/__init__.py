"""Motion file formats: poselib SkeletonMotion .npy, AMASS .npz, BVH, plain .npz.

`load_clip(path)` picks the reader from the file name; `save_clip(clip, path)` the writer.
"""

from __future__ import annotations

from pathlib import Path

from teamhoi.motion.clip import Clip, MotionError
from teamhoi.motion.formats import amass, bvh, npz, poselib

READERS = {".npy": "poselib", ".npz": "npz", ".bvh": "bvh"}


def load_clip(path: str | Path, **kwargs) -> Clip:
    """Load a clip by extension: .npy poselib, .npz ours or AMASS (by content), .bvh."""
    path = Path(path)
    if not path.exists():
        raise MotionError(f"{path}: file not found")
    ext = path.suffix.lower()
    if ext == ".npy":
        return poselib.load(path)
    if ext == ".npz":
        if amass.is_amass_file(path):
            return amass.load(path, **kwargs)
        return npz.load(path, **kwargs)
    if ext == ".bvh":
        return bvh.load(path, **kwargs)
    raise MotionError(f"{path}: unknown motion file type {ext!r}; allowed: .npy (poselib), .npz (ours or AMASS), .bvh")


def save_clip(clip: Clip, path: str | Path, **kwargs) -> None:
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".npz":
        npz.save(clip, path)
    elif ext == ".bvh":
        bvh.save(clip, path, **kwargs)
    elif ext == ".npy":
        poselib.save(clip, path)
    else:
        raise MotionError(f"{path}: cannot write {ext!r}; allowed: .npz, .bvh, .npy (poselib)")
