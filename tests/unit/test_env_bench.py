"""`teamhoi bench env` runs end to end and prints its table and summary line."""

from __future__ import annotations

import re

import pytest

from teamhoi.cli import build_parser


def test_bench_env_prints_table_and_min_ratio(capsys):
    parser = build_parser()
    args = parser.parse_args(["bench", "env", "--team-sizes", "1,2", "--num-envs", "2", "--steps", "3", "--repeats", "1"])
    assert args._run(args) == 0
    out = capsys.readouterr().out.strip().splitlines()
    rows = [l for l in out if re.match(r"^\s+[12]\s+2\s+6\s", l)]
    assert len(rows) == 2, out
    m = re.fullmatch(r"env/raw min ratio: (\d+\.\d+)", out[-1])
    assert m and 0.0 < float(m.group(1)) < 2.0


def test_bench_env_rejects_bad_team_sizes():
    with pytest.raises(SystemExit):
        build_parser().parse_args(["bench", "env", "--team-sizes", "0,20"])
