"""Learner group (issue 27): K = 2 replica processes over real gloo all-reduce give the
update of one learner on the same chunks (weights, normalisers, statistics within 1e-5)."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

# The spawned replicas unpickle this module's functions, so they take the shared helpers as
# plain functions from tests/chunk_factory.py (on sys.path under pytest), not as fixtures.
from chunk_factory import _make_chunks, _net_cfg  # noqa: E402

from services.update.learner_group import run_replicas  # noqa: E402
from teamhoi.nn.reducer import LOCAL, gather_cat, group_moments, moments  # noqa: E402
from teamhoi.rl.ppo import PPOConfig, PPOLearner  # noqa: E402

torch.set_num_threads(1)

# Two settings cover both minibatch units, both advantage normalisations that reduce, the
# masked teammate normaliser and the value normaliser fed values and returns; the second
# update of each runs on stale chunks (decoupled objective, proximal log-probs). The learning
# rate is 5x spec 8's: Adam turns a parameter's gradient of pure rounding noise (the
# attention key biases: softmax ignores a shift shared by all keys) into steps of about
# the learning rate whatever its sign, so the 1e-5 weight tolerance needs lr * steps
# below it on those; every other parameter moves by ~1e-3.
PPO_SETTINGS = [
    dict(
        minibatch_unit="agent_samples",
        advantage_norm="team_size",
        value_norm_update="values_and_returns",
        epochs=2,
        minibatch_size=40,
        learning_rate=1e-4,
        max_grad_norm=1.0,
        seed=3,
        obs_norm_update="per_update",
    ),
    dict(minibatch_unit="env_rows", advantage_norm="global", epochs=2, minibatch_size=9, learning_rate=1e-4, seed=4),
]
NET_SETTINGS = [dict(), dict(obs_norm_parts=("proprio", "teammates"))]


def _net(i):
    return _net_cfg(**NET_SETTINGS[i])


def _chunks():
    from teamhoi.nn.actor_critic import ActorCritic

    torch.manual_seed(11)
    # Uneven shards: rank 0 holds team sizes 1 and 3 (48 samples), rank 1 team sizes 2 and 4 (72 samples).
    return _make_chunks(ActorCritic(_net(1)), team_sizes=(1, 3, 2, 4), T=4, E=3, seed=5)


def _learner(i, reducer=None):
    torch.manual_seed(100 + i)
    return PPOLearner(_net(i), PPOConfig(**PPO_SETTINGS[i]), reducer=reducer)


def _ppo_run(learner, chunks):
    stats = [learner.update(chunks) for _ in range(2)]
    return {k: v.detach().clone() for k, v in learner.model.state_dict().items()}, stats


def _replica(reducer, shards, out_dir):
    """One replica of the group: the PPO settings, then the discriminator settings (one
    spawn for both tests: starting interpreters dominates their time)."""
    ppo = [_ppo_run(_learner(i, reducer), shards[reducer.rank]) for i in range(len(PPO_SETTINGS))]
    torch.save(ppo, os.path.join(out_dir, f"ppo_rank{reducer.rank}.pt"))
    amp = [_disc_run(_disc(i, reducer), lambda u: _windows(u)[reducer.rank]) for i in range(len(AMP_SETTINGS))]
    torch.save(amp, os.path.join(out_dir, f"amp_rank{reducer.rank}.pt"))


@pytest.fixture(scope="module")
def group_dir(tmp_path_factory):
    """Runs a group of 2 real gloo replica processes once; their results lie in the folder."""
    out = tmp_path_factory.mktemp("learner_group")
    chunks = _chunks()
    run_replicas(_replica, 2, [chunks[:2], chunks[2:]], str(out), threads=1)
    return out


def test_ppo_two_replicas_equal_one(group_dir):
    chunks = _chunks()
    tmp_path = group_dir
    for i in range(len(PPO_SETTINGS)):
        ref_sd, ref_stats = _ppo_run(_learner(i), chunks)
        moved = 0.0
        for rank in range(2):
            sd, stats = torch.load(tmp_path / f"ppo_rank{rank}.pt", weights_only=False)[i]
            # The attention key biases have a zero gradient in exact arithmetic (softmax ignores
            # a shift shared by all keys): Adam turns their rounding noise into steps of up to
            # the learning rate each, so they are held to lr x steps instead (comment above).
            noise = 2 * PPO_SETTINGS[i]["learning_rate"] * sum(b.minibatches for b in ref_stats)
            for k, v in ref_sd.items():
                tol = max(1e-5, noise) if k.endswith("attn.k.bias") else 1e-5
                assert torch.allclose(sd[k].double(), v.double(), atol=tol, rtol=0), (
                    f"setting {i} rank {rank}: {k} differs by {float((sd[k].double() - v.double()).abs().max())}"
                )
            for a, b in zip(stats, ref_stats):
                assert a.samples == b.samples == 120
                assert a.minibatches == b.minibatches
                assert a.samples_per_team_size == b.samples_per_team_size
                for n in b.advantage_std_before:
                    assert a.advantage_mean_before[n] == pytest.approx(b.advantage_mean_before[n], abs=1e-5)
                    assert a.advantage_std_before[n] == pytest.approx(b.advantage_std_before[n], rel=1e-5)
                    assert a.advantage_std_after[n] == pytest.approx(b.advantage_std_after[n], rel=1e-4, abs=1e-6)
                for name in (
                    "policy_loss",
                    "value_loss",
                    "approx_kl",
                    "grad_norm",
                    "explained_variance",
                    "stale_fraction",
                ):
                    assert getattr(a, name) == pytest.approx(getattr(b, name), rel=1e-4, abs=1e-6), name
        # The update moved the weights (the equality above is not that of two untouched nets).
        start = _learner(i).model.state_dict()
        moved = max(float((ref_sd[k] - start[k]).abs().max()) for k in start if torch.is_floating_point(start[k]))
        assert moved > 1e-4


def test_local_reducer_helpers_are_identities():
    x = torch.arange(10, dtype=torch.float32).reshape(5, 2)
    cat, off = gather_cat(LOCAL, x)
    assert off == 0 and torch.equal(cat, x)
    count, mean, var = moments(LOCAL, x)
    assert (
        float(count) == 5
        and torch.allclose(mean, x.double().mean(0))
        and torch.allclose(var, x.double().var(0, unbiased=False))
    )
    labels = torch.tensor([1, 1, 2, 2, 2])
    c, m, ss = group_moments(LOCAL, x[:, 0], labels, 3)
    assert c.tolist() == [0, 2, 3] and m[1] == 1.0 and m[2] == 6.0
    assert float(ss[2]) == pytest.approx(float(np.sum((np.array([4.0, 6.0, 8.0]) - 6.0) ** 2)))


# -- discriminator --------------------------------------------------------------------

AMP_SETTINGS = [
    dict(
        schedule="per_ppo_minibatch",
        minibatch_size=16,
        ppo_rows_factor=1.5,
        ppo_epochs=2,
        ppo_minibatch_size=20,
        full_min_samples=3,
    ),
    dict(schedule="epochs", minibatch_size=24, epochs=2),
]


def _demo(count, rng):
    return rng.standard_normal((count, 625)).astype(np.float32) * 0.5 + 0.1


def _disc(i, reducer=None):
    from teamhoi.rl.amp import DiscriminatorLearner
    from teamhoi.rl.amp_config import AMPConfig

    torch.manual_seed(200 + i)
    # Grad-norm 1, torch's logit init, no far-sample gate unless a setting has one: the
    # settings this test was written with.
    settings = {"max_grad_norm": 1.0, "logit_init_scale": None, "full_min_samples": 0, **AMP_SETTINGS[i]}
    cfg = AMPConfig(
        hidden_sizes=(32, 16),
        learning_rate=1e-3,
        replay_size=500,
        replay_keep_prob=0.5,
        demo_buffer_size=300,
        demo_refresh=32,
        seed=7 + i,
        **settings,
    )
    return DiscriminatorLearner(cfg, _demo, _demo, reducer=reducer)


def _windows(seed):
    """Two shards: (windows, far, row sizes) of teams of 2 (rank 0) and 3 (rank 1)."""
    rng = np.random.default_rng(seed)
    out = []
    for n, rows in ((2, 10), (3, 14)):
        x = rng.standard_normal((rows * n, 625)).astype(np.float32)
        far = rng.random(rows * n) < 0.5
        out.append((x, far, np.full(rows, n, dtype=np.int64)))
    return out


def _disc_run(learner, shard_of_update):
    stats = [learner.update(*shard_of_update(u)) for u in range(2)]
    return {k: v.detach().clone() for k, v in learner.model.state_dict().items()}, stats


def _whole(u):
    parts = _windows(u)
    return tuple(np.concatenate([p[j] for p in parts]) for j in range(3))


def test_discriminator_two_replicas_equal_one(group_dir):
    tmp_path = group_dir
    for i in range(len(AMP_SETTINGS)):
        ref_sd, ref_stats = _disc_run(_disc(i), _whole)
        for rank in range(2):
            sd, stats = torch.load(tmp_path / f"amp_rank{rank}.pt", weights_only=False)[i]
            for k, v in ref_sd.items():
                assert torch.allclose(sd[k].double(), v.double(), atol=1e-5, rtol=0), (
                    f"setting {i} rank {rank}: {k} differs by {float((sd[k].double() - v.double()).abs().max())}"
                )
            for a, b in zip(stats, ref_stats):
                for name in ("samples_full", "samples_masked", "steps_full", "steps_masked", "replay_size_full"):
                    assert getattr(a, name) == getattr(b, name), name
                for name in ("loss_masked", "grad_penalty_masked", "agent_accuracy_masked", "demo_logit_full"):
                    assert getattr(a, name) == pytest.approx(getattr(b, name), rel=1e-4, abs=1e-6, nan_ok=True), name
        assert ref_stats[1].steps_full > 0 and ref_stats[1].steps_masked > 0


def test_bench_learner_replicas_tiny(capsys):
    """`teamhoi bench learner --replicas 1,2 --rounds 2` end to end on a tiny batch: a row per
    K and round, the median rows, the per-round scaling and the last line."""
    import argparse
    import re

    from teamhoi.bench import learner as bench_learner

    parser = argparse.ArgumentParser()
    bench_learner.add_arguments(parser)
    argv = [
        "--replicas",
        "1,2",
        "--team-sizes",
        "1,3",
        "--envs-per-group",
        "2",
        "--horizon",
        "4",
        "--minibatch",
        "64",
        "--epochs",
        "1",
        "--demo-buffer",
        "256",
    ]
    with pytest.raises(SystemExit, match="--rounds must be an integer >= 1, got 0"):
        bench_learner.run(parser.parse_args([*argv, "--rounds", "0"]))
    assert bench_learner.run(parser.parse_args([*argv, "--rounds", "2"])) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert re.fullmatch(
        r"learner scaling: 2 replicas \d+\.\d\d x one; fraction of peak \d+\.\d\d \(by CPU seconds \d+\.\d\d\)",
        lines[-1],
    ), lines[-1]
    assert re.fullmatch(r"scaling of 2 replicas in each round: \d+\.\d\d, \d+\.\d\d", lines[-2]), lines[-2]
    rows = [ln.split() for ln in lines if re.match(r"\s+[12]\s+32\s", ln)]
    # Both group sizes update the same 32 samples: round 1, round 2, then the medians.
    assert [r[0] for r in rows] == ["1", "2"] * 3
    for k in ("1", "2"):  # the GFLOP of K's timed update, counted in round 1, shown on each of its rows
        gflop = {r[5] for r in rows if r[0] == k}
        assert len(gflop) == 1 and float(gflop.pop()) > 0
    peak = float(next(re.search(r": (\d+\.\d) GFLOP/s", ln).group(1) for ln in lines if "matmul peak" in ln))
    for r in rows:  # cpu frac = GFLOP / the busiest replica's cpu s / (K x the one-thread peak)
        gflop, cpu_s, K = float(r[5]), float(r[8]), int(r[0])
        # the bounds the printed (rounded) figures allow
        low = (gflop - 0.05) / (cpu_s + 0.005) / (K * (peak + 0.05))
        high = (gflop + 0.05) / max(cpu_s - 0.005, 1e-9) / (K * (peak - 0.05))
        assert low - 0.005 <= float(r[7]) <= high + 0.005, (r, peak)


def test_shard_sizes_contiguous_balanced_and_refusing_empty_replicas():
    from services.update.learner_group import shard_sizes

    assert shard_sizes([12, 36, 24, 48], 2) == [3, 1]  # 72 | 48: the cut nearest half of 120
    assert shard_sizes([10, 10, 10, 10], 2) == [2, 2]
    assert shard_sizes([1, 1, 100], 3) == [1, 1, 1]  # every replica gets an item
    assert sum(shard_sizes([5] * 7, 3)) == 7
    with pytest.raises(ValueError, match="2 items for 3 replicas"):
        shard_sizes([4, 4], 3)
