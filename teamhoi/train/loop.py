"""The local training loop: `teamhoi train --single-process | --pipelined`.

Builds the host (`SingleProcessTrainer` or `PipelinedTrainer`, both driving the same
`teamhoi.train.core.TrainerCore`), resumes it (`--resume`) or initialises it from another
run (`init_from`), and runs iterations until `train.iterations`, logging each and
checkpointing every `checkpoint_interval` and at the end.

Run folder (`train.output_dir`): `config.yaml`, `ckpt_<it>.pt` (`teamhoi.train.checkpoint`),
`metrics.jsonl` / `metrics.csv`, `learning_curves.png` (`teamhoi.train.logging`). The last
printed line is `done: iterations=N samples=S policy_version=V discriminator_version=W`.
"""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path
from typing import Any

from teamhoi.config import TrainConfig
from teamhoi.train import checkpoint as ckpt
from teamhoi.train.logging import TrainLogger


def check_finite(metrics: dict[str, Any]) -> None:
    """Stop the run when a loss turns NaN / inf instead of training on garbage."""
    bad = [k for k, v in metrics.items() if k.startswith("loss/") and isinstance(v, float) and not math.isfinite(v)]
    if bad:
        raise FloatingPointError(f"non-finite losses at iteration {metrics.get('iteration')}: {bad}")


def write_config(cfg: TrainConfig, run_dir: Path) -> None:
    import yaml

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "config.yaml", "w") as fh:
        yaml.safe_dump(cfg.to_dict(), fh, sort_keys=False)


def build_trainer(cfg: TrainConfig, pipelined: bool):
    """The local host of `cfg`'s run: the sampler in this process or in a child process."""
    if pipelined:
        from teamhoi.train.pipelined import PipelinedTrainer

        return PipelinedTrainer(cfg)
    from teamhoi.train.single_process import SingleProcessTrainer

    return SingleProcessTrainer(cfg)


def train_local(cfg: TrainConfig, args: argparse.Namespace | None = None, pipelined: bool = False) -> int:
    """Run (or resume, with `args.resume`) a training run; returns the exit code.
    `pipelined`: the sampler runs in a second process (`teamhoi.train.pipelined`)."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    trainer = build_trainer(cfg, pipelined)
    try:
        return _train_loop(cfg, trainer, Path(cfg.output_dir), bool(getattr(args, "resume", False)))
    finally:
        trainer.close()


def _train_loop(cfg: TrainConfig, trainer, run_dir: Path, resume: bool) -> int:
    if resume:
        state = ckpt.load_latest(run_dir)
        if state is None:
            raise FileNotFoundError(f"--resume: no checkpoint (ckpt_*.pt) in {run_dir}")
        trainer.load_state_dict(state)
        print(f"resumed from iteration {trainer.iteration_count} ({run_dir})", flush=True)
    elif cfg.init_from:
        from teamhoi.train.init_from import init_learners, load_init_source, record_init

        record_init(run_dir, init_learners(trainer.learner, trainer.disc, load_init_source(cfg.init_from), cfg))
        trainer.sync_sampler()
    write_config(cfg, run_dir)
    logger = TrainLogger(run_dir, cfg.iterations, start_iteration=trainer.iteration_count,
                         team_sizes=cfg.envs.team_sizes, config=cfg.to_dict())
    logger.print(f"train: preset={cfg.preset} body={cfg.envs.body} groups={trainer.groups} "
                 f"trainer={type(trainer).__name__} max_policy_lag={cfg.max_policy_lag} "
                 f"device={trainer.device} output={run_dir}")
    try:
        while trainer.iteration_count < cfg.iterations:
            metrics = trainer.iteration()
            check_finite(metrics)
            logger.log_iteration(metrics)
            it = trainer.iteration_count
            if cfg.checkpoint_interval and it % cfg.checkpoint_interval == 0 and it < cfg.iterations:
                trainer.save(run_dir)
        trainer.save(run_dir)
    finally:
        logger.close(plot=True)
    print(f"done: iterations={trainer.iteration_count} samples={trainer.samples} "
          f"policy_version={trainer.policy_version} discriminator_version={trainer.discriminator_version}",
          flush=True)
    return 0
