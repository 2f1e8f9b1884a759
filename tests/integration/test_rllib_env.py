"""The RLlib MultiAgentEnv wrapper passes RLlib's own environment check (ray 2.60:
ray.rllib.utils.pre_checks.env.check_multiagent_environments, what MultiAgentEnvRunner
runs on every env it creates) and keeps its spaces across variable team sizes."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("ray.rllib")

from ray.rllib.utils.pre_checks.env import check_multiagent_environments  # noqa: E402

from teamhoi.integrations.rllib_env import TeamHOIMultiAgentEnv  # noqa: E402


@pytest.mark.parametrize("body", ["mover", "humanoid"])
def test_rllib_check_passes(body):
    """RLlib's check really runs on the env (it returns early, with only a warning, on an env
    without the MultiAgentEnv base attributes) and what it sees fits the declared spaces."""
    env = TeamHOIMultiAgentEnv({"team_sizes": [1, 2, 3], "body": body, "stage": "stage2", "seed": 0})
    assert all(hasattr(env, a) for a in ("observation_space", "action_space", "_agent_ids"))
    seen = {"reset": [], "step": []}
    reset, step = env.reset, env.step

    def counted_reset(**kw):
        out = reset(**kw)
        seen["reset"].append(out[0])
        return out

    def counted_step(actions):
        out = step(actions)
        seen["step"].append((actions, out[0]))
        return out

    env.reset, env.step = counted_reset, counted_step
    check_multiagent_environments(env)  # raises ValueError on a violation
    assert len(seen["reset"]) == 1 and len(seen["step"]) == 1, "the check did not exercise the env"
    (obs,), ((actions, next_obs),) = seen["reset"], seen["step"]
    assert set(obs) == set(actions) and set(obs) <= set(env.possible_agents) and obs
    for a in obs:
        assert env.observation_spaces[a].contains(obs[a]) and env.action_spaces[a].contains(actions[a])
    assert all(env.observation_spaces[a].contains(o) for a, o in next_obs.items())


def test_variable_team_sizes_padding_and_episode_end():
    env = TeamHOIMultiAgentEnv({"team_sizes": [1, 2, 4], "body": "mover", "episode_length": 5, "seed": 3})
    assert env.possible_agents == [f"agent_{i}" for i in range(4)]
    seen = set()
    for ep in range(8):
        obs, infos = env.reset(seed=ep)
        n = len(env.agents)
        seen.add(n)
        assert set(obs) == set(env.agents) == {f"agent_{i}" for i in range(n)}
        for a, o in obs.items():
            assert env.observation_spaces[a].contains(o)
            count, mask = o[-1], o[-1 - 3 : -1]
            assert count == pytest.approx(n / 4)
            np.testing.assert_array_equal(mask, [1.0] * (n - 1) + [0.0] * (4 - n))
        for t in range(5):
            actions = {a: env.action_spaces[a].sample() for a in env.agents}
            obs, rew, term, trunc, infos = env.step(actions)
            assert set(rew) == set(env.agents) and all(isinstance(r, float) for r in rew.values())
            assert all(env.observation_spaces[a].contains(o) for a, o in obs.items())
        assert trunc["__all__"] and not term["__all__"]
        assert "episode_metrics" in infos["agent_0"]
        with pytest.raises(RuntimeError, match="call reset"):
            env.step({a: env.action_spaces[a].sample() for a in env.agents})
    assert len(seen) >= 2, "team size is sampled per episode"


def test_seeded_reset_is_reproducible_and_bad_config_rejected():
    a = TeamHOIMultiAgentEnv({"team_sizes": [2, 3], "body": "mover"})
    b = TeamHOIMultiAgentEnv({"team_sizes": [2, 3], "body": "mover"})
    oa, _ = a.reset(seed=11)
    ob, _ = b.reset(seed=11)
    assert oa.keys() == ob.keys()
    for k in oa:
        np.testing.assert_array_equal(oa[k], ob[k])
    with pytest.raises(ValueError, match="unknown config keys"):
        TeamHOIMultiAgentEnv({"team_size": 3})
    with pytest.raises(ValueError, match="EnvConfig.table must be one of"):
        TeamHOIMultiAgentEnv({"table": "desk"})


def test_rllib_multi_agent_env_runner_samples_episodes():
    """RLlib's own MultiAgentEnvRunner (new API stack) builds the env, runs its check and
    samples variable-size episodes with one shared policy."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner

    cfg = (
        PPOConfig()
        .environment(TeamHOIMultiAgentEnv, env_config={"team_sizes": [2, 3], "body": "mover", "episode_length": 20})
        .multi_agent(policies={"shared"}, policy_mapping_fn=lambda aid, *a, **k: "shared")
        .env_runners(num_env_runners=0, rollout_fragment_length=16)
    )
    runner = MultiAgentEnvRunner(config=cfg)
    episodes = runner.sample(num_timesteps=64, random_actions=True)
    assert sum(e.env_steps() for e in episodes) >= 64
    assert all(set(e.agent_ids) <= {"agent_0", "agent_1", "agent_2"} for e in episodes)
