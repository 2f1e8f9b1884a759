"""envs.still_weight (r_still, not part of spec 5): off by default, validated, and applied by
the sampler to a real MuJoCo mover rollout's task reward and logs."""

from __future__ import annotations

import pytest

from teamhoi.config import ConfigError, load_config


def test_off_by_default_and_validated():
    assert load_config("mover_formation").envs.still_weight == 0.0
    assert load_config("stage1").envs.still_weight == 0.0
    with pytest.raises(ConfigError, match="still_weight"):
        load_config("mover_formation", overrides=["envs.still_weight=-1"])


@pytest.mark.parametrize("weight", [0.0, 0.5])
def test_sampler_adds_r_still_only_when_weighted(weight):
    from teamhoi.rl.rollout import Sampler

    cfg = load_config("mover_formation", overrides=[f"envs.still_weight={weight}", "envs.team_sizes=[2]",
                                                    "envs.team_size_share=null", "ppo.minibatch_size=64",
                                                    "envs.tables=[square]"])
    sampler = Sampler(cfg, num_envs=2, seed=0)
    assert all(env.weights.still == weight for env in sampler.envs)
    assert all(env.weights.form == 1.2 for env in sampler.envs)  # the preset's other weights are kept
    result = sampler.collect(horizon=4)
    assert ("reward/r_still" in result.metrics) == (weight > 0)
