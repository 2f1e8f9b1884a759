"""`teamhoi bench rllib` on tiny sizes (real Ray actors, real RLlib MultiAgentEnvRunners), and
the RLModule wrapper of this project's actor-critic reading the wrapper's observations."""

from __future__ import annotations

import re

import numpy as np
import pytest

pytest.importorskip("ray.rllib")


def test_rllib_module_runs_the_project_network_on_the_wrapper_observations():
    """ActorCritic through the RLModule on the flat observations == ActorCritic on the env's
    structured observations (the layout is split back correctly, the mask included)."""
    import gymnasium as gym
    import torch
    from ray.rllib.core.columns import Columns

    from teamhoi.integrations.rllib_env import TeamHOIMultiAgentEnv, flatten_agent_obs
    from teamhoi.integrations.rllib_module import TeamHOIActorCriticModule, model_config_for
    from teamhoi.nn.actor_critic import NetworkConfig, pack_observations
    from teamhoi.task.env import CarryEnv, EnvConfig

    env = TeamHOIMultiAgentEnv({"team_sizes": [2], "max_team_size": 4, "body": "mover"})  # its spaces
    net_cfg = NetworkConfig(
        proprio_dim=10,
        action_dim=4,
        tokenizer_hidden=(32,),
        ffn_dim=32,
        num_layers=2,
        head_hidden=(32,),
        max_team_size=4,
        teammate_padding="mask",
        init="torch",
        tokenizer_final_relu=False,
        obs_norm_parts=["proprio"],
    )
    space = env.observation_spaces["agent_0"]
    module = TeamHOIActorCriticModule(
        observation_space=space,
        action_space=env.action_spaces["agent_0"],
        inference_only=False,
        model_config=model_config_for(net_cfg, 4, True),
    )
    carry = CarryEnv(
        EnvConfig(team_size=2, table="round", stage="stage2", num_envs=1, body="mover", seed=4, auto_reset=False)
    )
    structured = carry.reset().obs
    flat = torch.as_tensor(flatten_agent_obs(structured, 4))  # 2 teammate slots of padding
    with torch.no_grad():
        out = module.forward_exploration({Columns.OBS: flat})
        packed = pack_observations([structured])  # 1 real teammate, no padding
        want_mean, want_v = module.net.actor_mean(packed), module.net.value(packed)
        values = module.compute_values({Columns.OBS: flat})
    dist = out[Columns.ACTION_DIST_INPUTS]
    assert dist.shape == (2, 8)
    torch.testing.assert_close(dist[:, :4], want_mean)
    torch.testing.assert_close(dist[:, 4:], torch.full_like(want_mean, -2.9))
    torch.testing.assert_close(out[Columns.VF_PREDS], want_v)
    torch.testing.assert_close(values, want_v)
    with pytest.raises(ValueError, match="does not match the wrapper layout"):
        TeamHOIActorCriticModule(
            observation_space=gym.spaces.Box(-1, 1, (space.shape[0] + 1,), np.float32),
            action_space=env.action_spaces["agent_0"],
            model_config=model_config_for(net_cfg, 4),
        )


def test_bench_rllib_tiny_prints_both_rates(capsys):
    from teamhoi.cli import main

    code = main(
        [
            "bench",
            "rllib",
            "--team-sizes",
            "2",
            "--num-workers",
            "1",
            "--num-envs",
            "2",
            "--steps",
            "4",
            "--repeats",
            "1",
            "--body",
            "mover",
            "--preset",
            "mover_formation",
        ]
    )
    assert code == 0
    lines = capsys.readouterr().out.strip().splitlines()
    m = re.fullmatch(r"rllib: ours (\S+) agent-steps/s, rllib (\S+), ratio (\S+)", lines[-1])
    assert m, lines[-1]
    ours, rllib, ratio = (float(x) for x in m.groups())
    assert ours > 0 and rllib > 0
    assert ratio == pytest.approx(ours / rllib, rel=2e-3)
    row = next(line for line in lines if line.split()[:1] == ["2"])  # the n = 2 row of the table
    assert float(row.split()[1]) == pytest.approx(ours, rel=1e-3)
    assert any("the same network and weights" in line for line in lines)
