"""GAE and advantage normalisation (spec 8)."""

from __future__ import annotations

import numpy as np
import torch

from teamhoi.rl.advantages import compute_gae, normalize_advantages, normalize_global, normalize_per_team_size


def test_gae_hand_computed():
    g, lam = 0.9, 0.5
    r = np.array([1.0, 2.0, 3.0])[:, None]
    v = np.array([0.5, 1.0, 1.5])[:, None]
    d = np.array([False, True, False])[:, None]
    boot = np.array([2.0])
    adv, ret = compute_gae(r, v, d, boot, g, lam)
    d2 = 3.0 + g * 2.0 - 1.5  # t=2 bootstraps
    d1 = 2.0 - 1.0  # t=1 ends the episode
    d0 = 1.0 + g * 1.0 - 0.5
    a2, a1 = d2, d1
    a0 = d0 + g * lam * a1
    np.testing.assert_allclose(adv[:, 0], [a0, a1, a2], rtol=1e-6)
    np.testing.assert_allclose(ret[:, 0], [a0 + 0.5, a1 + 1.0, a2 + 1.5], rtol=1e-6)


def test_gae_env_dones_broadcast_over_agents():
    rng = np.random.default_rng(0)
    r, v = rng.normal(size=(5, 2, 3)), rng.normal(size=(5, 2, 3))
    dones = rng.random((5, 2)) < 0.4
    boot = rng.normal(size=(2, 3))
    adv, _ = compute_gae(r, v, dones, boot)
    for e in range(2):
        for i in range(3):
            a1, _ = compute_gae(r[:, e, i], v[:, e, i], dones[:, e], boot[e, i])
            np.testing.assert_allclose(adv[:, e, i], a1, rtol=1e-6)


def test_per_team_size_normalisation_formula():
    adv = torch.tensor([1.0, 2.0, 3.0, 10.0, 20.0, 40.0, 5.0])
    n = torch.tensor([2, 2, 2, 4, 4, 4, 3])
    out = normalize_per_team_size(adv, n)
    for k in (2, 4):
        a = adv[n == k]
        expect = (a - a.mean()) / (a.std() + 1e-8)
        torch.testing.assert_close(out[n == k], expect)
    assert float(out[n == 3]) == 0.0  # a one-sample group has std 0 -> (A - mean) / 1e-8 = 0
    # mixing team sizes in one global normalisation gives a different answer
    glob = normalize_global(adv)
    assert (glob - out).abs().max() > 0.5
    torch.testing.assert_close(glob, (adv - adv.mean()) / (adv.std() + 1e-8))
    torch.testing.assert_close(normalize_advantages(adv, n, "team_size"), out)
    torch.testing.assert_close(normalize_advantages(adv, n, "none"), adv)
