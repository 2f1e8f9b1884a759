"""`teamhoi train --init-from RUN_OR_CHECKPOINT`: start a new run from another run's learners.

Spec 9: each curriculum stage STARTS FROM THE PREVIOUS STAGE'S CHECKPOINT (weights,
optimiser, normalisers and discriminators; the environments start fresh). `--resume` is not
that: it continues the same run, environments, counters and RNG streams included.

Taken from the source: the actor-critic (actor, critic, observation and value normalisers),
its Adam state, both discriminators with their input normalisers and Adam
states. The agent replay and the demo buffers start empty / freshly drawn, as each of the
reference's stages does (a new process); `train.init_from_buffers: true` takes the replay
too, and the demo buffers when the source drew them from the same reference sets (a stage
with another motion set, spec 9, keeps its own fresh draws). Not taken: the iteration /
sample counters and versions (all start at 0), the environments, the shuffling generators,
the Polyak average and the selected snapshot, and the action log-std: spec 7's std is fixed,
not learned, so each stage explores with its own `network.log_std` (the humanoid stages all
use -2.9, so for them nothing changes; the mover stages narrow it as the task asks for more
precision, teamhoi.config MOVER_STAGE_LOG_STD), as the learning rate is the stage's own.

The stage's padding maximum, team sizes, tables and episode length may differ from the
source's: none of them changes a tensor (no positional embedding, spec 7). A network of
other widths fails with one line naming the first tensor whose shape differs.

Sources: a run folder of any mode (its `policy/` and `discriminator/` checkpoints, or an
earlier layout's, teamhoi.train.checkpoint_index) or one checkpoint file. Loaded with `weights_only=True`
(`teamhoi.train.checkpoint.load_checkpoint`); the source's pickled environments are never
unpickled.
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from teamhoi.config import MOVED_KEYS, ConfigError
from teamhoi.train import checkpoint as ckpt
from teamhoi.train.checkpoint_index import run_folder_of

log = logging.getLogger(__name__)

RECORD_NAME = "init_from.json"


class InitFromError(ConfigError):
    """The source cannot initialise this run (message: one line naming what differs)."""


@dataclass
class InitSource:
    """The learner states of a source run."""

    description: str  # where they came from (paths)
    learner: dict[str, Any]  # PPOLearner.state_dict()
    discriminators: dict[str, Any] | None  # DiscriminatorLearner.state_dict() or None (no AMP)
    iteration: int
    config: dict[str, Any] = field(default_factory=dict)  # the source's TrainConfig as a dict


def load_init_source(path: str | Path, mmap: bool = False, announce=print) -> InitSource:
    """The learners of a run folder, any mode's (its checkpoint index,
    teamhoi.train.checkpoint_index: the newest policy checkpoint that loads and the newest
    discriminator checkpoint, a newer one that does not load named through `announce`), or
    of a checkpoint file (with the discriminator checkpoint of its iteration in its run
    folder, when there is one). `mmap`: tensors mapped, not read (the early check of
    `teamhoi.commands.preflight`)."""
    p = Path(path)
    if not p.exists():
        raise InitFromError(
            f"--init-from {str(p)!r}: no such file or folder; expected a run folder or a ckpt_*.pt file"
        )
    if p.is_dir():
        found = ckpt.load_newest(p, "policy", mmap=mmap, announce=announce)
        if found is None:
            raise InitFromError(
                f"--init-from {p}: no training checkpoint there; expected a run folder (policy/ckpt_*.pt "
                "listed in checkpoints.json, or an earlier layout's ckpt_*.pt, learner/ckpt_*.pt) or a "
                "ckpt_*.pt file"
            )
        f, state = found[0].path, found[1]
    else:
        f, state = p, ckpt.load_checkpoint(p, mmap=mmap)
    if "learner" not in state:
        raise InitFromError(f"--init-from {f}: not a TeamHOI training checkpoint (keys {sorted(state)})")
    desc, discriminators = str(f), state.get("discriminators")  # an earlier layout's one file holds both
    if discriminators is None:
        disc = _discriminator_checkpoint(p, int(state.get("iteration", -1)), mmap, announce)
        if disc is not None and disc[0] != f:
            discriminators, desc = disc[1].get("discriminators"), f"{desc} + {disc[0]}"
    return InitSource(
        desc,
        state["learner"],
        discriminators,
        int(state.get("iteration", -1)),
        dict(state.get("config") or {}),
    )


def _discriminator_checkpoint(source: Path, iteration: int, mmap: bool, announce) -> tuple[Path, dict] | None:
    """(path, state) of the discriminators beside a policy checkpoint: a run folder's newest
    that loads, a checkpoint file's run folder's of the same iteration; None without one."""
    if source.is_dir():
        found = ckpt.load_newest(source, "discriminator", mmap=mmap, announce=announce)
        return None if found is None else (found[0].path, found[1])
    index = ckpt.run_index(run_folder_of(source))
    entry = next((e for e in index.of_kind("discriminator") if e.iteration == iteration), None)
    return None if entry is None else (entry.path, ckpt.load_checkpoint(entry.path, mmap=mmap))


def check_same_tensors(current: dict[str, Any], source: dict[str, Any], what: str) -> None:
    """Same keys and shapes, or one line naming the first tensor that differs."""
    for key, t in current.items():
        if key not in source:
            raise InitFromError(f"--init-from: {what} tensor {key!r} (shape {tuple(t.shape)}) is missing in the source")
        if tuple(source[key].shape) != tuple(t.shape):
            raise InitFromError(
                f"--init-from: {what} tensor {key!r} has shape {tuple(source[key].shape)} in the "
                f"source but {tuple(t.shape)} in this run's network"
            )
    extra = sorted(set(source) - set(current))
    if extra:
        raise InitFromError(f"--init-from: the source's {what} has tensor {extra[0]!r} that this run's network lacks")


def init_learners(ppo, disc, source: InitSource, cfg) -> dict[str, Any]:
    """Load the source's learner state into fresh learners (module docstring); returns the
    record of what was taken (also what `record_init` writes)."""
    check_same_tensors(ppo.model.state_dict(), source.learner["model"], "actor-critic")
    ppo.model.load_state_dict(source.learner["model"])
    ppo.optimizer.load_state_dict(source.learner["optimizer"])
    for group in ppo.optimizer.param_groups:  # this run's rate (its schedule sets it every update too)
        group["lr"] = float(cfg.ppo.learning_rate)
    source_log_std = ppo.model.log_std
    ppo.model.set_log_std(float(cfg.network.log_std))  # spec 7: fixed, the stage's own (module docstring)
    taken = ["actor", "critic", "observation normaliser", "value normaliser", "PPO Adam state"]
    skipped = [
        f"action log-std (this run's network.log_std {cfg.network.log_std:g}; the source's {source_log_std:g})",
        "counters (iteration, samples, policy_version start at 0)",
        "environments (fresh)",
        "shuffling generators",
        "Polyak average",
        "selected snapshot",
    ]
    if disc is not None:
        if source.discriminators is None:
            raise InitFromError(
                "--init-from: this run trains AMP discriminators but the source has none (mover "
                "body or AMP off); allowed: a source run of a humanoid preset"
            )
        d = source.discriminators
        check_same_tensors(disc.model.state_dict(), d["model"], "discriminator")
        disc.model.load_state_dict(d["model"])
        disc.opt_full.load_state_dict(d["opt_full"])
        disc.opt_masked.load_state_dict(d["opt_masked"])
        for opt in (disc.opt_full, disc.opt_masked):
            for group in opt.param_groups:
                group["lr"] = float(cfg.amp.learning_rate)
        taken += ["D_full", "D_masked", "discriminator input normalisers", "discriminator Adam states"]
        if not cfg.init_from_buffers:
            # The reference starts every stage with an empty agent replay and freshly drawn
            # demo buffers (a new process: its _build_amp_buffers / _init_amp_demo_buf).
            skipped.append(
                "agent replay and demo buffers (train.init_from_buffers false: the new run starts "
                "with an empty replay and fresh demo draws, as the reference's stages do)"
            )
        else:
            if d.get("replay") is not None:
                disc.replay.adopt(d["replay"])
                taken.append(f"replay buffer ({len(disc.replay)} windows)")
            else:
                skipped.append("replay buffer (the source has none of this layout)")
            src_amp = source.config.get("amp", {})
            same_demos = (
                src_amp.get("far_motions") == cfg.amp.far_motions
                and src_amp.get("near_motions") == cfg.amp.near_motions
            )
            if same_demos and d.get("demo_buf_full") is not None:
                for name in ("demo_buf_full", "demo_buf_masked"):
                    getattr(disc, name).adopt(d[name])
                taken.append("demo buffers")
            else:
                skipped.append(
                    f"demo buffers (the source drew them from {src_amp.get('far_motions')} / "
                    f"{src_amp.get('near_motions')}, this stage uses {cfg.amp.far_motions} / "
                    f"{cfg.amp.near_motions}: fresh draws)"
                )
    elif source.discriminators is not None:
        skipped.append("discriminators (this run trains none)")
    return {
        "source": source.description,
        "source_iteration": source.iteration,
        "source_preset": source.config.get("preset"),
        "taken": taken,
        "not_taken": skipped,
        # What this run starts from, to compare with the source's final weights.
        "start_weights_sha256": state_digest(ppo.model.state_dict()),
        "start_discriminators_sha256": state_digest(disc.model.state_dict()) if disc is not None else None,
    }


def config_changes(source_config: dict[str, Any], cfg) -> list[str]:
    """`section.field: source -> this run` for every field the two configs set differently
    (what starting this run from the source changes; `teamhoi config show --init-from`). A
    source saved before a key moved (MOVED_KEYS) is compared at the key's new place."""
    source_config = _at_new_places(source_config)
    mine = cfg.to_dict()
    out = []
    for section, values in mine.items():
        theirs = source_config.get(section)
        if isinstance(values, dict):
            for k, v in values.items():
                old = (theirs or {}).get(k) if isinstance(theirs, dict) else None
                if old != v:
                    out.append(f"{section}.{k}: {old!r} -> {v!r}")
        elif theirs != values:
            out.append(f"{section}: {theirs!r} -> {values!r}")
    return out


def _at_new_places(config: dict[str, Any]) -> dict[str, Any]:
    """A copy of a saved config dict with each moved key (MOVED_KEYS) at its new place; the
    `train` section is the dict's top level."""
    out = copy.deepcopy(config)
    for old, new in MOVED_KEYS.items():
        (old_sec, old_key), (new_sec, new_key) = old.split("."), new.split(".")
        holder = out if old_sec == "train" else out.get(old_sec)
        if isinstance(holder, dict) and old_key in holder:
            target = out if new_sec == "train" else out.setdefault(new_sec, {})
            target.setdefault(new_key, holder.pop(old_key))
    return out


def state_digest(state: dict[str, Any]) -> str:
    """SHA-256 over a state dict's keys, dtypes, shapes and bytes (sorted by key)."""

    h = hashlib.sha256()
    for key in sorted(state):
        t = state[key].detach().cpu().contiguous()
        h.update(f"{key}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return h.hexdigest()


def source_folder(path: str | Path) -> Path:
    """The run folder an --init-from argument names (itself, or a checkpoint file's run)."""
    p = Path(path).resolve()
    return run_folder_of(p) if p.is_file() else p


def describe(record: dict[str, Any]) -> str:
    return (
        f"init-from: {record['source']} (iteration {record['source_iteration']}, preset "
        f"{record['source_preset']}): took {', '.join(record['taken'])}; not taken: "
        f"{', '.join(record['not_taken'])}"
    )


def record_init(run_dir: str | Path, record: dict[str, Any]) -> Path:
    """Write the record into the run folder (`init_from.json`) and print it."""
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    path = d / RECORD_NAME
    path.write_text(json.dumps(record, indent=2) + "\n")
    print(describe(record), flush=True)
    return path
