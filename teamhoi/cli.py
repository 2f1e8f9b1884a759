"""`teamhoi` command line: one dispatcher, one module per command under `teamhoi.commands`.

Each command module defines `add_arguments(parser)` and `run(args) -> int` (the exit code).
Modules are imported only when their command runs, so `teamhoi conformance` does not pay
for Ray or gRPC imports, and the library stays importable without the service extras.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# command name -> (module under teamhoi.commands, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("train", "train a policy (--single-process, --local or --cluster)"),
    "eval": ("eval", "evaluate a checkpoint with the paper's metrics (SR, d, t_coop, |J|); optional rollout video"),
    "conformance": ("conformance", "check rewards/observations/metrics/AMP features against reference vectors"),
    "bench": ("bench", "benchmarks: env, learner, mover-formation, pipeline, rllib"),
    "motions": ("motions", "reference motions: list, info, import, export, synth, play"),
    "status": ("status", "a running service run's state from the learner's (and discriminator's) Status RPC"),
    "config": ("config", "show the resolved training configuration (config show --preset P [--set k=v])"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="teamhoi", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        mod = importlib.import_module(f"teamhoi.commands.{module}")
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    from teamhoi.config import ConfigError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = args._run(args)
    except ConfigError as e:
        # A bad preset, YAML or --set value: one clear line naming the field, no traceback.
        print(f"teamhoi {args.command}: config error: {e}", file=sys.stderr)
        return 2
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
