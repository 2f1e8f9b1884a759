"""teamhoi.constants is the one copy of the method's shared constants: the modules that use
them agree with it."""

from __future__ import annotations

import pytest

from teamhoi import constants as K


def test_bodies_stages_and_goal_multipliers():
    from teamhoi.sim.bodies import BODIES

    assert tuple(BODIES) == K.BODY_KINDS
    assert K.STAGES == tuple(K.EPISODE_LENGTH) == tuple(K.GOAL_MULTIPLIER)
    assert [K.goal_multiplier(s) for s in K.STAGES] == [0.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="stage must be one of"):
        K.goal_multiplier("stage3")


def test_observation_widths_are_what_the_environment_returns():
    from teamhoi.sim.humanoid import HUMANOID_PROPRIO_DIM
    from teamhoi.task.env import CarryEnv, EnvConfig

    assert HUMANOID_PROPRIO_DIM == K.HUMANOID_PROPRIO_DIM
    obs = CarryEnv(EnvConfig(team_size=3, table="square", stage="stage2", num_envs=1)).reset().obs
    assert obs.proprio.shape[-1] == K.HUMANOID_PROPRIO_DIM
    assert obs.object.shape[-1] == K.OBJECT_DIM and obs.goal.shape[-1] == K.GOAL_DIM
    assert obs.teammates.shape[-2:] == (2, K.TEAMMATE_DIM)
