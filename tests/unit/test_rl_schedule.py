"""The schedule every annealed value uses (teamhoi.rl.schedule) and the learning rate built on it."""

from __future__ import annotations

import pytest

from teamhoi.rl.ppo import learning_rate_schedule
from teamhoi.rl.ppo_config import PPOConfig
from teamhoi.rl.schedule import Schedule


def test_constant_and_linear():
    assert Schedule(0.3).at(0.0) == Schedule(0.3).at(0.7) == 0.3
    lin = Schedule(2e-4, "linear", 0.1)
    assert lin.at(0.0) == 2e-4
    assert lin.at(0.5) == pytest.approx(1.1e-4)
    assert lin.at(1.0) == pytest.approx(2e-5)
    assert lin.at(3.0) == lin.at(1.0) and lin.at(-1.0) == lin.at(0.0)  # clamped


def test_bad_schedules_name_the_field():
    with pytest.raises(ValueError, match="Schedule.kind"):
        Schedule(1.0, "cosine")
    with pytest.raises(ValueError, match="final_fraction"):
        Schedule(1.0, "linear", 1.5)


def test_the_learning_rate_is_such_a_schedule():
    cfg = PPOConfig(learning_rate=2e-4, learning_rate_schedule="linear", learning_rate_final=0.1)
    assert learning_rate_schedule(cfg) == Schedule(2e-4, "linear", 0.1)
    assert learning_rate_schedule(PPOConfig(learning_rate=3e-4)).at(0.9) == 3e-4
