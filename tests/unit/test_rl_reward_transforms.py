"""The one place the PPO reward is made (teamhoi.rl.reward_transforms): task / style weighting
(spec 5) and the time-limit bootstrap."""

from __future__ import annotations

import numpy as np

from teamhoi.config import load_config
from teamhoi.rl.reward_transforms import RewardTransform


def test_weights_and_bootstrap():
    t = RewardTransform(task_weight=0.5, style_weight=0.5, gamma=0.9, bootstrap_truncated=True)
    task = np.array([[1.0, 0.0]], np.float32)
    style = np.array([[0.0, 2.0]], np.float32)
    np.testing.assert_allclose(t.combined(task, style, None), [[0.5, 1.0]])
    boot = np.array([[10.0, 0.0]], np.float32)  # the first env was cut by the time limit
    r = t.combined(task, style, boot)
    assert r.dtype == np.float32
    np.testing.assert_allclose(r, [[0.5 + 9.0, 1.0]])
    assert t.combined_mean(1.0, 2.0) == 1.5


def test_from_the_presets():
    assert RewardTransform.from_config(load_config("stage1").ppo) == RewardTransform(0.5, 0.5, 0.99, True)
    mover = RewardTransform.from_config(load_config("mover_formation").ppo)
    assert (mover.task_weight, mover.style_weight) == (1.0, 0.0)
    off = load_config("mover_formation", overrides=["ppo.bootstrap_truncated=false"]).ppo
    assert RewardTransform.from_config(off).bootstrap_truncated is False
