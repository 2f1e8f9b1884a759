"""Reference motion datasets: a YAML list of clips with weights, sampled as AMP windows.

File layout (the reference implementation's, loaded unchanged):

    motions:
      - file: amp_humanoid_walk.npy   # path relative to the YAML file's folder
        weight: 1.0

Clips are drawn with probability weight / sum(weights) (not by length, as the reference
does), and the newest frame time t0 uniformly in [4/30, duration] so that the whole 5-frame
window (t0, t0 - 1/30, ..., t0 - 4/30) lies inside the clip (spec 6; reference rule). Clips
shorter than a window clamp to their end frames.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from teamhoi.motion.amp import AMP_FRAME_DIM, AMP_FRAME_DT, AMP_WINDOW, amp_frames_from_clip_sample, mask_arm_features
from teamhoi.motion.clip import Clip, FrameTable, MotionError
from teamhoi.motion.formats import load_clip

log = logging.getLogger(__name__)
WINDOW_OFFSETS = -AMP_FRAME_DT * np.arange(AMP_WINDOW)  # newest first
_CHUNK = 4096  # windows per vectorised pass: bounds temporaries; measured fastest of 256..16384


def window_times(t0: np.ndarray) -> np.ndarray:
    """(N,) newest-frame times -> (N, 5) frame times, newest first."""
    return np.asarray(t0, dtype=np.float64)[..., None] + WINDOW_OFFSETS


def windows_from_table(table: FrameTable, clip_ids: np.ndarray, t0: np.ndarray) -> np.ndarray:
    """(N, 625) float32 AMP windows of the given clips at the given newest-frame times."""
    clip_ids = np.asarray(clip_ids, dtype=np.int64)
    t0 = np.asarray(t0, dtype=np.float64)
    out = np.empty((len(t0), AMP_WINDOW * AMP_FRAME_DIM), dtype=np.float32)
    for s in range(0, len(t0), _CHUNK):
        ids = np.repeat(clip_ids[s : s + _CHUNK, None], AMP_WINDOW, axis=1)
        sample = table.sample(ids, window_times(t0[s : s + _CHUNK]))
        frames = amp_frames_from_clip_sample(sample)  # (n, 5, 125)
        out[s : s + _CHUNK] = frames.reshape(frames.shape[0], -1)
    return out


def clip_windows(clip: Clip, t0: np.ndarray) -> np.ndarray:
    """AMP windows (N, 625) of one clip at newest-frame times t0 (N,)."""
    t0 = np.asarray(t0, dtype=np.float64)
    return windows_from_table(FrameTable([clip]), np.zeros(len(t0), dtype=np.int64), t0)


@dataclass
class MotionEntry:
    file: Path
    weight: float


def read_dataset_yaml(path: str | Path) -> list[MotionEntry]:
    """Parse and validate a dataset YAML; errors name the file, the entry and the field."""

    path = Path(path)
    if not path.exists():
        raise MotionError(f"{path}: dataset file not found")
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise MotionError(f"{path}: not valid YAML ({e})") from e
    if not isinstance(doc, dict) or "motions" not in doc:
        raise MotionError(f"{path}: a dataset YAML needs a top-level 'motions' list of {{file, weight}}")
    motions = doc["motions"]
    if not isinstance(motions, list) or not motions:
        raise MotionError(f"{path}: 'motions' must be a non-empty list of {{file, weight}}")
    entries = []
    for i, m in enumerate(motions):
        if not isinstance(m, dict) or "file" not in m:
            raise MotionError(f"{path}: motions[{i}] must be a mapping with 'file' (and 'weight'), got {m!r}")
        unknown = set(m) - {"file", "weight"}
        if unknown:
            raise MotionError(f"{path}: motions[{i}] has unknown keys {sorted(unknown)}; allowed: file, weight")
        if "weight" not in m:
            log.warning("%s: motions[%d] (%s) has no weight; using 1.0", path, i, m["file"])
        weight = m.get("weight", 1.0)
        if not isinstance(weight, (int, float)) or not np.isfinite(weight) or weight <= 0:
            raise MotionError(f"{path}: motions[{i}].weight must be a positive number, got {weight!r}")
        f = Path(str(m["file"]))
        entries.append(MotionEntry(file=f if f.is_absolute() else path.parent / f, weight=float(weight)))
    return entries


class MotionDataset:
    """Weighted clips plus a vectorised sampler of AMP demo windows."""

    def __init__(self, clips: list[Clip], weights: list[float] | np.ndarray, source: str = ""):
        if len(clips) == 0:
            raise MotionError(f"{source or 'MotionDataset'}: no clips")
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (len(clips),) or np.any(~np.isfinite(w)) or np.any(w <= 0):
            raise MotionError(
                f"{source or 'MotionDataset'}: weights must be {len(clips)} positive numbers, got {w.tolist()}"
            )
        self.clips = list(clips)
        self.weights = w
        self.probs = w / w.sum()
        self.source = source
        self.table = FrameTable(self.clips)

    @classmethod
    def from_yaml(cls, path: str | Path) -> MotionDataset:

        entries = read_dataset_yaml(path)
        clips = [load_clip(e.file) for e in entries]
        return cls(clips, [e.weight for e in entries], source=str(path))

    @classmethod
    def from_path(cls, path: str | Path) -> MotionDataset:
        """A dataset YAML, or a single clip file (weight 1)."""
        path = Path(path)
        if path.suffix.lower() in (".yaml", ".yml"):
            return cls.from_yaml(path)

        return cls([load_clip(path)], [1.0], source=str(path))

    def __len__(self) -> int:
        return len(self.clips)

    @property
    def total_duration(self) -> float:
        return float(sum(c.duration for c in self.clips))

    def sample_times(self, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(clip ids, newest-frame times) for `count` windows (module doc)."""
        ids = rng.choice(len(self.clips), size=count, p=self.probs)
        span = (AMP_WINDOW - 1) * AMP_FRAME_DT
        dur = self.table.duration[ids]
        lo = np.minimum(span, dur)
        t0 = lo + rng.random(count) * (dur - lo)
        return ids, t0

    def sample_windows(self, count: int, rng: np.random.Generator, masked: bool = False) -> np.ndarray:
        """(count, 625) float32 AMP windows, newest frame first, at random clips and times."""
        ids, t0 = self.sample_times(count, rng)
        w = windows_from_table(self.table, ids, t0)
        return mask_arm_features(w) if masked else w
