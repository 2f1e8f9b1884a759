"""Discriminators and the style reward (spec 6)."""

from __future__ import annotations

import math

import numpy as np
import torch

from teamhoi.motion.amp import ARM_MASK_INDICES
from teamhoi.nn.discriminator import (
    DiscriminatorPair,
    blend_style_rewards,
    far_from_table,
    style_blend,
    style_reward_from_logits,
)

torch.set_num_threads(1)


def test_paper_sized_discriminators():
    d = DiscriminatorPair()
    for disc in (d.full, d.masked):
        widths = [(m.in_features, m.out_features) for m in disc.modules() if isinstance(m, torch.nn.Linear)]
        assert widths == [(625, 1024), (1024, 512), (512, 1)]
    assert d.full.normalizer is not d.masked.normalizer


def test_style_reward_formula():
    logits = torch.tensor([0.0, 2.0, -3.0, 50.0])
    r = style_reward_from_logits(logits, 2.0)
    expect = [-math.log(max(1 - 1 / (1 + math.exp(-l)), 1e-4)) * 2 for l in logits.tolist()]
    np.testing.assert_allclose(r.numpy(), expect, rtol=1e-5)
    assert abs(float(r[3]) - (-math.log(1e-4) * 2)) < 1e-4  # the floor


def test_style_blend_and_mix():
    d = torch.tensor([[0.0] * 5, [5.0] * 5, [1.0] * 5, [0.5, 0.8, 1.0, 1.2, 3.0]])
    b = style_blend(d)
    expect = [np.mean([1 / (1 + math.exp(-15 * (1.0 - x))) for x in row]) for row in d.tolist()]
    np.testing.assert_allclose(b.numpy(), expect, rtol=1e-6)
    assert b[0] > 0.999 and b[1] < 1e-6 and abs(float(b[2]) - 0.5) < 1e-6
    r_full, r_masked = torch.tensor([1.0, 1.0, 1.0, 1.0]), torch.tensor([3.0, 3.0, 3.0, 3.0])
    r = blend_style_rewards(r_full, r_masked, b)
    np.testing.assert_allclose(r.numpy(), (1 - b.numpy()) * 1.0 + b.numpy() * 3.0, rtol=1e-6)
    assert far_from_table(d).tolist() == [False, True, False, False]


def test_masked_discriminator_ignores_arm_entries():
    torch.manual_seed(0)
    d = DiscriminatorPair(hidden=(32, 16))
    x = torch.randn(6, 625)
    y = x.clone()
    cols = np.concatenate([ARM_MASK_INDICES + 125 * k for k in range(5)])
    y[:, cols] += 10.0
    lf_x, lm_x = d.logits(x)
    lf_y, lm_y = d.logits(y)
    torch.testing.assert_close(lm_x, lm_y, rtol=0, atol=0)
    assert (lf_x - lf_y).abs().max() > 1e-4  # D_full does see the arms


def test_style_reward_terms_consistent():
    torch.manual_seed(1)
    d = DiscriminatorPair(hidden=(32, 16))
    x, dist = torch.randn(5, 625), torch.rand(5, 5) * 2
    t = d.style_reward_terms(x, dist)
    lf, lm = d.logits(x)
    torch.testing.assert_close(t.r_full, style_reward_from_logits(lf))
    torch.testing.assert_close(t.r_masked, style_reward_from_logits(lm))
    torch.testing.assert_close(d.style_reward(x, dist), (1 - t.blend) * t.r_full + t.blend * t.r_masked)
