"""`teamhoi train --curriculum paper`: the three stages of spec 9 as one chained run.

    stage1 -> stage2 -> finetune                          (paper, humanoid)
    mover_stage1 -> mover_stage2 -> mover_finetune        (mover: the same stages on movers)
    mover_coohoi_star_<n>_stage1 -> .._stage2 -> .._finetune   (CooHOI*-n on movers, n = 2, 4, 8)

Each stage is its own run folder (`<output>/<stage>`), and each stage after the first
starts from the previous stage's final checkpoint (`train.init_from`, teamhoi.train.init_from:
weights, optimiser, normalisers, discriminators; empty AMP replay and fresh demo draws unless
`train.init_from_buffers`; fresh environments), as
the reference trains them. `--iterations-per-stage A,B,C` sets each stage's iterations;
`--preset-scale P` gives every stage preset P's sizes (`scale_to`) while keeping the stage's
recipe: `--preset-scale smoke` runs the whole curriculum on a CPU in minutes.

`--resume` continues the stage that was interrupted: stages whose folder holds their final
checkpoint are skipped, the first one with an earlier checkpoint is resumed, later ones
start afresh from their predecessor.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

from teamhoi.config import (
    COOHOI_TEAM_SIZES,
    MOVER_STAGES,
    ConfigError,
    TrainConfig,
    apply_override,
    apply_overrides,
    check_preset,
    load_config,
    mover_coohoi_preset,
)
from teamhoi.train import checkpoint as ckpt

CURRICULA: dict[str, tuple[str, ...]] = {
    "paper": ("stage1", "stage2", "finetune"),
    # Spec 9's three stages on point-mass movers (issue 35; teamhoi.config._mover_stage): the
    # whole task learned on a CPU, ending with one policy for 2..8 movers.
    "mover": ("mover_stage1", "mover_stage2", "mover_finetune"),
    # Spec 11's CooHOI*-n on movers, the same three stages (teamhoi.config _mover_coohoi_stage):
    # the baseline of `teamhoi bench mover-carry --baseline coohoi` (Table 1).
    **{f"mover_coohoi_star_{n}": tuple(mover_coohoi_preset(n, s) for s in MOVER_STAGES) for n in COOHOI_TEAM_SIZES},
}

# What `--preset-scale P` takes from preset P: how big a run is (environments, batch,
# iterations, network and discriminator widths, buffers, torch threads), never what it learns (team sizes,
# episode length, rewards, motion sets, recipe options stay the stage's).
SCALE_FIELDS: dict[str, tuple[str, ...]] = {
    "train": ("iterations", "checkpoint_interval", "torch_threads"),
    "envs": ("tables", "envs_per_group", "agents_per_group", "total_envs"),
    "ppo": ("horizon", "epochs", "minibatch_size"),
    "amp": (
        "hidden_sizes",
        "minibatch_size",
        "epochs",
        "replay_size",
        "replay_keep_prob",
        "demo_buffer_size",
        "demo_refresh",
        "full_min_samples",
    ),
    "network": ("token_dim", "tokenizer_hidden", "ffn_dim", "num_layers", "head_hidden"),
}


@dataclass
class Stage:
    name: str
    cfg: TrainConfig
    resume: bool  # continue this stage's own interrupted run


def scale_to(cfg: TrainConfig, scale_preset: str) -> TrainConfig:
    """`cfg` with the sizes of `scale_preset` (SCALE_FIELDS), validated."""
    check_preset(scale_preset, "--preset-scale")
    ref = load_config(scale_preset)
    out = copy.deepcopy(cfg)
    for section, names in SCALE_FIELDS.items():
        src = ref if section == "train" else getattr(ref, section)
        dst = out if section == "train" else getattr(out, section)
        for name in names:
            setattr(dst, name, copy.deepcopy(getattr(src, name)))
    if out.envs.agents_per_group is None and out.envs.total_envs is None:
        out.envs.team_size_share = None
    return out.validate()


def scaled_config(
    preset: str, scale: str | None, yaml_path: str | None = None, overrides: list[str] | None = None
) -> TrainConfig:
    """Preset, then the sizes of `scale` (when given), then the YAML file and the overrides,
    which therefore win over the scale preset."""
    cfg = load_config(preset)
    if scale is not None:
        cfg = scale_to(cfg, scale)
    return apply_overrides(cfg, yaml_path, overrides)


def completed_iterations(run_dir: str | Path) -> int:
    """Iterations of the newest checkpoint of a run folder (its index: the trainer's, or the
    learner service's), 0 when there is none."""
    index = ckpt.run_index(run_dir)
    newest = index.newest("trainer") or index.newest("learner")
    return newest.iteration if newest else 0


def plan(
    name: str,
    output: str,
    overrides: list[str],
    yaml_path: str | None = None,
    iterations: list[int] | None = None,
    scale: str | None = None,
    resume: bool = False,
) -> list[Stage]:
    """The stages of curriculum `name`, each its config; with `resume`, the finished stages
    are left out and the interrupted one is marked for resume."""
    if name not in CURRICULA:
        raise ConfigError(f"--curriculum: unknown curriculum {name!r}; allowed values: " + ", ".join(CURRICULA))
    names = CURRICULA[name]
    if iterations is not None and len(iterations) != len(names):
        raise ConfigError(
            f"--iterations-per-stage: {len(iterations)} values for the {len(names)} stages "
            f"{', '.join(names)}; give one positive integer per stage, e.g. 1000,1000,500"
        )
    stages: list[Stage] = []
    previous: Path | None = None
    for i, stage in enumerate(names):
        cfg = scaled_config(stage, scale, yaml_path, overrides)
        if iterations is not None:
            apply_override(cfg, f"train.iterations={iterations[i]}")
        run_dir = Path(output) / stage
        cfg.output_dir = str(run_dir)
        cfg.init_from = None if previous is None else str(previous)
        cfg.validate()
        previous = run_dir
        done = completed_iterations(run_dir) if resume else 0
        if resume and done >= cfg.iterations:
            continue  # finished before the interruption
        stages.append(Stage(stage, cfg, resume=resume and done > 0))
        resume = resume and done >= cfg.iterations  # later stages start afresh
    return stages


def parse_iterations(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        values = []
    if not values or min(values) < 1:
        raise ConfigError(f"--iterations-per-stage: {text!r} is not a list of positive integers, e.g. 1000,1000,500")
    return values
