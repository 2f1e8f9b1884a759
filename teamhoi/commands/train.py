"""`teamhoi train`: one entry for the four ways to train (spec 8-9, docs/ARCHITECTURE.md "Ways to run").

--single-process  environments, learner and discriminators in this process (the reference
                  the distributed service must match; `teamhoi.train.single_process`,
                  run by `teamhoi.train.loop`)
--pipelined       the same loop with the sampler in a second local process collecting the
                  next batch while the learner updates (`teamhoi.train.pipelined`;
                  max_policy_lag 1 unless set: 0 reproduces --single-process exactly)
--local           local single-node service: Ray locally, a redis-server on a free port,
                  learner + discriminator gRPC services on loopback, N rollout actors
                  (`services.run.launcher`)
--cluster         the same service with addresses from config / environment (compose, Ray)
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from teamhoi.commands.argtypes import add_overrides_argument
from teamhoi.commands.preflight import check_run_folder, check_train
from teamhoi.config import ConfigError, args_overrides, config_from_args
from teamhoi.errors import UserError
from teamhoi.train.run_folder import OutputChoice, point_latest, remove_replaced_run, run_contents
from teamhoi.train.tracking import require_tracker


def add_arguments(parser: argparse.ArgumentParser) -> None:
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--single-process", action="store_true", help="run everything in this process")
    mode.add_argument(
        "--pipelined",
        action="store_true",
        help="single node, two processes: the sampler collects ahead while the learner updates",
    )
    mode.add_argument("--local", action="store_true", help="local single-node service (the default)")
    mode.add_argument("--cluster", action="store_true", help="service on a cluster; addresses from config/env")
    parser.add_argument("--preset", default="smoke", help="config preset (`teamhoi config list`)")
    parser.add_argument("--config", default=None, help="YAML file of overrides applied on top of the preset")
    add_overrides_argument(parser, "override one config field, e.g. --set ppo.learning_rate=1e-4 (repeatable)")
    parser.add_argument("--iterations", type=int, default=None, help="stop after N iterations (default: the preset's)")
    parser.add_argument(
        "--output",
        default=None,
        help="run folder for checkpoints, logs and plots; one that holds a run is refused unless "
        "--resume or --force (default: the preset's folder, e.g. runs/smoke, or the first free "
        "runs/smoke-<k> when that holds a run; runs/latest points at the newest)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --output (default: the newest run of the preset's folder) from its "
        "newest checkpoint that loads",
    )
    parser.add_argument(
        "--force", action="store_true", help="delete the run that --output holds and start a new one there"
    )
    parser.add_argument(
        "--init-from",
        default=None,
        metavar="RUN_OR_CHECKPOINT",
        help="start this run from another run's learners (weights, optimiser, normalisers, "
        "discriminators; an empty AMP replay unless --set train.init_from_buffers=true; fresh "
        "environments; iteration 0)",
    )
    parser.add_argument(
        "--curriculum",
        default=None,
        metavar="NAME",
        # checked against teamhoi.train.curriculum.CURRICULA in run_curriculum (importing it
        # here would load torch for every `teamhoi --help`)
        help="run the curriculum's stages in turn (paper: stage1 -> stage2 -> finetune, spec 9; "
        "mover: the same stages on movers, mover_stage1 -> mover_stage2 -> mover_finetune; "
        "mover_coohoi_star_2 / _4 / _8: CooHOI*-n on movers, spec 11), "
        "each in <output>/<stage> (default output runs/curriculum), each started from the "
        "previous stage's final checkpoint; with --resume, continue the interrupted stage",
    )
    parser.add_argument(
        "--iterations-per-stage", default=None, metavar="A,B,C", help="with --curriculum: iterations of each stage"
    )
    parser.add_argument(
        "--preset-scale",
        default=None,
        metavar="PRESET",
        help="the sizes of PRESET (environments, batch, iterations, network widths; "
        "teamhoi.train.curriculum.SCALE_FIELDS) on the chosen preset's recipe, e.g. smoke",
    )
    parser.add_argument("--seed", type=int, default=None, help="override the preset's seed")
    parser.add_argument("--device", default=None, help="torch device for the learner: cpu, cuda, or auto")
    parser.add_argument("--redis-url", default=None, help="(--local/--cluster) use this Redis instead of starting one")
    parser.add_argument("--num-actors", type=int, default=None, help="(--local/--cluster) number of rollout actors")
    parser.add_argument(
        "--actor-team-sizes",
        default=None,
        metavar="SIZES",
        help="(--local/--cluster) team sizes of each actor's env groups, one comma list per "
        "actor separated by ';', e.g. '1,2,3;2,4' (default: every actor holds all)",
    )
    parser.add_argument(
        "--learner-replicas",
        type=int,
        default=None,
        metavar="K",
        help="(--local) the PPO learner as K replica processes (learner.replicas; amp.replicas for "
        "the discriminator): the same update, its work shared (docs/services.md)",
    )
    parser.add_argument(
        "--advantage-norm",
        choices=("team_size", "global"),
        default=None,
        help="advantage normalisation: per team size (TeamHOI, spec 8) or global (ablation)",
    )


def run(args: argparse.Namespace) -> int:

    _refuse_compose_resume(args)
    if args.curriculum:
        return run_curriculum(args)
    if args.iterations_per_stage:
        raise ConfigError("--iterations-per-stage: only with --curriculum (use --iterations for one run)")
    if args.preset_scale:  # the preset's recipe at another preset's sizes; --set and flags win
        # deferred: torch: heavy, loaded only where this runs (the module imports without it)
        from teamhoi.train.curriculum import scaled_config

        cfg = scaled_config(args.preset, args.preset_scale, args.config, args_overrides(args))
    else:
        cfg = config_from_args(args)
    require_tracker(cfg)  # a missing optional package: one line before anything is written or started
    if cfg.init_from and not args.resume:
        cfg.output_dir = _new_run_folder(cfg.output_dir, cfg.init_from)
    choice = _choose_output(args, cfg.output_dir)
    cfg.output_dir = str(choice.path)
    check_train(args, cfg)  # every input a user gave, before anything is written or started
    _claim_output(args, choice)
    return run_config(cfg, args)


def _refuse_compose_resume(args: argparse.Namespace) -> None:
    """`--resume` on the launcher of a run whose services run on their own (compose:
    TEAMHOI_EXTERNAL_SERVICES) is refused before anything starts: the learner and the
    discriminator resume from their own folders whenever their containers restart
    (services/run/serve.py), and the launcher holds nothing to resume (docs/reliability.md)."""
    if not (getattr(args, "resume", False) and getattr(args, "cluster", False)):
        return
    # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
    from services.wire.settings import ServiceSettings

    if ServiceSettings.from_env().external_services:
        raise UserError(
            "--resume with TEAMHOI_EXTERNAL_SERVICES (a compose run) is refused: the learner and the "
            "discriminator resume by themselves from their folders when their containers restart "
            "(restart: on-failure); a compose run that was taken down cannot be continued from the "
            "launcher: start a new one (another TEAMHOI_RUNS folder, or remove runs/cluster)"
        )


def _output_given(args: argparse.Namespace) -> bool:
    """The run folder was named by the user (--output, --set [train.]output_dir=...), not
    taken from the preset."""
    keys = {o.split("=", 1)[0].strip() for o in args.overrides}
    return args.output is not None or bool(keys & {"output_dir", "train.output_dir"})


def _choose_output(args: argparse.Namespace, output: str, holds=None) -> OutputChoice:
    """The run folder of this command, decided (teamhoi.commands.preflight.check_run_folder:
    a folder holding a run is refused unless --resume / --force) before anything is written."""
    return check_run_folder(
        output, explicit=_output_given(args), resume=bool(args.resume), force=bool(args.force), holds=holds
    )


def _claim_output(args: argparse.Namespace, choice: OutputChoice) -> Path:
    """Take the chosen run folder once every check passed: delete the run --force replaces,
    point `<parent>/latest` at it and keep the command that resumes it (printed when the run
    is interrupted)."""
    remove_replaced_run(choice)
    if choice.note:
        print(choice.note, flush=True)
    point_latest(choice.path)
    args.resume_command = resume_command(args, str(choice.path))
    return choice.path


def resume_command(args: argparse.Namespace, output: str) -> str:
    """The command line that continues this run: this command's own arguments (when it was
    run as `teamhoi train ...`) with --output pointing at the run and --resume, without
    --force; else the mode, preset and run folder."""
    argv = sys.argv[1:]
    if argv[:1] != ["train"]:
        mode = next(
            (
                f"--{m.replace('_', '-')}"
                for m in ("single_process", "pipelined", "cluster", "local")
                if getattr(args, m, False)
            ),
            None,
        )
        argv = (
            ["train"]
            + ([mode] if mode else [])
            + ["--preset", args.preset]
            + (["--curriculum", args.curriculum] if args.curriculum else [])
        )
    kept, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a in ("--output", "--init-from"):  # a resumed run does not start from another's weights again
            skip = True
            continue
        if a in ("--force", "--resume") or a.startswith(("--output=", "--init-from=")):
            continue
        kept.append(a)
    return "teamhoi " + " ".join(shlex.quote(a) for a in kept + ["--output", output, "--resume"])


def run_curriculum(args: argparse.Namespace) -> int:
    """--curriculum: each stage in turn (teamhoi.train.curriculum); stops at the first
    stage that does not exit 0."""
    # deferred: torch and the services (heavy), loaded only where this runs
    from teamhoi.train.curriculum import CURRICULA, parse_iterations, plan

    if args.init_from:
        raise ConfigError(
            "--init-from: not with --curriculum (its first stage starts fresh, the others from their predecessor)"
        )

    per_stage = parse_iterations(args.iterations_per_stage)
    # The run folders are the curriculum's; --iterations counts for every stage.
    overrides = args_overrides(argparse.Namespace(**{**vars(args), "output": None, "iterations": None}))
    if args.iterations is not None and per_stage is None:
        per_stage = [args.iterations] * 3
    if args.curriculum not in CURRICULA:
        raise ConfigError(
            f"--curriculum: unknown curriculum {args.curriculum!r}; allowed values: " + ", ".join(CURRICULA)
        )
    choice = _choose_output(
        args,
        args.output or "runs/curriculum",
        holds=lambda d: [
            f"{stage}/{name}" for stage in CURRICULA[args.curriculum] for name in run_contents(Path(d) / stage)
        ],
    )
    root = choice.path
    stages = plan(
        args.curriculum, str(root), overrides, args.config, per_stage, args.preset_scale, resume=bool(args.resume)
    )
    for i, st in enumerate(stages):  # a later stage's source is its predecessor's run, not written yet
        check_train(args, st.cfg, resume=st.resume, check_source=i == 0)
    _claim_output(args, choice)
    if not stages:
        print(f"curriculum {args.curriculum}: every stage in {root} is finished", flush=True)
        return 0
    for st in stages:  # before Ray or a stage starts
        require_tracker(st.cfg)
    if args.single_process or args.pipelined:
        return _run_stages(args, stages)
    from services.run.shutdown import stop_guard

    with stop_guard():  # one Ctrl-C / SIGTERM handling for every stage (services.run.shutdown)
        ray_session = _curriculum_ray(stages[0].cfg, args)
        try:
            return _run_stages(args, stages)
        finally:
            if ray_session:
                import ray

                ray.shutdown()


def _curriculum_ray(cfg, args: argparse.Namespace) -> bool:
    """Service modes: one Ray session for every stage (each stage's ServiceRun uses it and
    leaves it up), so a stage does not pay for Ray's start. True when started here."""
    if args.single_process or args.pipelined:
        return False
    # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
    from services.run.launcher import parse_actor_team_sizes, settings_for, start_ray

    settings = settings_for(cfg, args, bool(args.cluster))
    if settings.external_services:
        return False
    start_ray(settings, len(parse_actor_team_sizes(args.actor_team_sizes, cfg, args.num_actors)))
    return True


def _run_stages(args: argparse.Namespace, stages) -> int:
    for st in stages:
        how = (
            "resuming its run"
            if st.resume
            else f"from {st.cfg.init_from}"
            if st.cfg.init_from
            else "from fresh weights"
        )
        print(
            f"curriculum {args.curriculum}: stage {st.name} ({st.cfg.iterations} iterations, {st.cfg.output_dir}, "
            f"{how})",
            flush=True,
        )
        rc = run_config(st.cfg, argparse.Namespace(**{**vars(args), "resume": st.resume}))
        if rc != 0:
            return rc
    return 0


def run_config(cfg, args: argparse.Namespace) -> int:
    """One run of `cfg` in the mode the flags chose."""
    if args.single_process or args.pipelined:
        from teamhoi.train.loop import train_local

        _one_learner_process(cfg, "--pipelined" if args.pipelined else "--single-process")
        if args.pipelined and not any(o.startswith("max_policy_lag=") for o in args.overrides):
            cfg.max_policy_lag = 1
        return int(train_local(cfg, args, pipelined=bool(args.pipelined)) or 0)
    # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
    from services.run.launcher import launch

    return int(launch(cfg, args, cluster=bool(args.cluster)) or 0)


def _one_learner_process(cfg, mode: str) -> None:
    """Learner groups run in the service modes only (--local, --cluster; services.update.learner_group)."""

    for key, k in (("learner.replicas", cfg.learner.replicas), ("amp.replicas", cfg.amp.replicas)):
        if k != 1:
            raise ConfigError(
                f"{key}={k}: learner groups run in the service modes (--local, --cluster), not with {mode}; "
                "allowed here: 1"
            )


def _new_run_folder(output_dir: str, init_from: str) -> str:
    """The run folder of an --init-from run: `output_dir`, unless that is the source's own
    folder (e.g. `--preset smoke --init-from runs/smoke`), which is kept intact: then the
    first free `<output_dir>-init<k>`."""
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    from teamhoi.train.init_from import source_folder

    out = Path(output_dir)
    if not Path(init_from).exists() or out.resolve() != source_folder(init_from):
        return output_dir
    k = 1
    while Path(f"{output_dir}-init{k}").exists():
        k += 1
    chosen = f"{output_dir}-init{k}"
    print(f"init-from: {output_dir} holds the source run; this run writes to {chosen}", flush=True)
    return chosen
