"""`teamhoi bench learner` runs end to end on a tiny batch and prints its summary line."""

from __future__ import annotations

import argparse
import re

import torch

from teamhoi.bench import learner as bench_learner


def test_bench_learner_tiny(capsys):
    torch.set_num_threads(1)
    parser = argparse.ArgumentParser()
    bench_learner.add_arguments(parser)
    args = parser.parse_args(
        [
            "--devices",
            "cpu",
            "--team-sizes",
            "1,3",
            "--envs-per-group",
            "1",
            "--horizon",
            "4",
            "--minibatch",
            "64",
            "--epochs",
            "1",
            "--demo-buffer",
            "256",
        ]
    )
    assert bench_learner.run(args) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert re.fullmatch(r"learner samples/s: \d+ \(cpu\)", last), last
