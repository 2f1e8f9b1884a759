"""Where a training run writes, decided before anything is written or started.

`choose_output` is called by `teamhoi train`'s checks (teamhoi.commands.preflight) in every
mode (and once for a curriculum's root) before the config is written, Ray or a service is
started; it only decides (`remove_replaced_run` deletes what --force replaces, afterwards):

- a folder that holds a run (`run_contents`: its config, index, checkpoints, metrics, service
  files) is never overwritten: with `--resume` it is continued; with `--force` its run is
  deleted first (said in one line); an `--output` given on the command line is otherwise
  refused (RunFolderError, a UserError: one line, exit 2);
- without `--output` the preset's folder (e.g. `runs/smoke`) is used while it holds no run,
  else the first free numbered one (`runs/smoke-2`, `runs/smoke-3`, ...); `--resume` without
  `--output` continues the newest of them;
- `<parent>/latest` is then pointed at the chosen folder (a relative symlink, replaced
  atomically), so `runs/latest` is the newest run (not made in the working directory itself).
"""

from __future__ import annotations

import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

from teamhoi.train.checkpoint_index import INDEX_NAME, KINDS, RunFolderError, run_index

LATEST = "latest"
# What makes a folder hold a run (beyond checkpoints): the files every mode writes first.
RUN_FILES = ("config.yaml", INDEX_NAME, "metrics.jsonl", "services.json", "init_from.json")


def run_contents(folder: str | Path) -> list[str]:
    """The names of the run files and checkpoints in `folder` (empty: it holds no run)."""
    d = Path(folder)
    if not d.is_dir():
        return []
    found = [name for name in RUN_FILES if (d / name).is_file()]
    index, seen = run_index(d), set()
    for kind in KINDS:
        entries = index.of_kind(kind)
        if entries and entries[-1].path not in seen:  # an earlier trainer's file is listed under both kinds
            seen.add(entries[-1].path)
            found.append(
                os.path.relpath(entries[-1].path, d) + (f" (+{len(entries) - 1} older)" if len(entries) > 1 else "")
            )
    return found


def holds_checkpoints(folder: str | Path) -> bool:
    return bool(run_index(folder).kinds)


@dataclass(frozen=True)
class OutputChoice:
    path: Path
    note: str | None  # one line to print (a numbered folder chosen, a run replaced), or None
    replace: bool = False  # --force: the run in `path` is to be deleted (`remove_replaced_run`)


def numbered(base: Path, k: int) -> Path:
    return base if k == 1 else base.with_name(f"{base.name}-{k}")


def _numbered_runs(base: Path) -> list[Path]:
    """base, base-2, base-3, ... as far as they exist."""
    out, k = [], 1
    pattern = re.compile(rf"^{re.escape(base.name)}-(\d+)$")
    ks = [
        int(m.group(1)) for p in (base.parent.iterdir() if base.parent.is_dir() else []) if (m := pattern.match(p.name))
    ]
    for k in [1] + sorted(ks):
        if numbered(base, k).is_dir():
            out.append(numbered(base, k))
    return out


def choose_output(
    output: str | Path, *, explicit: bool, resume: bool, force: bool, holds=run_contents, flag: str = "--output"
) -> OutputChoice:
    """The run folder to write (module docstring); RunFolderError instead of overwriting.
    `holds(folder)`: what of a run the folder holds (a curriculum passes its stages')."""
    base = Path(output)
    if resume and force:
        raise RunFolderError("--resume and --force: choose one (--resume continues the run, --force replaces it)")
    if resume:
        candidates = [base] if explicit else [p for p in _numbered_runs(base) if holds(p)]
        target = candidates[-1] if candidates else base
        if not target.is_dir():
            raise RunFolderError(
                f"--resume: the run folder {str(target)!r} ({flag}) does not exist; expected the "
                "folder of the run to continue"
            )
        if not holds(target):
            raise RunFolderError(
                f"--resume: {target} holds no run to continue (no checkpoint, no {INDEX_NAME}); "
                f"start a new run without --resume"
            )
        note = None if explicit or target == base else f"resume: continuing the newest run of {base}: {target}"
        return OutputChoice(target, note)
    found = holds(base)
    if not found:
        return OutputChoice(base, None)
    if force:
        _check_removable(base)
        return OutputChoice(base, f"--force: removed the earlier run in {base} ({', '.join(found)})", replace=True)
    if explicit:
        raise RunFolderError(
            f"{flag} {base} already holds a run ({', '.join(found)}): pass --resume to continue it, "
            f"--force to replace it, or choose another {flag}"
        )
    k = 2
    while numbered(base, k).exists():
        k += 1
    chosen = numbered(base, k)
    return OutputChoice(chosen, f"output: {base} holds an earlier run; this run writes to {chosen}")


def remove_replaced_run(choice: OutputChoice) -> None:
    """Delete the run that --force replaces. Separate from `choose_output`, which only decides,
    so that `teamhoi train` deletes nothing until every input has been checked
    (teamhoi.commands.preflight)."""
    if choice.replace and choice.path.exists():
        _check_removable(choice.path)
        shutil.rmtree(choice.path)


def _check_removable(folder: Path) -> None:
    """--force deletes a run folder: never the working directory, a folder above it or $HOME."""
    here, home, target = Path.cwd().resolve(), Path.home().resolve(), folder.resolve()
    if target == home or target == Path(target.anchor) or target == here or target in here.parents:
        raise RunFolderError(
            f"--force: {folder} is the working directory, a folder above it or $HOME; "
            "it is not deleted: choose a run folder below it"
        )


def point_latest(run_dir: str | Path) -> Path | None:
    """Make `<parent>/latest` a relative symlink to `run_dir` (atomically replaced). Not in
    the working directory itself, and never over a real file or folder named `latest`."""
    run_dir = Path(run_dir)
    parent = run_dir.parent
    if parent.resolve() == Path.cwd().resolve() or run_dir.name == LATEST:
        return None
    link = parent / LATEST
    if link.exists() and not link.is_symlink():
        return None
    parent.mkdir(parents=True, exist_ok=True)
    tmp = parent / f".{LATEST}.{os.getpid()}.tmp"
    tmp.unlink(missing_ok=True)
    os.symlink(run_dir.name, tmp)
    os.replace(tmp, link)
    return link


def resume_source(run_dir: str | Path, service: bool) -> None:
    """--resume in a mode that can continue the folder's run: a trainer's checkpoints hold
    the sampler a service run's lack, and the services continue their own runs (the run's
    mode in its index, or the folder an earlier layout wrote; teamhoi.train.checkpoint_index)."""
    by_trainer = run_index(run_dir).written_by_trainer()
    if by_trainer is None:
        return
    if service and by_trainer:
        raise RunFolderError(
            f"--resume: {run_dir} is a --single-process / --pipelined run; resume it with --single-process or --pipelined"
        )
    if not service and not by_trainer:
        raise RunFolderError(f"--resume: {run_dir} is a service run; resume it with --local or --cluster")
