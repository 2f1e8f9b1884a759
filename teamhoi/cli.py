"""`teamhoi` command line: one dispatcher, one module per command under `teamhoi.commands`.

Each command module defines `add_arguments(parser)` and `run(args) -> int` (the exit code).
`main` imports only the module of the command given (`build_parser(command)`), so a command
pays only for its own imports (`teamhoi conformance` does not import Ray, gRPC or the
services); `teamhoi --help` and `build_parser()` import every command module.

A user's mistake (`teamhoi.errors.UserError`, which `ConfigError` and `CheckpointError` are)
is printed as one line naming the input and what is expected, exit 2; `--debug` re-raises it
with its traceback (issue 37).
"""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
from pathlib import Path

# command name -> (module under teamhoi.commands, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("train", "train a policy (--single-process, --pipelined, --local or --cluster)"),
    "eval": ("eval", "evaluate a checkpoint with the paper's metrics (SR, d, t_coop, |J|); optional rollout video"),
    "play": ("play", "render a checkpoint's policy on one team size as an MP4 (or open MuJoCo's viewer)"),
    "status": ("status", "a running service run's state from the learner's (and discriminator's) Status RPC"),
    "config": ("config", "the presets (config list) and the resolved training configuration (config show)"),
    "motions": ("motions", "reference motions: list, info, import, export, synth, play"),
    "conformance": ("conformance", "check rewards/observations/metrics/AMP features against reference vectors"),
    "bench": ("bench", "benchmarks: env, fanout, ingest, learner, mover-formation, pipeline, rllib"),
}

DESCRIPTION = """\
TeamHOI: one decentralised transformer policy that teaches 2-16 simulated humanoids to carry a
table together (PPO + AMP, MuJoCo). Trains in one process or as a distributed actor-learner
service, evaluates with the paper's metrics, renders videos.

first steps (a laptop, a few minutes; the smoke preset's numbers mean nothing):
  teamhoi config list                                      the presets: paper curriculum, baselines, smoke
  teamhoi train --single-process --preset smoke --output runs/smoke
  teamhoi eval --checkpoint runs/smoke --team-sizes 2 --episodes 8
  teamhoi play --checkpoint runs/smoke --team-size 2 --out smoke.mp4

the paper's curriculum (GPU days; README.md "Reproducing the paper"):
  teamhoi train --curriculum paper --local --output runs/curriculum

`teamhoi COMMAND --help` shows a command's options and their defaults.
"""


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions as written (their examples are laid out by hand), and every option's
    default shown where it has one that says something (not None / False, and not already
    in the help text)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        says_nothing = default is None or default is False or default is argparse.SUPPRESS or default == []
        if "default" in text or says_nothing or not action.option_strings or isinstance(action, argparse._HelpAction):
            return text
        return f"{text} (default: %(default)s)"


def version_text() -> str:
    """`teamhoi --version`: the package version and, in a git checkout, the commit."""
    # deferred: the cli imports a command when it runs
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("teamhoi")
    except PackageNotFoundError:
        v = "unknown (not installed)"
    root = Path(__file__).resolve().parent.parent
    commit = ""
    if (root / ".git").exists():
        try:
            out = subprocess.run(
                ["git", "-C", str(root), "describe", "--always", "--dirty"], capture_output=True, text=True, timeout=5
            )
            commit = f" (commit {out.stdout.strip()})" if out.returncode == 0 and out.stdout.strip() else ""
        except (OSError, subprocess.TimeoutExpired):
            commit = ""
    return f"teamhoi {v}{commit}"


class _VersionAction(argparse.Action):
    """--version, computed only when asked (git is not run for every command)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(version_text())
        parser.exit()


def _use_formatter(parser: argparse.ArgumentParser) -> None:
    """HelpFormatter for a parser and every subcommand parser below it (the commands build
    their own sub-subcommands, e.g. `config show`)."""
    parser.formatter_class = HelpFormatter
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _use_formatter(sub)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """Every command's parser; with `command`, that command's arguments only (the others are
    listed, their modules not imported)."""
    parser = argparse.ArgumentParser(prog="teamhoi", description=DESCRIPTION, formatter_class=HelpFormatter)
    parser.add_argument("--version", action=_VersionAction, help="print the version and exit")
    parser.add_argument(
        "--debug", action="store_true", help="show the traceback of an input error instead of its one-line message"
    )
    # --debug also after the command (`teamhoi train ... --debug`); SUPPRESS keeps the
    # top-level value when it is not given there.
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--debug",
        action="store_true",
        default=argparse.SUPPRESS,
        help="show the traceback of an input error instead of its one-line message",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text, parents=[common])
        if command is not None and name != command:
            continue
        mod = importlib.import_module(f"teamhoi.commands.{module}")
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    _use_formatter(parser)
    return parser


def _command_word(argv: list[str]) -> str | None:
    """The command the user typed: the first word that is not an option (the top-level
    options, --debug and --version, take no value)."""
    return next((a for a in argv if not a.startswith("-")), None)


def _unknown_command(argv: list[str]) -> str | None:
    """The one-line error of a mistyped command (argparse of Python 3.11 suggests none)."""
    # deferred: the cli imports a command when it runs
    from teamhoi.config import did_you_mean

    word = _command_word(argv)
    if word is None or word in COMMANDS:
        return None
    return f"teamhoi: unknown command {word!r}{did_you_mean(word, COMMANDS) or ';'} commands: {', '.join(COMMANDS)}"


def main(argv: list[str] | None = None) -> int:
    # deferred: the cli imports a command when it runs
    from teamhoi.errors import UserError

    argv = sys.argv[1:] if argv is None else list(argv)
    unknown = _unknown_command(argv)
    if unknown:
        print(unknown, file=sys.stderr)
        return 2
    parser = build_parser(_command_word(argv))
    args = parser.parse_args(argv)
    try:
        code = args._run(args)
    except UserError as e:
        if getattr(args, "debug", False):
            raise
        # A bad flag, file, YAML, checkpoint or config value: one line naming it, no traceback.
        print(f"teamhoi {args.command}: error: {e.one_line()} (--debug for the traceback)", file=sys.stderr)
        return 2
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
