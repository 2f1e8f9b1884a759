"""FLOP counting and the matmul peak of `teamhoi bench learner` (teamhoi.bench.flops)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from teamhoi.bench.flops import (
    GemmShape,
    counted_flops,
    fraction_of_peak,
    learner_gemm_shapes,
    matmul_peak,
)
from teamhoi.nn.actor_critic import NetworkConfig


def test_linear_forward_backward_flops():
    """Forward 2Bkm, weight gradient 2Bkm, no input gradient (the input needs none)."""
    B, k, m = 32, 24, 40
    lin = torch.nn.Linear(k, m)
    x = torch.randn(B, k)
    assert counted_flops(lambda: lin(x)) == 2 * B * k * m
    assert counted_flops(lambda: lin(x).sum().backward()) == 4 * B * k * m
    x.requires_grad_(True)
    assert counted_flops(lambda: lin(x).sum().backward()) == 6 * B * k * m


def test_cpu_attention_is_counted():
    """torch has no formula for the CPU flash-attention kernel; bench_flops adds it."""
    B, H, Lq, Lk, D = 3, 2, 4, 7, 32
    q, k, v = torch.randn(B, H, Lq, D), torch.randn(B, H, Lk, D), torch.randn(B, H, Lk, D)
    assert counted_flops(lambda: F.scaled_dot_product_attention(q, k, v)) == 4 * B * H * Lq * Lk * D


def test_peak_and_fraction():
    shapes = [GemmShape(64, 32, 48), GemmShape(48, 64, 32)]
    peak = matmul_peak(shapes, min_seconds=0.001)
    assert peak.flops_per_s > 0 and peak.best in shapes and set(peak.rates) == set(shapes)
    assert fraction_of_peak(2e9, 2.0, 4e9) == pytest.approx(0.25)
    with pytest.raises(ValueError, match="seconds"):
        fraction_of_peak(1.0, 0.0, 1.0)


def test_learner_gemm_shapes_cover_every_network():
    paper = NetworkConfig(proprio_dim=223, action_dim=28)  # only the shapes matter (spec 7 sizes)
    shapes = learner_gemm_shapes(paper, 128)
    assert GemmShape(128, 223, 256) in shapes  # self tokeniser, forward
    assert GemmShape(4 * 128, 64, 512) in shapes  # backbone feed-forward
    assert GemmShape(256, 128 * 7, 9) in shapes  # teammate tokeniser weight gradient
    assert GemmShape(2 * 128, 625, 1024) in shapes  # discriminator, forward
    assert not any(s.k == 625 for s in learner_gemm_shapes(paper, 128, disc_hidden=()))


def _tiny_discriminator(seed=0):
    import numpy as np

    from teamhoi.rl.amp import DiscriminatorLearner
    from teamhoi.rl.amp_config import AMPConfig

    def demo(count, rng):
        return rng.standard_normal((count, 625)).astype(np.float32)

    torch.manual_seed(seed)
    # the learner's settings of this test before AMPConfig was the one schema (epochs schedule,
    # grad-norm 1, torch's logit init)
    cfg = AMPConfig(
        hidden_sizes=[32, 16],
        minibatch_size=16,
        epochs=2,
        replay_size=200,
        demo_buffer_size=100,
        demo_refresh=8,
        seed=seed,
        schedule="epochs",
        max_grad_norm=1.0,
        full_min_samples=0,
        logit_init_scale=None,
    )
    return DiscriminatorLearner(cfg, demo, demo)


def _windows(n, seed):
    import numpy as np

    rng = np.random.default_rng(seed)
    return rng.standard_normal((n, 625)).astype(np.float32), rng.random(n) < 0.5


def test_flops_counted_on_a_repeat_of_the_timed_update():
    """The count repeats the timed update from its starting state: the same FLOPs and the same
    result, where one more update from the state after it (or a fresh learner's) differs in
    work: the discriminator's agent rows double once its replay holds windows (issue 27)."""
    from teamhoi.bench.flops import learner_snapshot, restore_learners

    x, far = _windows(40, 1)
    fresh = counted_flops(lambda: _tiny_discriminator().update(x, far))  # empty replay: current rows only
    disc = _tiny_discriminator()
    disc.update(*_windows(12, 2))  # warm-up: the replay now holds windows
    before = learner_snapshot(disc)
    stats = {}
    timed = counted_flops(lambda: stats.setdefault("timed", disc.update(x, far)))
    restore_learners([disc], before)
    repeat = counted_flops(lambda: stats.setdefault("repeat", disc.update(x, far)))
    assert repeat == timed
    assert stats["repeat"].loss_masked == stats["timed"].loss_masked  # the same update, not just the same shapes
    assert fresh < timed
    with pytest.raises(ValueError, match="2 saved states for 1 learners"):
        restore_learners([disc], before * 2)


def test_update_efficiency_counts_the_timed_update(make_chunks, net_cfg):
    """`update_efficiency(before=snapshot)` counts the PPO + discriminator update timed from
    that snapshot, not one more update after it."""
    import numpy as np

    from teamhoi.bench.flops import learner_snapshot, update_efficiency, update_flops
    from teamhoi.rl.ppo import PPOConfig, PPOLearner

    torch.manual_seed(0)
    ppo = PPOLearner(net_cfg(), PPOConfig(minibatch_size=16, epochs=1, minibatch_unit="agent_samples"))
    disc = _tiny_discriminator()
    chunks = make_chunks(ppo.model, team_sizes=(2,), T=4, E=3)
    rng = np.random.default_rng(3)
    for c in chunks:
        c.amp_windows = rng.standard_normal((*c.rewards.shape, 625)).astype(np.float32)
        c.np_dist_windows = np.abs(rng.normal(1.2, 0.8, size=(*c.rewards.shape, 5))).astype(np.float32)
    disc.update_from_chunks(chunks[:1])  # the replay holds windows from here on
    before = learner_snapshot(ppo, disc)
    timed = update_flops(ppo, disc, chunks)  # stands for the timed update
    eff = update_efficiency(ppo, disc, chunks, seconds=1.0, minibatch=16, before=before)
    assert eff.flops == timed and eff.fraction == pytest.approx(timed / eff.peak.flops_per_s)
