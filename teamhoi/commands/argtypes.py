"""argparse `type=` converters shared by the command modules (stdlib only: command modules
must stay light to import)."""

from __future__ import annotations

import argparse

from teamhoi.constants import MAX_TEAM_SIZE


def team_sizes(text: str) -> list[int]:
    """`--team-sizes 2,4,8` -> [2, 4, 8]; every n must be an integer in 1..MAX_TEAM_SIZE."""
    error = f"--team-sizes must be comma-separated integers in 1..{MAX_TEAM_SIZE}, got {text!r}"
    try:
        sizes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(error) from None
    if not sizes or any(not 1 <= n <= MAX_TEAM_SIZE for n in sizes):
        raise argparse.ArgumentTypeError(error)
    return sizes


def positive_int(text: str) -> int:
    """An integer >= 1 (counts: environments, steps, episodes, threads)."""
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return v


def add_overrides_argument(parser: argparse.ArgumentParser, help: str) -> None:
    """`--set KEY=VALUE` (repeatable) into `args.overrides`, as every command that edits a
    config takes it."""
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=help)
