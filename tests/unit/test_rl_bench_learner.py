"""`teamhoi bench learner` runs end to end on a tiny batch and prints its summary line."""

from __future__ import annotations

import argparse
import re

import numpy as np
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


def test_warm_up_updates_ppo_on_the_timed_batch_and_the_discriminators_on_a_small_one():
    """`warm_up`: the PPO learner's untimed update is on the timed batch (its first full-size
    update faults its activation memory in, which a running learner pays once); the
    discriminators' is on the small batch, so their replay holds only its windows, as before."""
    torch.set_num_threads(1)
    parser = argparse.ArgumentParser()
    bench_learner.add_arguments(parser)
    args = parser.parse_args(["--minibatch", "64", "--epochs", "1", "--demo-buffer", "256"])
    ppo, disc = bench_learner._learners(args)
    rng = np.random.default_rng(0)
    chunks = bench_learner.synthetic_chunks(ppo.model, [1, 3], 2, 4, rng, ppo.device)
    timed = sum(c.num_agent_steps for c in chunks)  # 2 envs x (1 + 3) agents x 4 steps
    bench_learner.warm_up(ppo, disc, chunks, [1, 3], rng)
    # one PPO update, whose observation statistics took in the timed batch's samples
    assert ppo.policy_version == 1
    assert float(ppo.model.obs_normalizer.norms["proprio"].count) == timed == 32
    # the discriminators' replay (not yet full: every window enters) holds the small batch's
    assert len(disc.replay) == 4
