"""Checks of what a user gave `teamhoi train`, run before anything is written or started.

Issue 37: every mistake a user can make with the run's inputs is reported in one line naming
the input and what is expected (a `teamhoi.errors.UserError`; `teamhoi.cli.main` exits 2),
before Ray, Redis or a service starts and before the run folder is touched. The config's own
values (presets, `--config` YAML, `--set` keys, table files) are checked when it is built
(`teamhoi.config.load_config`); what is checked here needs more than the config: files it
names (checkpoints, motion clips), the run folder (`check_run_folder`: never overwritten,
teamhoi.train.run_folder), the machine (CUDA) and the launcher's flags.

Each check does the least that proves the input usable: a checkpoint is loaded with its
tensors memory-mapped (`torch.load(mmap=True)`: not read), a motion set's clips are loaded
(small files; what the trainer does first).
"""

from __future__ import annotations

import argparse
import zipfile
from pathlib import Path

from teamhoi.errors import UserError
from teamhoi.motion.clip import MotionError
from teamhoi.motion.dataset import read_dataset_yaml
from teamhoi.motion.formats import load_clip
from teamhoi.train.checkpoint_index import KINDS, run_index
from teamhoi.train.run_folder import OutputChoice, choose_output, resume_source, run_contents


def check_run_folder(output: str, *, explicit: bool, resume: bool, force: bool, holds=None) -> OutputChoice:
    """The run folder this command writes (`teamhoi.train.run_folder.choose_output`: a folder
    that holds a run is refused unless --resume or --force, a numbered one when --output was
    not given). Decides only: what --force replaces is deleted by the caller after every
    check (`remove_replaced_run`)."""
    check_output(output)
    return choose_output(output, explicit=explicit, resume=resume, force=force, holds=holds or run_contents)


def check_train(args: argparse.Namespace, cfg, resume: bool | None = None, check_source: bool = True) -> None:
    """All checks of one run of `cfg` (its output_dir already chosen, `check_run_folder`) in
    the mode `args` chose. For a curriculum stage: `resume` overrides args.resume, and
    `check_source` False skips train.init_from (the previous stage's run, which this command
    writes first)."""
    resume = bool(getattr(args, "resume", False)) if resume is None else resume
    service = not (getattr(args, "single_process", False) or getattr(args, "pipelined", False))
    check_output(cfg.output_dir)
    check_device(cfg.device)
    if resume:
        check_resume_folder(cfg.output_dir, service)
    if not resume and cfg.init_from and check_source:
        check_init_from(cfg.init_from, cfg if service else None)
    if service:
        check_team_size_draw(cfg)
        check_service_settings(args, cfg)
        check_actor_team_sizes(args, cfg)
    check_motions(cfg)


def check_team_size_draw(cfg) -> None:
    """envs.team_size_draw='per_reset' resizes the env groups between iterations
    (teamhoi.rl.team_size_draw); the services size their limits, registrations and buffers
    from the config's fixed groups, so it runs in the local modes only."""
    if cfg.envs.team_size_draw != "fixed":
        raise UserError(
            f"envs.team_size_draw={cfg.envs.team_size_draw!r} runs with --single-process or --pipelined "
            "(the services' env groups have fixed sizes); allowed in the service modes: 'fixed'"
        )


def check_output(output_dir: str) -> None:
    """The run folder is a folder (or not there yet)."""
    out = Path(output_dir)
    if out.exists() and not out.is_dir():
        raise UserError(f"--output {output_dir!r}: is a file; expected a run folder (new, or the run to --resume)")


def check_service_settings(args: argparse.Namespace, cfg) -> None:
    """The service modes' settings (addresses, Redis, the shared secret for --cluster; from
    the flags and TEAMHOI_* environment, `services.wire.settings`) are complete and valid,
    and --local without --redis-url finds the redis-server it starts."""
    # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
    from services.run.launcher import settings_for
    from services.weights.redis_server import find_redis_server

    try:
        settings = settings_for(cfg, args, bool(getattr(args, "cluster", False)))
        if settings.redis_url is None and not settings.external_services:  # --local starts its own
            find_redis_server()
    except (ValueError, FileNotFoundError) as e:  # the messages name the flag or the TEAMHOI_* setting
        raise UserError(str(e)) from e


def check_device(device: str) -> None:
    """`cuda` needs a GPU torch can see ('auto' falls back to the CPU, said in the log)."""
    if device != "cuda":
        return
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    import torch

    if not torch.cuda.is_available():
        raise UserError(
            "--device cuda: torch sees no CUDA GPU on this machine (torch.cuda.is_available() is "
            f"False, torch {torch.__version__}); allowed here: cpu, or auto (cuda when there is one)"
        )


def check_resume_folder(output_dir: str, service: bool) -> None:
    """`--resume` needs the folder of a run of this mode (`resume_source`) whose checkpoint
    index (teamhoi.train.checkpoint_index) lists a policy checkpoint that loads, and a
    discriminator checkpoint that loads when it lists any. Which one it continues from is the
    trainer's choice (`load_newest` skips a newer one that does not load, saying so); this
    only refuses a folder where none would do."""
    run = Path(output_dir)  # there: check_run_folder (choose_output) refused a missing one
    resume_source(run, service)
    index = run_index(run)
    if not index.of_kind("policy"):
        raise UserError(
            f"--resume: {output_dir!r} holds no checkpoint (policy/ckpt_*.pt, or an earlier layout's "
            "ckpt_*.pt, learner/ckpt_*.pt); expected the folder of a run that saved one"
        )
    for kind in KINDS:
        entries = index.of_kind(kind)
        if entries:
            _check_some_checkpoint_loads(entries[-1].path.parent, [e.path for e in entries])


def _check_some_checkpoint_loads(folder: Path, paths: list[Path]) -> None:
    """One of the checkpoints (oldest first) loads (tensors mapped), else the newest one's problem."""
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    from teamhoi.train.checkpoint import CheckpointError, load_checkpoint  # torch: only when a run is checked

    problems = []
    for path in reversed(paths):
        try:
            load_checkpoint(path, mmap=True)
            return
        except CheckpointError as e:
            problems.append(e)
    if problems:
        raise UserError(
            f"--resume: none of the {len(paths)} checkpoint(s) in {str(folder)!r} loads; the newest: {problems[0]}"
        )


def check_init_from(source: str, cfg=None) -> None:
    """The source loads: it exists, holds a checkpoint, and that checkpoint is a training
    run's (`teamhoi.train.init_from.load_init_source`, tensors memory-mapped).

    With `cfg` (the service modes, whose learner service loads the source in its own process,
    after Ray and Redis started) its actor-critic must also fit this run's network, tensor for
    tensor (`check_same_tensors`, on a network built from the config); the single-process hosts
    check that themselves when they load it, before they write anything."""
    # deferred: mujoco, torch: heavy, loaded only where this runs (the module imports without it)
    from teamhoi.train.init_from import check_same_tensors, load_init_source

    # The fallback past a damaged newest checkpoint is said once, by the run's own load.
    src = load_init_source(source, mmap=True, announce=lambda line: None)
    if cfg is None:
        return
    from teamhoi.rl.rollout import build_actor_critic
    from teamhoi.train.core import RunShape

    shape = RunShape.probe(cfg)
    check_same_tensors(
        build_actor_critic(cfg, shape.proprio_dim, shape.action_dim).state_dict(), src.learner["model"], "actor-critic"
    )


def check_actor_team_sizes(args: argparse.Namespace, cfg) -> None:
    """The service modes' --actor-team-sizes parse and cover envs.team_sizes."""
    # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
    from services.run.launcher import parse_actor_team_sizes

    parse_actor_team_sizes(getattr(args, "actor_team_sizes", None), cfg, getattr(args, "num_actors", None))


def check_motions(cfg) -> None:
    """With AMP on, both reference motion sets read and every clip they name loads (the
    discriminator service would otherwise crash-loop on it after the start-up)."""
    if not cfg.amp.enabled:
        return

    for key in ("far_motions", "near_motions"):
        path = cfg.motion_path(getattr(cfg.amp, key))
        try:
            entries = read_dataset_yaml(path)
        except MotionError as e:
            raise UserError(f"amp.{key}: {e}") from e
        for i, entry in enumerate(entries):
            if not entry.file.is_file():
                raise UserError(
                    f"amp.{key}: {str(path)!r} motions[{i}].file names {str(entry.file)!r}, which does "
                    "not exist; expected a motion clip (.npz, .npy, .bvh) beside the YAML or by "
                    "absolute path"
                )
            try:
                load_clip(entry.file)
            except (MotionError, OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
                raise UserError(
                    f"amp.{key}: {str(path)!r} motions[{i}].file {str(entry.file)!r} does not load as "
                    f"a motion clip: {' '.join(str(e).split())[:200]}"
                ) from e
