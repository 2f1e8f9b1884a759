"""The run-folder layout and its index, `<run>/checkpoints.json`: the one place every reader
(`teamhoi eval`, `teamhoi status`, `--init-from`, `--resume`, `--curriculum`) learns which
checkpoints a run has, whatever mode wrote it (`newest_checkpoint` is the run's newest).

Run-folder layout, one for every mode (single-process, pipelined, local and cluster
services, learner groups: a group's rank 0 writes):

    <run>/config.yaml, metrics.jsonl, ...      the run's configuration and logs
    <run>/checkpoints.json                     this index
    <run>/policy/ckpt_<it>.pt                  kind "policy": the PPO learner component
                                               (+ the sampler when a trainer wrote it)
    <run>/discriminator/ckpt_<it>.pt           kind "discriminator": the discriminators (AMP runs)
    <run>/policy.safetensors, policy.json      the deployable policy of the newest policy checkpoint

Policy and discriminator state live apart in every mode because the services' learner and
discriminator are separate processes that checkpoint on their own (services/run/serve.py);
a trainer writes both kinds for each iteration it checkpoints (teamhoi.train.checkpoint).

The file (format `teamhoi-checkpoints`, version 2):

    {"format": "teamhoi-checkpoints", "version": 2, "mode": "single-process", "iterations": 100,
     "state": "running" | "finished" | "interrupted",
     "checkpoints": [{"kind": "policy", "iteration": 50, "path": "policy/ckpt_00000050.pt"}, ...]}

Paths are relative to the run folder (a copied or moved run stays readable). Writers
(`checkpoint.save_checkpoint` after every save and prune, the training loop and the
launcher for `mode` / `iterations` / `state`) rewrite it atomically (teamhoi.train.atomic)
under an exclusive `flock` of the run folder, because the learner and the discriminator
processes of one run update it concurrently.

Earlier layouts are read, never written or removed (`OLD_FOLDERS`): the trainers' one file
per iteration at the run root (policy and discriminators in one file: listed under both
kinds) and the learner service's `learner/`, with their version-1 index (kinds "trainer",
"learner", "discriminator") or, written before any index, found by scanning those folders.
A run continued from an earlier layout keeps its old files and writes the new folders.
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
INDEX_VERSION = 2
KINDS = ("policy", "discriminator")
RUN_STATES = ("running", "finished", "interrupted")
# The modes whose checkpoints hold the sampler (bit-exact --resume), and the service modes.
TRAINER_MODES = ("single-process", "pipelined")
SERVICE_MODES = ("local", "cluster")
# Earlier layouts, read only: the folders (relative to the run) that held each kind.
OLD_FOLDERS = {"policy": ("", "learner"), "discriminator": ("",)}
# A version-1 index's kinds -> the kinds that file holds in this layout.
_V1_KINDS = {"trainer": ("policy", "discriminator"), "learner": ("policy",), "discriminator": ("discriminator",)}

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
    """The folder this layout writes the checkpoints of `kind` to."""
    if kind not in KINDS:
        raise ValueError(f"checkpoint kind must be one of {list(KINDS)}, got {kind!r}")
    return Path(run_dir) / kind


def run_folder_of(checkpoint: str | Path) -> Path:
    """The run folder a checkpoint file belongs to (above its kind's folder, or an earlier
    layout's `learner/`; the folder itself for an earlier trainer's file at the run root)."""
    folder = Path(checkpoint).parent
    return folder.parent if folder.name in (*KINDS, *(f for fs in OLD_FOLDERS.values() for f in fs if f)) else folder


@dataclass(frozen=True)
class CheckpointEntry:
    kind: str
    iteration: int
    path: Path  # the file (run folder / relative path)


@dataclass
class RunIndex:
    run_dir: Path
    entries: list[CheckpointEntry] = field(default_factory=list)
    mode: str | None = None  # TRAINER_MODES or SERVICE_MODES
    iterations: int | None = None  # the run's iteration budget
    state: str = "running"

    def of_kind(self, kind: str) -> list[CheckpointEntry]:
        """The checkpoints of `kind` whose files exist, oldest first (an iteration in both
        an earlier layout and this one: this layout's)."""
        found: dict[int, CheckpointEntry] = {}
        new = kind_folder(self.run_dir, kind)
        for e in self.entries:
            if e.kind == kind and e.path.is_file() and (e.iteration not in found or e.path.parent == new):
                found[e.iteration] = e
        return [found[it] for it in sorted(found)]

    def newest(self, kind: str = "policy") -> CheckpointEntry | None:
        found = self.of_kind(kind)
        return found[-1] if found else None

    @property
    def kinds(self) -> list[str]:
        """The kinds this run has checkpoints of ("policy" [+ "discriminator"])."""
        return [k for k in KINDS if self.of_kind(k)]

    def written_by_trainer(self) -> bool | None:
        """Whether a trainer (--single-process / --pipelined, whose checkpoints hold the
        sampler) or the services wrote this run; None when neither the mode nor an earlier
        layout's folder tells."""
        if self.mode in TRAINER_MODES or self.mode in SERVICE_MODES:
            return self.mode in TRAINER_MODES
        folders = {e.path.parent for e in self.of_kind("policy")}
        if self.run_dir in folders:
            return True
        return False if self.run_dir / "learner" in folders else None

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


def newest_checkpoint(run_dir: str | Path) -> CheckpointEntry | None:
    """The run's newest checkpoint (its newest policy checkpoint, in any layout): what
    `teamhoi eval`, `teamhoi status`, `--init-from`, `--resume` and a curriculum start from."""
    return run_index(run_dir).newest("policy")


def _scan(run_dir: Path) -> list[CheckpointEntry]:
    """The checkpoint files of every kind in this layout's folders and the earlier ones'."""
    return sorted(
        (
            CheckpointEntry(kind, it, p)
            for kind in KINDS
            for folder in (kind, *OLD_FOLDERS[kind])
            for it, p in list_checkpoints(run_dir / folder)
        ),
        key=_order,
    )


def _order(e: CheckpointEntry) -> tuple[int, int, str]:
    return KINDS.index(e.kind), e.iteration, str(e.path)


def _entries(run_dir: Path, doc: dict) -> list[CheckpointEntry]:
    """The entries of an index document of either version (a version-1 kind becomes the
    kinds its file holds, `_V1_KINDS`)."""
    version = doc.get("version")
    if version not in (1, INDEX_VERSION):
        raise ValueError(f"version {version!r}, this teamhoi reads versions 1..{INDEX_VERSION}")
    out = []
    for c in doc["checkpoints"]:
        kind = str(c["kind"])
        kinds = _V1_KINDS.get(kind) if version == 1 else (kind,) if kind in KINDS else None
        if kinds is None:
            raise ValueError(f"checkpoint kind {kind!r}")
        out += [CheckpointEntry(k, int(c["iteration"]), run_dir / str(c["path"])) for k in kinds]
    return sorted(out, key=_order)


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
        entries = _entries(run_dir, doc)
        state = str(doc.get("state", "running"))
        if state not in RUN_STATES:
            raise ValueError(f"state {state!r}")
        iterations = doc.get("iterations")
        return RunIndex(run_dir, entries, doc.get("mode"), None if iterations is None else int(iterations), state)
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise RunFolderError(f"{path}: not a {INDEX_FORMAT} index of version 1..{INDEX_VERSION} ({exc})") from None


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
    """Rewrite the index (as version 2, whichever version it was): the entries of `kind`
    re-read from its folder (after a save and prune), and `mode` / `iterations` / `state`
    where given. Atomic, under the folder's lock."""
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
            # this layout's folder re-read; an earlier layout's files stay listed while they exist
            folder = kind_folder(run_dir, kind)
            index.entries = [
                e for e in index.entries if e.kind != kind or (e.path.parent != folder and e.path.is_file())
            ] + [CheckpointEntry(kind, it, p) for it, p in list_checkpoints(folder)]
            index.entries.sort(key=_order)
        index.mode = mode if mode is not None else index.mode
        index.iterations = int(iterations) if iterations is not None else index.iterations
        index.state = state if state is not None else index.state
        text = json.dumps(index.to_json(), indent=1) + "\n"
        atomic_write(run_dir / INDEX_NAME, lambda fh: fh.write(text.encode()))
    return index
