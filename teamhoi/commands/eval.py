"""`teamhoi eval` (being written): evaluation with the paper's metrics (spec 10)."""

from __future__ import annotations

import argparse
import sys


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default=None)


def run(args: argparse.Namespace) -> int:
    print("teamhoi eval: not implemented yet", file=sys.stderr)
    return 2
