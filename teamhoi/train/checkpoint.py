"""Atomic training checkpoints that make a resumed run bit-exact (issue #4 part 5).

A checkpoint is one `torch.save` file `ckpt_<iteration:08d>.pt` in the folder of its kind
(the one run-folder layout of every mode, `teamhoi.train.checkpoint_index`: `<run>/policy/`,
`<run>/discriminator/`), in one schema (`SCHEMA_VERSION` 3):

    schema: "teamhoi-checkpoint"  schema_version: 3   kind: policy | discriminator
    iteration: int                config: the TrainConfig as a dict
    counters: {"updates": int, "samples": int, ...}    (a service adds its own counters;
                                                        the discriminator its policy "round")
    rng: python, numpy and torch global RNG states
    and the parts of the learner component its kind holds (teamhoi.train.core), under the
    same names whichever mode wrote them:
    policy:        learner: PPOLearner.state_dict() + the callbacks' entries (selection, ...);
                   sampler: the sampler's state (environments mid-episode, their RNGs, the
                   pending observations, the action-noise generator), when a trainer wrote it
    discriminator: discriminators: DiscriminatorLearner.state_dict()

A trainer (--single-process / --pipelined) checkpoints an iteration as both kinds
(`save_trainer_checkpoint`: the discriminator's file first, the policy's last, so a policy
checkpoint on disk has its discriminators beside it) and `load_newest(...,
with_discriminators=True)` joins them again; everything a run's future depends on is in the
pair, so N iterations straight == N/2 + resume + N/2, tensor for tensor.

Earlier schemas load through `upgrade`: schema 2 named the writer in `kind` (trainer |
learner | discriminator; a trainer's one file held policy and discriminators, and becomes a
policy checkpoint that still holds them); schema 1 (before `schema_version`: the trainer's
`samples` at the top, the discriminator's `round` beside its counters, no `kind`) first
becomes schema 2 (tests/unit/test_checkpoint_schema.py keeps files of each kind written by
the schema-1 writers). A schema newer than this teamhoi reads is refused in one line.

Atomicity: write to a temporary file in the SAME folder (so the rename cannot cross file
systems), flush + fsync it, `os.replace` it onto the final name, then fsync the folder so
the rename itself is durable. A crash leaves either the old set of checkpoints or the new
one, never a truncated file under a checkpoint name. Stale `*.tmp` files from a crash are
ignored by the index and removed by the next save.

Loading uses `torch.load(weights_only=True)` with the few non-tensor globals a training
checkpoint holds allow-listed (`safe_globals()`: numpy arrays and dtypes of the RNG states
and buffers, the pipelined trainer's pending batch dataclasses). Nothing is unpickled: the
sampler's environments travel inside it as plain data (`teamhoi.rl.plain_state`: arrays,
numbers, RNG states, MuJoCo integration state) that `--resume` writes back onto freshly
built environments. Checkpoints written before that held the environments pickled (bytes):
their weights still load (`--init-from`, `teamhoi eval`), `--resume` refuses them.

Every save (and prune) rewrites the run's index, `checkpoints.json`
(`teamhoi.train.checkpoint_index`), which readers go by; `load_newest(run, kind)` loads the
newest checkpoint of a kind that loads, naming and skipping a newer one that does not
(truncated, empty, not a checkpoint): what `--resume`, `--init-from` and a restarted service use.

With every policy checkpoint the deployable policy is written too (`teamhoi.train.policy_export`):
`<run>/policy.safetensors` (actor + observation normaliser + log-std) and `<run>/policy.json`.
"""

from __future__ import annotations

import logging
import pickle
import random
import threading
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy._core.multiarray import _reconstruct

from teamhoi.errors import UserError
from teamhoi.rl.batch import RolloutChunk
from teamhoi.task.metrics import EpisodeMetrics
from teamhoi.train.atomic import atomic_write
from teamhoi.train.buffer_segments import buffer_entries, prune_segments, resolve_segments, write_segments

# checkpoint_name, list_checkpoints, newest_checkpoint are re-exported: the layout lives with the index.
from teamhoi.train.checkpoint_index import (  # noqa: F401
    KINDS,
    CheckpointEntry,
    RunFolderError,
    checkpoint_name,
    kind_folder,
    list_checkpoints,
    newest_checkpoint,
    run_index,
    update_index,
)

log = logging.getLogger(__name__)

SCHEMA = "teamhoi-checkpoint"
SCHEMA_VERSION = 3
# Schema 2 named the writer in `kind`; the kind of checkpoint each writer's file is now.
_V2_KINDS = {"trainer": "policy", "learner": "policy", "discriminator": "discriminator"}


def checkpoint_state(
    kind: str, config: dict[str, Any], counters: dict[str, Any], parts: dict[str, Any]
) -> dict[str, Any]:
    """The content of a checkpoint of `kind` in the one schema (module docstring):
    `parts` are the learner component's entries of that kind (`learner` and the callbacks',
    `sampler`; `discriminators`); `iteration` and `rng` are added on save."""
    if kind not in KINDS:
        raise ValueError(f"checkpoint kind must be one of {list(KINDS)}, got {kind!r}")
    return {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "kind": kind,
        "config": config,
        "counters": dict(counters),
        **parts,
    }


def _kind_of_v1(state: dict[str, Any]) -> str:
    """The writer of a schema-1 checkpoint, from its keys: the trainers' held the sampler,
    the learner service's its counters, the discriminator service's its round."""
    if "sampler" in state:
        return "trainer"
    if "learner" in state:
        return "learner"
    return "discriminator" if "discriminators" in state else "trainer"


def upgrade(state: dict[str, Any], path: str | Path = "checkpoint") -> dict[str, Any]:
    """`state` in the current schema (module docstring), from any schema this teamhoi reads;
    CheckpointError for a newer one."""
    version = state.get("schema_version", 1)
    if not isinstance(version, int) or version < 1 or version > SCHEMA_VERSION:
        raise CheckpointError(
            path,
            f"checkpoint schema {version!r}: this teamhoi reads schemas 1..{SCHEMA_VERSION} "
            "(written by a newer teamhoi? upgrade teamhoi to read it)",
        )
    if version == SCHEMA_VERSION:
        return state
    out = dict(state)
    if version == 1:
        counters = dict(out.pop("counters", None) or {})
        counters.setdefault("updates", int(out["iteration"]))
        if "samples" in out:  # the trainers kept theirs at the top
            counters["samples"] = int(out.pop("samples"))
        if "round" in out:  # the discriminator service kept its policy round beside its counters
            counters["round"] = int(out.pop("round"))
        out.update(kind=_kind_of_v1(out), counters=counters)
    # schema 2 -> 3: the writer's name becomes the kind of checkpoint (a trainer's one file
    # is a policy checkpoint that also holds the discriminators, which readers take from it)
    out.update(schema=SCHEMA, schema_version=SCHEMA_VERSION, kind=_V2_KINDS.get(str(out.get("kind")), "policy"))
    return out


def capture_rng_state() -> dict[str, Any]:
    """Global RNG states (python `random`, numpy legacy, torch CPU and CUDA)."""
    state = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["torch_cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "torch_cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["torch_cuda"])


def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    """torch.save `obj` to `path` atomically (teamhoi.train.atomic)."""
    return atomic_write(path, lambda fh: torch.save(obj, fh))


def save_checkpoint(
    run_dir: str | Path, iteration: int, state: dict[str, Any], keep: int = 3, kind: str = "policy"
) -> Path:
    """Write `state` (+ iteration, + global RNG states) as the checkpoint of `kind` of
    `iteration` into the run folder `run_dir` (`<run>/<kind>/`, teamhoi.train.checkpoint_index).

    Keeps the newest `keep` checkpoints of the kind's folder and deletes older ones (after the
    new one is durable; an earlier layout's files are never deleted), then rewrites the run's
    index. A policy checkpoint (one holding `learner`) also writes the deployable policy.
    """
    if keep < 1:
        raise ValueError(f"keep: {keep} is out of range; allowed range [1, inf)")
    run_dir = Path(run_dir)
    folder = kind_folder(run_dir, kind)
    payload = dict(state)
    payload["iteration"] = int(iteration)
    payload.setdefault("rng", capture_rng_state())
    path = atomic_torch_save(payload, folder / checkpoint_name(iteration))
    if "learner" in payload:
        from teamhoi.train.policy_export import export_policy

        export_policy(payload, *evaluation_weights(payload), run_dir)
    for p in folder.glob("ckpt_*.tmp"):  # debris of an earlier crash
        p.unlink(missing_ok=True)
    ckpts = list_checkpoints(folder)
    for _, old in ckpts[:-keep]:
        old.unlink(missing_ok=True)
    update_index(run_dir, kind=kind)
    log.info("checkpoint written: %s", path)
    return path


class CheckpointWriter:
    """Writes checkpoints (`save_checkpoint`) on one background thread, so that the loop that
    makes them pays only for the snapshot: the discriminator service's checkpoint carries
    its replay and demo buffers (~2 GB at paper sizes) and, written inline every
    `checkpoint_every_s`, held every update behind torch.save + fsync (issue 36).

    `submit` takes a state that owns its tensors (nothing the caller mutates afterwards:
    `DiscriminatorLearner.state_dict` copies what it does not own) and captures the global
    RNG states at once, as an inline save would. At most one write runs and one waits: a
    state submitted while another waits replaces it (the newest state is what a resume
    wants; `superseded` counts them), so memory holds at most two snapshots whatever the
    disk's pace. A failed write (disk full) is raised by the next `submit` or by `flush`,
    naming its iteration; the checkpoints already on disk stay."""

    def __init__(self, name: str = "checkpoint"):
        self.name = name
        self._cond = threading.Condition()
        self._pending: tuple[Any, ...] | None = None
        self._busy = False
        self._error: BaseException | None = None
        self.written = 0
        self.superseded = 0
        self._thread: threading.Thread | None = None

    def submit(
        self,
        run_dir: str | Path,
        iteration: int,
        state: dict[str, Any],
        keep: int = 3,
        kind: str = "policy",
        segment_files: dict[str, Any] | None = None,
        written: Callable[[], None] | None = None,
    ) -> None:
        """Save `state` as the checkpoint of `iteration` (as `save_checkpoint`) on the writer's
        thread. `segment_files`: the buffer segment files its buffer entries name that are not
        on disk yet (`teamhoi.train.buffer_segments`), written first; the segments no kept
        checkpoint names are deleted after. `written`: called once the checkpoint is on disk."""
        payload = dict(state)
        payload.setdefault("rng", capture_rng_state())
        with self._cond:
            self._raise_error()
            if self._pending is not None:
                self.superseded += 1
            self._pending = (Path(run_dir), int(iteration), payload, keep, kind, segment_files, written)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=f"{self.name}-writer", daemon=True)
                self._thread.start()
            self._cond.notify_all()

    @property
    def idle(self) -> bool:
        """Nothing waiting or being written."""
        with self._cond:
            return self._pending is None and not self._busy

    def flush(self, timeout_s: float | None = None) -> bool:
        """Wait until every submitted state is written (False: `timeout_s` passed first);
        raises a failed write's error."""
        with self._cond:
            done = self._cond.wait_for(lambda: self._pending is None and not self._busy, timeout=timeout_s)
            self._raise_error()
            return bool(done)

    def _raise_error(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def _run(self) -> None:
        while True:
            with self._cond:
                if self._pending is None:
                    # The thread ends when idle and says so under the lock, so a submit made
                    # while it is on its way out starts another (is_alive() would still be
                    # True then, and that job would wait for no one).
                    self._thread = None
                    return
                job, self._pending, self._busy = self._pending, None, True
            error: BaseException | None = None
            run_dir, iteration, payload, keep, kind, files, written = job
            try:
                folder = kind_folder(run_dir, kind)  # the segments live beside their checkpoints
                if files is not None:
                    named = [n for e in buffer_entries(payload).values() for n in e["segments"]]
                    write_segments(folder, files, named)
                save_checkpoint(run_dir, iteration, payload, keep=keep, kind=kind)
                if files is not None:
                    prune_segments(folder, segments_named(folder))
                if written is not None:
                    written()
            except Exception as exc:  # noqa: BLE001 - reported to the caller, never lost
                error = RuntimeError(f"{self.name}: writing the checkpoint of iteration {iteration} failed: {exc!r}")
                error.__cause__ = exc
            with self._cond:
                self._busy = False
                if error is None:
                    self.written += 1
                else:
                    self._error = error
                self._cond.notify_all()


def segments_named(folder: str | Path) -> set[str]:
    """The buffer segment files the checkpoints of `folder` name (teamhoi.train.buffer_segments)."""
    named: set[str] = set()
    for _, path in list_checkpoints(folder):
        with torch.serialization.safe_globals(safe_globals()):
            state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        for entry in buffer_entries(state).values():
            named.update(entry["segments"])
    return named


def save_trainer_checkpoint(run_dir: str | Path, iteration: int, state: dict[str, Any], keep: int = 3) -> Path:
    """A trainer's state (a policy checkpoint's content with its `discriminators`, as
    `TrainerCore.state_dict` builds it) as the two checkpoints of the layout: the
    discriminators' first (when AMP is on), then the policy's, which completes the
    iteration (module docstring). Returns the policy checkpoint."""
    policy = dict(state)
    discriminators = policy.pop("discriminators", None)
    if discriminators is not None:
        disc = checkpoint_state(
            "discriminator", policy["config"], policy["counters"], {"discriminators": discriminators}
        )
        disc["rng"] = policy.get("rng") or capture_rng_state()
        save_checkpoint(run_dir, iteration, disc, keep, kind="discriminator")
    return save_checkpoint(run_dir, iteration, policy, keep, kind="policy")


def safe_globals() -> list[Any]:
    """The non-tensor globals a training checkpoint needs beyond torch's weights-only
    defaults: numpy's array reconstruction and dtypes (numpy RNG states, pending batches)."""

    # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
    from teamhoi.rl.rollout import SampleResult

    dtypes = [
        type(np.dtype(t))
        for t in (
            np.float32,
            np.float64,
            np.int32,
            np.int64,
            np.uint32,
            np.uint64,
            np.bool_,
            np.uint8,
            np.int8,
            np.int16,
            np.float16,
        )
    ]
    # The pipelined trainer's batch collected ahead (`pending_batch`): plain dataclasses of
    # arrays, rebuilt field by field (no code of theirs runs on load). `bytes`: an empty
    # bytes value in it pickles as the call `bytes()` (pickle protocol 2), which runs no code.
    return [_reconstruct, np.ndarray, np.dtype, *dtypes, SampleResult, RolloutChunk, EpisodeMetrics, bytes]


class CheckpointError(UserError):
    """A file given as a checkpoint is not a readable TeamHOI checkpoint (truncated, empty,
    not a torch file, or another program's), or none of a run's checkpoints of a kind is; the
    message names the file (or folder) and the problem, which `load_newest` also reports alone."""

    def __init__(self, path: str | Path, problem: str, what: str = "checkpoint"):
        self.path, self.problem = Path(path), problem
        super().__init__(f"{what} {str(path)!r}: {problem}")


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu", mmap: bool = False) -> dict[str, Any]:
    """A checkpoint loaded with `weights_only=True` (module docstring). `mmap`: the tensors
    are mapped, not read (a cheap check that the file loads, `teamhoi.commands.preflight`).

    A file that does not load raises `CheckpointError` naming it and the problem: empty; not
    a zip archive (torch.save writes one, its index at the end: a truncated file, or another
    program's, e.g. a plain pickle); refused by torch's weights-only unpickler (globals
    outside `safe_globals()`) or its reader; or a torch file that is not a training run's
    state dict (no `iteration`: every `save_checkpoint` writes one)."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(p, "no such file")
    if p.stat().st_size == 0:
        raise CheckpointError(p, "the file is empty (an interrupted copy?)")
    if not zipfile.is_zipfile(p):  # torch.save writes a zip archive whose index is at its end
        with open(p, "rb") as fh:
            head = fh.read(4)
        raise CheckpointError(
            p,
            (
                "truncated (a zip archive without its end: an interrupted copy or write?)"
                if head == b"PK\x03\x04"
                else f"not a torch checkpoint (torch.save writes a zip archive; this file starts with {head!r})"
            ),
        )
    try:
        with torch.serialization.safe_globals(safe_globals()):
            state = torch.load(p, map_location=map_location, weights_only=True, mmap=mmap)
    except (RuntimeError, EOFError, KeyError, ValueError, pickle.UnpicklingError, OSError, zipfile.BadZipFile) as e:
        cause = " ".join(str(e).split())[:200] or type(e).__name__
        raise CheckpointError(
            p,
            "not a readable torch checkpoint (truncated, or not one "
            f"written by teamhoi train): {type(e).__name__}: {cause}",
        ) from e
    if not isinstance(state, dict) or "iteration" not in state:
        what = f"a dict with keys {sorted(map(str, state))[:6]}" if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(
            p, f"holds {what}, not a teamhoi training checkpoint (expected the keys iteration, config, learner, ...)"
        )
    try:  # buffers kept as segment files beside it (teamhoi.train.buffer_segments)
        resolve_segments(state, p.parent)
    except (FileNotFoundError, RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile) as e:
        raise CheckpointError(p, f"its buffer segments do not load: {e}") from e
    return upgrade(state, p)


def load_newest(
    run_dir: str | Path,
    kind: str = "policy",
    map_location: str | torch.device = "cpu",
    announce=print,
    mmap: bool = False,
    with_discriminators: bool = False,
) -> tuple[CheckpointEntry, dict[str, Any]] | None:
    """The newest checkpoint of `kind` in the run folder that loads, with its entry; None
    when the run has none of that kind. A newer file that does not load (`load_checkpoint`'s
    CheckpointError: truncated, empty, not a checkpoint) is skipped with one line naming it,
    its problem and the one taken instead (`announce`); CheckpointError when none of them loads.
    `mmap`: as load_checkpoint. `with_discriminators` (the --resume of a trainer that trains
    discriminators): the policy checkpoint joined with the discriminator checkpoint of the
    same iteration under `discriminators` (an earlier layout's one file holds both); an
    iteration whose discriminator checkpoint is missing or does not load is skipped like a
    policy checkpoint that does not load."""
    entries = run_index(run_dir).of_kind(kind)
    if not entries:
        return None
    discs = {e.iteration: e for e in run_index(run_dir).of_kind("discriminator")} if with_discriminators else {}
    failures = []
    for entry in reversed(entries):
        try:
            state = load_checkpoint(entry.path, map_location, mmap=mmap)
            if with_discriminators and state.get("discriminators") is None:
                state["discriminators"] = _discriminators_of(entry, discs.get(entry.iteration), map_location, mmap)
        except CheckpointError as exc:
            failures.append(f"{exc.path} ({exc.problem})")
            continue
        if failures:
            announce(
                f"checkpoint {failures[0]} does not load; taking the newest that does: {entry.path} "
                f"(iteration {entry.iteration})"
            )
        return entry, state
    raise CheckpointError(
        kind_folder(run_dir, kind),
        f"none of the {len(entries)} checkpoint(s) loads: " + "; ".join(failures),
        what=f"the {kind} checkpoints in",
    )


def _discriminators_of(
    policy: CheckpointEntry, entry: CheckpointEntry | None, map_location, mmap: bool
) -> dict[str, Any]:
    """The discriminators of a trainer's iteration; CheckpointError when its discriminator
    checkpoint is missing, does not load or holds none."""
    if entry is None:
        raise CheckpointError(policy.path, f"no discriminator checkpoint of iteration {policy.iteration} beside it")
    found = load_checkpoint(entry.path, map_location, mmap=mmap).get("discriminators")
    if found is None:
        raise CheckpointError(entry.path, "holds no discriminators")
    return found


WEIGHT_CHOICES = ("trained", "average", "last")


def evaluation_weights(state: dict[str, Any], which: str = "trained") -> tuple[dict[str, Any], str]:
    """(weights, kind) to evaluate from a training checkpoint `state`; kind is 'selected',
    'averaged' or 'last'.

    which='trained' (default): the run's product, i.e. the snapshot `select_best_window` kept
    (`selection.best_state`, teamhoi.train.selection) when the run selected one, else the
    Polyak average of the iterates (`learner.average`, shaping.policy_average_decay > 0) when it
    kept one, else the last weights (`learner.model`). 'average': the average (else the last
    weights); 'last': the last iterate's weights."""
    if which not in WEIGHT_CHOICES:
        raise ValueError(f"weights must be one of {list(WEIGHT_CHOICES)}, got {which!r}")
    learner_state = state["learner"]
    selection = state.get("selection") or {}
    if which == "trained" and selection.get("best_state") is not None:
        return selection["best_state"], "selected"
    average = learner_state.get("average")
    if which != "last" and average is not None:
        return average, "averaged"
    return learner_state["model"], "last"
