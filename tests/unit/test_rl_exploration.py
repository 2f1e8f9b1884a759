"""The sampler's exploration-noise models (teamhoi.rl.exploration): which model a config
picks, and that the default one draws exactly the noise the policy would draw itself."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from teamhoi.config import load_config
from teamhoi.nn.actor_critic import ActorCritic, NetworkConfig, flatten_agent_obs
from teamhoi.rl.exploration import IndependentNoise, TeamCorrelatedNoise, exploration_noise, team_correlated_noise

torch.set_num_threads(1)


def test_the_config_picks_the_model():
    assert exploration_noise(load_config("smoke").shaping) == IndependentNoise()
    mover = exploration_noise(load_config("mover_formation").shaping)
    assert mover == TeamCorrelatedNoise(0.8, "table", (2,))
    heading = exploration_noise(
        load_config(
            "mover_formation", overrides=["shaping.team_noise_frame=heading", "shaping.team_noise_team_sizes=null"]
        ).shaping
    )
    assert heading == TeamCorrelatedNoise(0.8, "heading", None)
    with pytest.raises(ValueError, match="team_noise_frame"):
        TeamCorrelatedNoise(0.5, "world")
    with pytest.raises(ValueError, match="team_noise_correlation"):
        TeamCorrelatedNoise(1.5)


def _model_and_input(rows_per_env=3, envs=2, P=12, A=4):
    torch.manual_seed(0)
    m = ActorCritic(
        NetworkConfig(
            proprio_dim=P,
            action_dim=A,
            tokenizer_hidden=(16,),
            head_hidden=(32,),
            ffn_dim=32,
            log_std=-1.0,
            init="torch",
            tokenizer_final_relu=False,
            obs_norm_parts=["proprio"],
        )
    ).eval()
    rng = np.random.default_rng(0)
    n = rows_per_env
    inp = flatten_agent_obs(
        rng.normal(size=(envs, n, P)),
        rng.normal(size=(envs, n, 201)),
        rng.normal(size=(envs, n, 3)),
        rng.normal(size=(envs, n, n - 1, 9)),
    )
    return m, inp


def test_independent_noise_is_the_policy_own_draw():
    """Drawing eps through IndependentNoise and handing it to act() gives the very actions
    act() draws from the same generator by itself: the default model changes no number."""
    m, inp = _model_and_input()
    own = m.act(inp, generator=torch.Generator().manual_seed(7))
    g = torch.Generator().manual_seed(7)
    eps = IndependentNoise().sample(inp, [(2, 3)], 4, g)
    given = m.act(inp, noise=eps)
    assert torch.equal(own.actions, given.actions) and torch.equal(own.log_probs, given.log_probs)


def test_team_correlated_model_is_the_function_with_the_table_vector():
    m, inp = _model_and_input()
    model = TeamCorrelatedNoise(0.8, "table", (3,))
    a = model.sample(inp, [(2, 3)], 4, torch.Generator().manual_seed(3))
    b = team_correlated_noise(
        [(2, 3)], 4, 0.8, torch.Generator().manual_seed(3), inward=inp.object[:, :2], team_sizes=[3]
    )
    assert torch.equal(a, b)
    # another team size listed: the same draws, no team component
    c = TeamCorrelatedNoise(0.8, "table", (2,)).sample(inp, [(2, 3)], 4, torch.Generator().manual_seed(3))
    assert not torch.equal(a, c)
