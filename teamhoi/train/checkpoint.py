"""Atomic training checkpoints that make a resumed run bit-exact (issue #4 part 5).

A checkpoint is one `torch.save` file `ckpt_<iteration:08d>.pt` in the folder of its kind
(`teamhoi.train.checkpoint_index`: the run folder for "trainer", `learner/`,
`discriminator/`), one schema for every kind (`SCHEMA_VERSION` 2):

    schema: "teamhoi-checkpoint"  schema_version: 2   kind: trainer | learner | discriminator
    iteration: int                config: the TrainConfig as a dict
    counters: {"updates": int, "samples": int, ...}    (a service adds its own counters;
                                                        the discriminator its policy "round")
    rng: python, numpy and torch global RNG states
    and the parts of the learner component the writer hosts (teamhoi.train.core), under the
    same names in every kind:
    learner: PPOLearner.state_dict()   + the callbacks' entries (selection, ...)   trainer, learner
    discriminators: DiscriminatorLearner.state_dict() (None without AMP)            trainer, discriminator
    sampler: the sampler's state (environments mid-episode, their RNGs, the pending
             observations, the action-noise generator)                           trainer

Everything a run's future depends on is in a trainer checkpoint, so N iterations straight
== N/2 + resume + N/2, tensor for tensor. Checkpoints of schema 1 (written before
`schema_version` existed: the trainer's `samples` at the top, the discriminator's `round`
beside its counters, no `kind`) load through `upgrade` into schema 2
(tests/unit/test_checkpoint_schema.py keeps files of each kind written by the schema-1
writers); a schema newer than this teamhoi reads is refused in one line.

Atomicity: write to a temporary file in the SAME folder (so the rename cannot cross file
systems), flush + fsync it, `os.replace` it onto the final name, then fsync the folder so
the rename itself is durable. A crash leaves either the old set of checkpoints or the new
one, never a truncated file under a checkpoint name. Stale `*.tmp` files from a crash are
ignored by `latest_checkpoint` and removed by the next save.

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
(truncated, empty, not a checkpoint): what `--resume` and a restarted service use.

With every checkpoint the deployable policy is written too (`teamhoi.train.policy_export`):
`policy.safetensors` (actor + observation normaliser + log-std) and `policy.json`.
"""

from __future__ import annotations

import logging
import pickle
import random
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy._core.multiarray import _reconstruct

from teamhoi.errors import UserError
from teamhoi.rl.batch import RolloutChunk
from teamhoi.task.metrics import EpisodeMetrics
from teamhoi.train.atomic import atomic_write

# checkpoint_name and list_checkpoints are re-exported: the folder scan lives with the index.
from teamhoi.train.checkpoint_index import (  # noqa: F401
    KINDS,
    CheckpointEntry,
    RunFolderError,
    checkpoint_name,
    kind_folder,
    list_checkpoints,
    run_index,
    update_index,
)
from teamhoi.train.policy_export import export_policy

log = logging.getLogger(__name__)

SCHEMA = "teamhoi-checkpoint"
SCHEMA_VERSION = 2


def checkpoint_state(
    kind: str, config: dict[str, Any], counters: dict[str, Any], parts: dict[str, Any]
) -> dict[str, Any]:
    """The content of a checkpoint of `kind` in the one schema (module docstring):
    `parts` are the learner component's entries the writer hosts (`learner` and the
    callbacks', `discriminators`, `sampler`); `iteration` and `rng` are added on save."""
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
    kind = _kind_of_v1(out)
    counters = dict(out.pop("counters", None) or {})
    counters.setdefault("updates", int(out["iteration"]))
    if "samples" in out:  # the trainers kept theirs at the top
        counters["samples"] = int(out.pop("samples"))
    if "round" in out:  # the discriminator service kept its policy round beside its counters
        counters["round"] = int(out.pop("round"))
    out.update(schema=SCHEMA, schema_version=SCHEMA_VERSION, kind=kind, counters=counters)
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


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    ckpts = list_checkpoints(run_dir)
    return ckpts[-1][1] if ckpts else None


def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    """torch.save `obj` to `path` atomically (teamhoi.train.atomic)."""
    return atomic_write(path, lambda fh: torch.save(obj, fh))


def save_checkpoint(
    run_dir: str | Path, iteration: int, state: dict[str, Any], keep: int = 3, kind: str = "trainer"
) -> Path:
    """Write `state` (+ iteration, + global RNG states) as the checkpoint of `iteration`.

    Keeps the newest `keep` checkpoints and deletes older ones (after the new one is durable),
    then rewrites the run's index (teamhoi.train.checkpoint_index). `run_dir` is the folder of
    the checkpoints: the run folder for kind "trainer", `<run>/learner` or
    `<run>/discriminator` for the services' kinds (the index lives in the run folder above).
    """
    if keep < 1:
        raise ValueError(f"keep: {keep} is out of range; allowed range [1, inf)")
    run_dir = Path(run_dir)
    payload = dict(state)
    payload["iteration"] = int(iteration)
    payload.setdefault("rng", capture_rng_state())
    path = atomic_torch_save(payload, run_dir / checkpoint_name(iteration))
    run_root = run_dir if kind == "trainer" else run_dir.parent
    if "learner" in payload:  # the deployable policy, in the run folder whichever kind holds the policy
        export_policy(payload, *evaluation_weights(payload), run_root)
    for p in run_dir.glob("ckpt_*.tmp"):  # debris of an earlier crash
        p.unlink(missing_ok=True)
    ckpts = list_checkpoints(run_dir)
    for _, old in ckpts[:-keep]:
        old.unlink(missing_ok=True)
    update_index(run_root, kind=kind)
    log.info("checkpoint written: %s", path)
    return path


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
    return upgrade(state, p)


def load_latest(run_dir: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any] | None:
    """The newest checkpoint of the folder, or None when there is none."""
    p = latest_checkpoint(run_dir)
    if p is None:
        return None
    log.info("loading checkpoint %s", p)
    return load_checkpoint(p, map_location)


def load_newest(
    run_dir: str | Path,
    kind: str = "trainer",
    map_location: str | torch.device = "cpu",
    announce=print,
    mmap: bool = False,
) -> tuple[CheckpointEntry, dict[str, Any]] | None:
    """The newest checkpoint of `kind` in the run folder that loads, with its entry; None
    when the run has none of that kind. A newer file that does not load (`load_checkpoint`'s
    CheckpointError: truncated, empty, not a checkpoint) is skipped with one line naming it,
    its problem and the one taken instead (`announce`); CheckpointError when none of them loads.
    `mmap`: as load_checkpoint."""
    entries = run_index(run_dir).of_kind(kind)
    if not entries:
        return None
    failures = []
    for entry in reversed(entries):
        try:
            state = load_checkpoint(entry.path, map_location, mmap=mmap)
        except CheckpointError as exc:
            failures.append(f"{entry.path} ({exc.problem})")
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


WEIGHT_CHOICES = ("trained", "average", "last")


def evaluation_weights(state: dict[str, Any], which: str = "trained") -> tuple[dict[str, Any], str]:
    """(weights, kind) to evaluate from a training checkpoint `state`; kind is 'selected',
    'averaged' or 'last'.

    which='trained' (default): the run's product, i.e. the snapshot `select_best_window` kept
    (`selection.best_state`, teamhoi.train.selection) when the run selected one, else the
    Polyak average of the iterates (`learner.average`, ppo.policy_average_decay > 0) when it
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
