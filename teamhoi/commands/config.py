"""`teamhoi config list | show`: the presets, and the resolved training configuration.

    teamhoi config list                 one line per preset: sizes and what it is for

    teamhoi config show --preset stage1 [--config Y] [--set k=v ...] [--preset-scale smoke]
                        [--init-from RUN_OR_CHECKPOINT] [--format yaml|json] [--schedule]

`show` resolves as `teamhoi train` does (preset, then the YAML file, then --set, then the
dedicated flags; `teamhoi.config.config_from_args`). With --init-from, the source run is
named and every field the new run sets differently from it is listed (what starting from
it changes); its weights are read (weights_only=True) but go nowhere. With --schedule, one
line instead: the batch of one iteration as the learner would split it (environments, rows,
agent steps, minibatches per epoch, discriminator steps; teamhoi.rl.iteration_schedule).
"""

from __future__ import annotations

import argparse
import json

import yaml

from teamhoi.commands.argtypes import add_overrides_argument
from teamhoi.config import PRESETS, args_overrides, preset_summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="config_command", required=True, metavar="SUBCOMMAND")
    sub.add_parser(
        "list",
        help="one line per preset: its sizes and what it is for",
        description="the presets of --preset (teamhoi.config.PRESETS), one line each",
    )
    show = sub.add_parser("show", help="print the resolved configuration", description=__doc__.splitlines()[0])
    show.add_argument("--preset", default="smoke", help="config preset (`teamhoi config list`)")
    show.add_argument("--config", default=None, help="YAML file of overrides applied on top of the preset")
    add_overrides_argument(show, "override one config field (repeatable)")
    show.add_argument("--preset-scale", default=None, metavar="PRESET", help="the sizes of PRESET (as train)")
    show.add_argument(
        "--init-from", default=None, metavar="RUN_OR_CHECKPOINT", help="also list what starting from this run changes"
    )
    show.add_argument("--format", choices=("yaml", "json"), default="yaml", help="output format")
    show.add_argument(
        "--schedule",
        action="store_true",
        help="print only the batch of one iteration (a dry run of the learner's minibatch split)",
    )


def run(args: argparse.Namespace) -> int:
    if args.config_command == "list":
        return list_presets()
    # deferred: torch: heavy, loaded only where this runs (the module imports without it)
    from teamhoi.train.curriculum import scaled_config

    cfg = scaled_config(args.preset, args.preset_scale, args.config, args_overrides(args))
    if args.schedule:
        from teamhoi.rl.iteration_schedule import iteration_schedule

        print(iteration_schedule(cfg).line())
        if cfg.envs.team_size_draw == "per_reset":  # teamhoi.rl.team_size_draw
            print(
                "schedule: envs.team_size_draw=per_reset moves environments between team sizes at each iteration's "
                "end: the rows stay, the agent-steps (and counts sized by agent samples) vary; the figures above "
                "are the first iteration's"
            )
        return 0
    out: dict = cfg.to_dict()
    if args.init_from:
        from teamhoi.train.init_from import config_changes, load_init_source

        src = load_init_source(args.init_from)
        out["init_from_changes"] = {
            "source": src.description,
            "source_iteration": src.iteration,
            "source_preset": src.config.get("preset"),
            "fields": config_changes(src.config, cfg),
        }
    if args.format == "json":
        print(json.dumps(out, indent=2))
    else:
        print(yaml.safe_dump(out, sort_keys=False), end="")
    return 0


def list_presets() -> int:

    width = max(map(len, PRESETS))
    for name in PRESETS:
        print(f"{name:<{width}}  {preset_summary(name)}")
    return 0
