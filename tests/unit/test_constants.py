"""teamhoi.constants is the one copy of the method's shared constants: the modules that use
them agree with it."""

from __future__ import annotations

import pytest

from teamhoi import constants as K


@pytest.mark.parametrize("name", K.BODY_KINDS)
def test_a_body_kind_says_what_its_simulation_does(name):
    """Each entry of the body registry against the body built in MuJoCo: actuators per agent,
    proprioception width, AMP windows, the mirror map and the export's skeleton arrays."""
    from teamhoi.nn.mirror import ObservationMirror
    from teamhoi.sim.bodies import body_class
    from teamhoi.task.env import CarryEnv, EnvConfig

    kind = K.body_kind(name)
    env = CarryEnv(EnvConfig(team_size=2, table="square", stage="stage1", num_envs=1, body=name))
    s = env.reset()
    assert env.model.nu == 2 * kind.action_dim  # the compiled scene's actuators, two agents
    assert s.obs.proprio.shape[-1] == kind.proprio_dim == env.obs_dims.proprio
    assert (s.amp_window is not None) == kind.has_amp
    assert bool(body_class(name).scene_names()) == kind.skeleton
    if kind.mirror:
        ObservationMirror(name, kind.proprio_dim, kind.action_dim)
    else:
        with pytest.raises(ValueError, match="mirror symmetry"):
            ObservationMirror(name, kind.proprio_dim, kind.action_dim)
    with pytest.raises(ValueError, match=r"body must be one of \('humanoid', 'mover'\), got 'robot'"):
        K.body_kind("robot")


def test_stages_and_goal_multipliers():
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
