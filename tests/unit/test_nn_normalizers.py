"""Running mean/std normalisers (spec 4, 6, 8)."""

from __future__ import annotations

import numpy as np
import torch

from teamhoi.nn.normalizers import ObservationNormalizer, RunningMeanStd


def test_incremental_merge_equals_full_batch():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=(1000, 4)) * np.array([1, 10, 0.1, 1e3])
    rms = RunningMeanStd(4)
    for piece in np.array_split(x, [1, 10, 300, 301, 999]):
        rms.update(torch.as_tensor(piece, dtype=torch.float32))
    x32 = x.astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(rms.mean.numpy(), x32.mean(0), rtol=1e-10)
    np.testing.assert_allclose(rms.var.numpy(), x32.var(0), rtol=1e-9)
    assert float(rms.count) == 1000 and rms.mean.dtype == torch.float64


def test_valid_mask_normalize_denormalize_and_state_dict():
    rms = RunningMeanStd(2, clip=None)
    x = torch.tensor([[1.0, 2.0], [3.0, 6.0], [1e6, 1e6]])
    rms.update(x, valid=torch.tensor([True, True, False]))
    np.testing.assert_allclose(rms.mean.numpy(), [2.0, 4.0])
    y = rms.normalize(x[:2])
    np.testing.assert_allclose(y.numpy(), [[-1, -1], [1, 1]], atol=1e-5)
    torch.testing.assert_close(rms.denormalize(y), x[:2])
    other = RunningMeanStd(2, clip=None)
    other.load_state_dict(rms.state_dict())
    torch.testing.assert_close(other.normalize(x), rms.normalize(x), rtol=0, atol=0)


def test_clip_and_default_identity():
    rms = RunningMeanStd(3, clip=5.0)
    x = torch.tensor([[1.0, -2.0, 100.0]])
    np.testing.assert_allclose(rms.normalize(x).numpy(), [[1.0, -2.0, 5.0]], rtol=1e-4)


def test_observation_normalizer_parts_and_padding():
    norm = ObservationNormalizer(5, parts=("proprio", "teammates"))
    tm = torch.randn(4, 3, 9) + 7.0
    mask = torch.tensor([[1, 1, 0], [1, 0, 0], [0, 0, 0], [1, 1, 1]], dtype=torch.bool)
    tm[~mask] = 0.0
    p, o, g = torch.randn(4, 5), torch.randn(4, 201) + 9, torch.randn(4, 3)
    norm.update(p, o, g, tm, mask)
    np.testing.assert_allclose(norm.norms["teammates"].mean.numpy(), tm[mask].double().mean(0).numpy(), rtol=1e-6)
    p2, o2, g2, tm2 = norm.normalize(p, o, g, tm, mask)
    assert torch.equal(o2, o) and torch.equal(g2, g)  # parts not listed pass through
    assert torch.all(tm2[~mask] == 0)  # padded slots stay exactly zero
