"""The local training loop: `teamhoi train --single-process | --pipelined`.

Builds the host (`SingleProcessTrainer` or `PipelinedTrainer`, both driving the same
`teamhoi.train.core.TrainerCore`), resumes it (`--resume`) or initialises it from another
run (`init_from`), and runs iterations until `train.iterations`, logging each and
checkpointing every `checkpoint_interval` and at the end.

Run folder (`train.output_dir`, the layout of every mode: teamhoi.train.checkpoint_index):
`config.yaml`, `policy/ckpt_<it>.pt` and `discriminator/ckpt_<it>.pt` (`teamhoi.train.checkpoint`)
listed in `checkpoints.json`, `metrics.jsonl` /
`metrics.csv`, `learning_curves.png` (`teamhoi.train.logging`). The last printed line is
`done: iterations=N samples=S policy_version=V discriminator_version=W`; after Ctrl-C or
SIGTERM (teamhoi.train.interrupt) it is the command that resumes the run, exit 130 / 143.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import time
from pathlib import Path
from typing import Any

import yaml

from teamhoi.config import TrainConfig
from teamhoi.train import checkpoint as ckpt
from teamhoi.train.checkpoint_index import INDEX_NAME, update_index
from teamhoi.train.init_from import init_learners, load_init_source, record_init
from teamhoi.train.interrupt import StopRequest, exit_code
from teamhoi.train.logging import TrainLogger
from teamhoi.train.pipelined import PipelinedTrainer
from teamhoi.train.single_process import SingleProcessTrainer
from teamhoi.train.tracking import open_tracker


def check_finite(metrics: dict[str, Any]) -> None:
    """Stop the run when a loss turns NaN / inf instead of training on garbage."""
    bad = [k for k, v in metrics.items() if k.startswith("loss/") and isinstance(v, float) and not math.isfinite(v)]
    if bad:
        raise FloatingPointError(f"non-finite losses at iteration {metrics.get('iteration')}: {bad}")


def write_config(cfg: TrainConfig, run_dir: Path) -> None:

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "config.yaml", "w") as fh:
        yaml.safe_dump(cfg.to_dict(), fh, sort_keys=False)


def build_trainer(cfg: TrainConfig, pipelined: bool):
    """The local host of `cfg`'s run: the sampler in this process or in a child process."""
    if pipelined:
        return PipelinedTrainer(cfg)

    return SingleProcessTrainer(cfg)


def train_local(cfg: TrainConfig, args: argparse.Namespace | None = None, pipelined: bool = False) -> int:
    """Run (or resume, with `args.resume`) a training run; returns the exit code (0, or
    130 / 143 after SIGINT / SIGTERM: teamhoi.train.interrupt).
    `pipelined`: the sampler runs in a second process (`teamhoi.train.pipelined`)."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    run_dir = Path(cfg.output_dir)
    resume_command = getattr(args, "resume_command", None)
    with StopRequest() as stop:
        try:
            trainer = build_trainer(cfg, pipelined)
            try:
                return _train_loop(
                    cfg,
                    trainer,
                    run_dir,
                    bool(getattr(args, "resume", False)),
                    stop,
                    "pipelined" if pipelined else "single-process",
                    resume_command,
                )
            finally:
                trainer.close()
        except KeyboardInterrupt:  # a second signal: the iteration in progress is given up
            newest = ckpt.newest_checkpoint(run_dir)
            if (run_dir / INDEX_NAME).is_file():  # a run that had not started yet leaves no folder behind
                update_index(run_dir, state="interrupted")
            print(
                f"interrupted ({stop.name or 'SIGINT'} twice): the iteration in progress is not checkpointed; "
                f"newest checkpoint: {newest.path if newest else 'none'}",
                flush=True,
            )
            if newest is not None and resume_command:
                print(f"resume with: {resume_command}", flush=True)
            return exit_code(stop.signum or signal.SIGINT)


def run_iterations(
    trainer,
    logger,
    run_dir: Path,
    iterations: int,
    checkpoint_interval: int = 0,
    *,
    stop: StopRequest | None = None,
    budget_s: float | None = None,
    started: float | None = None,
    saved_at: int = -1,
) -> None:
    """The training loop of every local run (`teamhoi train`, `teamhoi bench mover-formation`):
    iterate until `iterations`, a stop request, or `budget_s` seconds of wall clock; check
    every iteration's losses are finite, log it, checkpoint every `checkpoint_interval` and
    once at the end (the final iteration, or the last completed before a stop).

    `budget_s` (the benchmark's time budget): the schedules' progress is the run's share of
    the budget or of `iterations`, whichever is further, and each record carries `wall_s`;
    without it the progress is iteration / cfg.iterations (`TrainerCore.run_progress`,
    deterministic, so a resume stays bit-exact); `started`: the `time.perf_counter()` the
    budget counts from (default: now). `saved_at`: the iteration already on disk (a resumed
    run's)."""
    t0 = time.perf_counter() if started is None else started
    while (
        trainer.iteration_count < iterations
        and (stop is None or stop.signum is None)
        and (budget_s is None or time.perf_counter() - t0 < budget_s)
    ):
        if budget_s is not None:
            trainer.progress = max((time.perf_counter() - t0) / budget_s, trainer.iteration_count / iterations)
        metrics = trainer.iteration()
        check_finite(metrics)
        if budget_s is not None:
            metrics["wall_s"] = time.perf_counter() - t0
        logger.log_iteration(metrics)
        it = trainer.iteration_count
        if checkpoint_interval and it % checkpoint_interval == 0 and it < iterations:
            trainer.save(run_dir)
            saved_at = it
    if trainer.iteration_count not in (saved_at, 0):  # the final one, or the last completed before a stop
        trainer.save(run_dir)


def _train_loop(
    cfg: TrainConfig, trainer, run_dir: Path, resume: bool, stop: StopRequest, mode: str, resume_command: str | None
) -> int:
    if resume:
        found = ckpt.load_newest(run_dir, "policy", with_discriminators=trainer.disc is not None)
        if found is None:
            raise ckpt.RunFolderError(f"--resume: no policy checkpoint (policy/ckpt_*.pt) in {run_dir}")
        entry, state = found
        if "sampler" not in state:  # the services' learner writes no sampler (teamhoi.train.checkpoint)
            raise ckpt.RunFolderError(
                f"--resume: {entry.path} is a service run's checkpoint (no sampler state); "
                "resume it with --local or --cluster"
            )
        trainer.load_state_dict(state)
        print(f"resumed from iteration {trainer.iteration_count} ({entry.path})", flush=True)
    elif cfg.init_from:
        record_init(run_dir, init_learners(trainer.learner, trainer.disc, load_init_source(cfg.init_from), cfg))
        trainer.sync_sampler()
    write_config(cfg, run_dir)
    update_index(run_dir, mode=mode, iterations=cfg.iterations, state="running")
    logger = TrainLogger(
        run_dir,
        cfg.iterations,
        start_iteration=trainer.iteration_count,
        team_sizes=cfg.envs.team_sizes,
        config=cfg.to_dict(),
        tracker=open_tracker(cfg, run_dir, resume),
    )
    logger.print(
        f"train: preset={cfg.preset} body={cfg.envs.body} groups={trainer.groups} "
        f"trainer={type(trainer).__name__} max_policy_lag={cfg.max_policy_lag} "
        f"device={trainer.device} output={run_dir}"
    )
    try:
        run_iterations(
            trainer,
            logger,
            run_dir,
            cfg.iterations,
            cfg.checkpoint_interval,
            stop=stop,
            saved_at=trainer.iteration_count if resume else -1,
        )
    finally:
        logger.close(plot=True, interrupted=stop.signum is not None and trainer.iteration_count < cfg.iterations)
    newest = ckpt.newest_checkpoint(run_dir)
    if stop.signum is not None and trainer.iteration_count < cfg.iterations:
        update_index(run_dir, state="interrupted")
        print(
            f"interrupted ({stop.name}) after iteration {trainer.iteration_count}/{cfg.iterations}: checkpoint "
            f"{newest.path if newest else 'none'}",
            flush=True,
        )
        if resume_command and newest is not None:
            print(f"resume with: {resume_command}", flush=True)
        return exit_code(stop.signum)
    update_index(run_dir, state="finished")
    print(
        f"done: iterations={trainer.iteration_count} samples={trainer.samples} "
        f"policy_version={trainer.policy_version} discriminator_version={trainer.discriminator_version}",
        flush=True,
    )
    return 0
