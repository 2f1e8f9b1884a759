"""Running mean/std normalisers (spec 4, 6, 8)."""

from __future__ import annotations

import numpy as np
import pytest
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


def test_outlier_scores_judge_a_chunk_against_the_statistics():
    """ObservationNormalizer.outlier_scores (the learner service's poisoning guard): an honest
    chunk of the same distribution scores about 1, one placed far away scores its distance in
    floored standard deviations, and nothing is judged before the first update."""
    from teamhoi.nn.normalizers import ObservationNormalizer

    torch.manual_seed(0)
    norm = ObservationNormalizer(proprio_dim=4, parts=("proprio",))
    floors = {"proprio": torch.full((4,), 0.1)}
    assert norm.outlier_scores({"proprio": torch.randn(16, 4)}, floors) == {}  # no statistics yet
    z = torch.zeros(1, 0, 9)
    norm.update(
        torch.randn(4096, 4),
        torch.zeros(4096, 201),
        torch.zeros(4096, 3),
        z.expand(4096, 0, 9),
        torch.zeros(4096, 0, dtype=torch.bool),
    )
    honest = norm.outlier_scores({"proprio": torch.randn(64, 4)}, floors)["proprio"]
    assert 0.8 < honest < 1.5
    far = torch.randn(64, 4)
    far[:, 2] = 50.0
    assert norm.outlier_scores({"proprio": far}, floors)["proprio"] == pytest.approx(50.0 / (1 + 0.01) ** 0.5, rel=0.05)
    # a constant element: the floor, not its zero variance, is the scale of a deviation
    norm.norms["proprio"].var[1] = 0.0
    step = torch.randn(64, 4) * 0.01
    step[:, 1] = norm.norms["proprio"].mean[1] + 0.3
    assert norm.outlier_scores({"proprio": step}, floors)["proprio"] == pytest.approx(3.0, rel=0.05)
