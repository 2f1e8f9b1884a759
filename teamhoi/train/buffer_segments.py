"""The discriminator's window buffers in a checkpoint as segment files, each written once
(issue 36): the replay and the two demo buffers (~2 GB at paper sizes) change by a few
contiguous rows per update (the kept ~1 % of the windows, `demo_refresh` demo windows), yet
a checkpoint carrying them whole rewrote all of them every `checkpoint_every_s`.

A buffer is cut into segments of SEGMENT_ROWS rows. A checkpoint's buffer entry keeps the
buffer's counters (size, head, total_stored, capacity) and, instead of its `data` and
`flags`, `segments`: the names of the segment files (in `segments/` beside the checkpoint)
that hold rows [i * SEGMENT_ROWS, (i + 1) * SEGMENT_ROWS) of it. A snapshot copies and
names only the segments written to since the last checkpoint that reached the disk (the
rows a circular buffer wrote between two `total_stored` counts are contiguous, so this is
known from the counters alone); the others are the earlier checkpoint's files. The schema
is schema 2: `load_checkpoint` puts `data` and `flags` back from the files
(`resolve_segments`), so every reader sees the buffer entry it always saw, and a
checkpoint written whole (the trainers', older services') loads as before.

Files are named `<buffer>.<segment>.<iteration>.pt` (the checkpoint that wrote them) and
deleted once no kept checkpoint names them (`prune_segments`, after the checkpoints are
pruned). A segment file is written before the checkpoint that names it, atomically, so a
crash leaves the older checkpoints whole.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import torch

from teamhoi.train.atomic import atomic_write

SEGMENT_ROWS = 8192  # 20 MB of 625-float windows: a few per update at paper sizes
SEGMENTS_DIR = "segments"


def _dirty(capacity: int, head: int, delta: int, n_segments: int, rows: int) -> set[int]:
    """Segments holding the `delta` rows written just before `head` (circularly)."""
    if delta <= 0 or delta >= capacity:
        return set(range(n_segments)) if delta else set()
    start = (head - delta) % capacity
    ranges = [(start, start + delta)] if start + delta <= capacity else [(start, capacity), (0, head)]
    return {i for lo, hi in ranges for i in range(lo // rows, (hi - 1) // rows + 1)}


class BufferSegments:
    """The segment files of one learner's buffers (module docstring). `snapshot` runs on the
    update thread (it copies the changed segments); `committed` is called by the checkpoint
    writer once a checkpoint holding a snapshot is on disk: later snapshots are relative to
    it, so a checkpoint that failed or was superseded costs a larger next one, never a
    missing segment."""

    def __init__(self, segment_rows: int = SEGMENT_ROWS) -> None:
        if segment_rows < 1:
            raise ValueError(f"segment_rows: {segment_rows} is out of range; allowed range [1, inf)")
        self.rows = int(segment_rows)
        self._lock = threading.Lock()
        # buffer name -> (total_stored, segment names) of the newest checkpoint on disk
        self._on_disk: dict[str, tuple[int, list[str]]] = {}

    def snapshot(
        self, buffers: dict[str, Any], iteration: int
    ) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, torch.Tensor]]]:
        """(the buffers' checkpoint entries, the segment files to write: name -> tensors)
        for `buffers` (name -> teamhoi.rl.amp.WindowBuffer)."""
        entries: dict[str, dict[str, Any]] = {}
        files: dict[str, dict[str, torch.Tensor]] = {}
        with self._lock:
            on_disk = dict(self._on_disk)
        for name, buf in buffers.items():
            S = self.rows
            n = -(-int(buf.size) // S)
            prev = on_disk.get(name)
            if prev is None:
                dirty = set(range(n))
            else:
                dirty = _dirty(buf.capacity, buf.head, int(buf.total_stored) - prev[0], n, S)
            names = []
            for i in range(n):
                if prev is not None and i not in dirty and i < len(prev[1]):
                    names.append(prev[1][i])
                    continue
                seg = f"{name}.{i:05d}.{int(iteration):08d}.pt"
                lo, hi = i * S, min((i + 1) * S, int(buf.size))
                files[seg] = {"data": buf.data[lo:hi].cpu().clone(), "flags": buf.flags[lo:hi].cpu().clone()}
                names.append(seg)
            entries[name] = {
                "size": int(buf.size),
                "head": int(buf.head),
                "total_stored": int(buf.total_stored),
                "capacity": int(buf.capacity),
                "segments": names,
            }
        return entries, files

    def committed(self, entries: dict[str, dict[str, Any]]) -> None:
        """A checkpoint with these buffer entries is on disk."""
        with self._lock:
            for name, e in entries.items():
                self._on_disk[name] = (int(e["total_stored"]), list(e["segments"]))


def buffer_entries(state: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The buffer entries of a checkpoint state that name segment files."""
    disc = state.get("discriminators")
    if not isinstance(disc, dict):
        return {}
    return {k: v for k, v in disc.items() if isinstance(v, dict) and "segments" in v}


def write_segments(folder: Path, files: dict[str, dict[str, torch.Tensor]], named: list[str]) -> None:
    """Write `files` into `folder`/segments (atomically each) and check that every other
    file a checkpoint names (`named`) is there, before that checkpoint is written."""
    seg_dir = Path(folder) / SEGMENTS_DIR
    seg_dir.mkdir(parents=True, exist_ok=True)
    for name, tensors in files.items():
        atomic_write(seg_dir / name, lambda fh, t=tensors: torch.save(t, fh))
    missing = [n for n in named if n not in files and not (seg_dir / n).is_file()]
    if missing:
        raise FileNotFoundError(f"{seg_dir}: the segment files {missing[:3]} a checkpoint names are gone")


def resolve_segments(state: dict[str, Any], folder: Path) -> None:
    """Put `data` and `flags` back into every buffer entry that names segment files in
    `folder`/segments (in place); FileNotFoundError naming a missing one."""
    seg_dir = Path(folder) / SEGMENTS_DIR
    for entry in buffer_entries(state).values():
        parts = []
        for name in entry.pop("segments"):
            path = seg_dir / name
            if not path.is_file():
                raise FileNotFoundError(f"segment file {str(path)!r} of the checkpoint is missing")
            parts.append(torch.load(path, map_location="cpu", weights_only=True))
        entry["data"] = torch.cat([p["data"] for p in parts]) if parts else None
        entry["flags"] = torch.cat([p["flags"] for p in parts]) if parts else None


def prune_segments(folder: Path, named: set[str]) -> int:
    """Delete the segment files of `folder`/segments that no kept checkpoint names (`named`:
    the names its checkpoints' buffer entries hold; pruned checkpoints' files, debris of a
    failed write); returns how many were deleted."""
    seg_dir = Path(folder) / SEGMENTS_DIR
    if not seg_dir.is_dir():
        return 0
    gone = 0
    for p in seg_dir.iterdir():
        if p.name not in named:
            p.unlink(missing_ok=True)
            gone += 1
    return gone
