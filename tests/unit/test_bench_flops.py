"""FLOP counting and the matmul peak of `teamhoi bench learner` (teamhoi.commands.bench_flops)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from teamhoi.commands.bench_flops import (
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
