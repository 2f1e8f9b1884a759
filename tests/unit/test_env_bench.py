"""`teamhoi bench env` runs end to end and prints its table and summary line."""

from __future__ import annotations

import re

import pytest

from teamhoi.cli import build_parser


def test_bench_env_prints_table_and_min_ratio(capsys):
    """One row per team size; env/raw is the share of the step spent in physics (the raw
    mj_step calls are part of every env step, so it lies in (0, 1]); with one repeat it is
    exactly env rate / raw rate of the same row; the last line is the minimum over rows."""
    parser = build_parser()
    args = parser.parse_args(
        ["bench", "env", "--team-sizes", "1,2", "--num-envs", "2", "--steps", "3", "--repeats", "1"]
    )
    assert args._run(args) == 0
    out = capsys.readouterr().out.strip().splitlines()
    rows = [l.split() for l in out if re.match(r"^\s+[12]\s+2\s+6\s", l)]
    assert [r[0] for r in rows] == ["1", "2"], out
    ratios = []
    for n, _E, _substeps, raw, raw_copies, env, ratio in rows:
        raw, env, ratio = float(raw), float(env), float(ratio)
        assert float(raw_copies) > 0 and 0.0 < env <= raw, (n, raw, env)
        assert 0.0 < ratio <= 1.0, (n, ratio)
        assert ratio == pytest.approx(env / raw, abs=2e-3 + 1.0 / env), n  # rates are printed rounded
        ratios.append(ratio)
    m = re.fullmatch(r"env/raw min ratio: (\d+\.\d+)", out[-1])
    assert m and float(m.group(1)) == pytest.approx(min(ratios), abs=1e-3)


def test_bench_env_rejects_bad_team_sizes():
    with pytest.raises(SystemExit):
        build_parser().parse_args(["bench", "env", "--team-sizes", "0,20"])


def test_bench_env_sampling_prints_cpu_ratio_and_its_sections(capsys):
    """`--sampling`: per team size a rollout actor's Sampler by CPU time; ratio = sampling /
    physics in (0, 1] (the mj_step calls are part of the collect), the sections' CPU ms per
    1000 agent-steps add up to the sampling rate's, and the last line names the largest n."""
    args = build_parser().parse_args(
        ["bench", "env", "--team-sizes", "1,2", "--num-envs", "2", "--steps", "3", "--repeats", "1"]
        + ["--sampling", "--sampling-preset", "smoke"]
    )
    assert args._run(args) == 0
    out = capsys.readouterr().out.strip().splitlines()
    start = next(i for i, l in enumerate(out) if l.startswith("sampling (CPU time"))
    rows = [l.split() for l in out[start + 2 : start + 4]]
    assert [r[0] for r in rows] == ["1", "2"], out
    for n, sampling, physics, ratio, *split in rows:
        sampling, physics, ratio = float(sampling), float(physics), float(ratio)
        assert 0.0 < ratio <= 1.0 and ratio == pytest.approx(sampling / physics, rel=0.02), (n, out)
        assert len(split) == 7 and sum(map(float, split)) == pytest.approx(1e6 / sampling, rel=0.05, abs=4), n
    m = re.fullmatch(r"sampling: (\d+) agent-steps/s per core at n=2, physics (\d+), ratio (\d\.\d+)", out[-1])
    assert m and float(m.group(3)) == pytest.approx(float(rows[1][3]), abs=1e-3), out[-1]
