"""The checkpoint index of a run folder: `<run>/checkpoints.json`, the one place every reader
(`teamhoi eval`, `teamhoi status`, `--init-from`, `--resume`, `--curriculum`) learns which
checkpoints a run has, whatever mode wrote it.

Run-folder layout (every mode):

    <run>/config.yaml, metrics.jsonl, ...     the run's configuration and logs
    <run>/checkpoints.json                    this index
    <run>/ckpt_<it>.pt                        kind "trainer": --single-process / --pipelined
    <run>/learner/ckpt_<it>.pt                kind "learner": the PPO learner service
    <run>/discriminator/ckpt_<it>.pt          kind "discriminator": the discriminator service

The service modes keep two folders because the learner and the discriminator are separate
processes that checkpoint on their own (services/run/serve.py); the index lists them
side by side. The file (format `teamhoi-checkpoints`, version 1):

    {"format": "teamhoi-checkpoints", "version": 1, "mode": "single-process", "iterations": 100,
     "state": "running" | "finished" | "interrupted",
     "checkpoints": [{"kind": "trainer", "iteration": 50, "path": "ckpt_00000050.pt"}, ...]}

Paths are relative to the run folder (a copied or moved run stays readable). Writers
(`checkpoint.save_checkpoint` after every save and prune, the training loop and the
launcher for `mode` / `iterations` / `state`) rewrite it atomically (teamhoi.train.atomic)
under an exclusive `flock` of the run folder, because the learner and the discriminator
processes of one run update it concurrently. A folder written before the index existed is
read by scanning for `ckpt_<it>.pt` (kinds by folder).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from teamhoi.schema import ConfigError
from teamhoi.train.atomic import atomic_write

INDEX_NAME = "checkpoints.json"
INDEX_FORMAT = "teamhoi-checkpoints"
INDEX_VERSION = 1
KINDS = ("trainer", "learner", "discriminator")
RUN_STATES = ("running", "finished", "interrupted")

_NAME = re.compile(r"^ckpt_(\d{8})\.pt$")


class RunFolderError(ConfigError):
    """A run folder that cannot be used as asked (one line naming the folder and what is allowed)."""


def checkpoint_name(iteration: int) -> str:
    return f"ckpt_{iteration:08d}.pt"


def list_checkpoints(folder: str | Path) -> list[tuple[int, Path]]:
    """(iteration, path) of every complete checkpoint file in one folder, oldest first."""
    d = Path(folder)
    if not d.is_dir():
        return []
    out = []
    for p in d.iterdir():
        m = _NAME.match(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


def kind_folder(run_dir: str | Path, kind: str) -> Path:
    """The folder that holds the checkpoints of `kind` in a run folder."""
    if kind not in KINDS:
        raise ValueError(f"checkpoint kind must be one of {list(KINDS)}, got {kind!r}")
    return Path(run_dir) if kind == "trainer" else Path(run_dir) / kind


@dataclass(frozen=True)
class CheckpointEntry:
    kind: str
    iteration: int
    path: Path  # the file (run folder / relative path)


@dataclass
class RunIndex:
    run_dir: Path
    entries: list[CheckpointEntry] = field(default_factory=list)
    mode: str | None = None  # "single-process", "pipelined", "local", "cluster"
    iterations: int | None = None  # the run's iteration budget
    state: str = "running"

    def of_kind(self, kind: str) -> list[CheckpointEntry]:
        """The checkpoints of `kind` whose files exist, oldest first."""
        return sorted((e for e in self.entries if e.kind == kind and e.path.is_file()), key=lambda e: e.iteration)

    def newest(self, kind: str) -> CheckpointEntry | None:
        found = self.of_kind(kind)
        return found[-1] if found else None

    @property
    def kinds(self) -> list[str]:
        """The kinds this run has checkpoints of ("trainer", or "learner" [+ "discriminator"])."""
        return [k for k in KINDS if self.of_kind(k)]

    def to_json(self) -> dict:
        return {
            "format": INDEX_FORMAT,
            "version": INDEX_VERSION,
            "mode": self.mode,
            "iterations": self.iterations,
            "state": self.state,
            "checkpoints": [
                {"kind": e.kind, "iteration": e.iteration, "path": os.path.relpath(e.path, self.run_dir)}
                for e in self.entries
            ],
        }


def _scan(run_dir: Path) -> list[CheckpointEntry]:
    return [CheckpointEntry(kind, it, p) for kind in KINDS for it, p in list_checkpoints(kind_folder(run_dir, kind))]


def read_index(run_dir: str | Path) -> RunIndex | None:
    """The run folder's index, None when it has none; RunFolderError for a file that is not one."""
    run_dir = Path(run_dir)
    path = run_dir / INDEX_NAME
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
        if doc.get("format") != INDEX_FORMAT:
            raise ValueError(f"format {doc.get('format')!r}")
        if doc.get("version") != INDEX_VERSION:
            raise ValueError(f"version {doc.get('version')!r}, this teamhoi reads version {INDEX_VERSION}")
        entries = [
            CheckpointEntry(str(c["kind"]), int(c["iteration"]), run_dir / str(c["path"])) for c in doc["checkpoints"]
        ]
        state = str(doc.get("state", "running"))
        if state not in RUN_STATES or any(e.kind not in KINDS for e in entries):
            raise ValueError(f"state {state!r} / kinds {sorted({e.kind for e in entries})}")
        iterations = doc.get("iterations")
        return RunIndex(run_dir, entries, doc.get("mode"), None if iterations is None else int(iterations), state)
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise RunFolderError(f"{path}: not a {INDEX_FORMAT} v{INDEX_VERSION} index ({exc})") from None


def run_index(run_dir: str | Path) -> RunIndex:
    """The index of a run folder, or one made by scanning a folder written without an index."""
    run_dir = Path(run_dir)
    return read_index(run_dir) or RunIndex(run_dir, _scan(run_dir), state="running")


@contextlib.contextmanager
def _locked(run_dir: Path):
    """An exclusive flock of the run folder itself (no lock file left behind)."""
    fd = os.open(run_dir, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def update_index(
    run_dir: str | Path,
    *,
    kind: str | None = None,
    mode: str | None = None,
    iterations: int | None = None,
    state: str | None = None,
) -> RunIndex:
    """Rewrite the index: the entries of `kind` re-read from its folder (after a save and
    prune), and `mode` / `iterations` / `state` where given. Atomic, under the folder's lock."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if state is not None and state not in RUN_STATES:
        raise ValueError(f"run state must be one of {list(RUN_STATES)}, got {state!r}")
    with _locked(run_dir):
        try:
            index = read_index(run_dir)
        except RunFolderError:
            index = None  # a damaged index is rebuilt from the folders
        if index is None:
            index = RunIndex(run_dir, _scan(run_dir))
        if kind is not None:
            index.entries = [e for e in index.entries if e.kind != kind] + [
                CheckpointEntry(kind, it, p) for it, p in list_checkpoints(kind_folder(run_dir, kind))
            ]
            index.entries.sort(key=lambda e: (KINDS.index(e.kind), e.iteration))
        index.mode = mode if mode is not None else index.mode
        index.iterations = int(iterations) if iterations is not None else index.iterations
        index.state = state if state is not None else index.state
        text = json.dumps(index.to_json(), indent=1) + "\n"
        atomic_write(run_dir / INDEX_NAME, lambda fh: fh.write(text.encode()))
    return index
