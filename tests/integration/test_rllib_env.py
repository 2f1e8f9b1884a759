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
        for _t in range(5):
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
    with pytest.raises(ValueError, match="EnvConfig.table: 'desk' is not allowed; allowed values"):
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


# --------------------------------------------------------------------- issue 27: seeds, info keys, stock PPO


def _first_obs(env, **reset_kwargs) -> np.ndarray:
    obs, _ = env.reset(**reset_kwargs)
    return np.concatenate([obs[a] for a in sorted(obs)])


def test_every_env_runner_and_sub_environment_draws_its_own_episodes():
    """RLlib's MultiAgentEnvRunner hands its sub-environments one EnvContext (vector_index
    0) and seeds resets with config.seed + worker_index + i: every copy must still differ."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner

    cfg = (
        PPOConfig()
        .environment(TeamHOIMultiAgentEnv, env_config={"team_sizes": [2, 3], "body": "mover", "seed": 5})
        .multi_agent(policies={"shared"}, policy_mapping_fn=lambda aid, *a, **k: "shared")
        .env_runners(num_env_runners=2, num_envs_per_env_runner=3)
    )
    unseeded, seeded = {}, {}
    for worker in (1, 2):
        runner = MultiAgentEnvRunner(config=cfg, worker_index=worker)
        assert runner.num_envs == 3
        for i, sub in enumerate(runner.env.envs):
            env = sub.unwrapped
            assert (env.worker_index, env.vector_index) == (worker, 0)
            unseeded[(worker, i)] = _first_obs(env)
            # RLlib resets with 42 (its env check), or 7 + worker_index + i with .debugging(seed=7).
            seeded[(worker, i)] = _first_obs(env, seed=7 + worker + i)
            np.testing.assert_array_equal(_first_obs(env, seed=7 + worker + i), seeded[(worker, i)])
        runner.stop()
    for draws in (unseeded, seeded):
        keys = list(draws)
        for a in range(len(keys)):
            for b in range(a + 1, len(keys)):
                x, y = draws[keys[a]], draws[keys[b]]
                same = x.shape == y.shape and np.allclose(x, y)
                assert not same, f"copies {keys[a]} and {keys[b]} drew the same reset"


def test_infos_carry_the_documented_keys():
    from teamhoi.integrations import rllib_env

    env = TeamHOIMultiAgentEnv({"team_sizes": [2], "body": "mover", "episode_length": 3})
    _, infos = env.reset(seed=0)
    documented = rllib_env.__doc__.split("Infos per agent", 1)[1].split("Config keys", 1)[0]  # what the docstring names
    for key in (rllib_env.INFO_D_NP, rllib_env.INFO_TEAM_SIZE, rllib_env.INFO_EPISODE_METRICS):
        assert f'"{key}"' in documented, key
    assert all(set(infos[a]) == {"d_np", "team_size"} for a in env.agents)
    for _step in range(3):
        _, _, _, trunc, infos = env.step({a: env.action_spaces[a].sample() for a in env.agents})
    for a in env.agents:
        assert set(infos[a]) == {"d_np", "team_size", "episode_metrics"}
        assert infos[a]["team_size"] == 2 and infos[a]["d_np"] >= 0.0
    assert trunc["__all__"]


@pytest.fixture(scope="module")
def ray_one_cpu():
    import ray
    import torch

    torch.set_num_threads(1)  # a shared 2-core machine: one thread per process
    ray.init(num_cpus=1, include_dashboard=False, logging_level="WARNING")
    yield
    ray.shutdown()


def _mover_ppo_config():
    from ray.rllib.algorithms.ppo import PPOConfig

    return (
        PPOConfig()
        .environment(
            TeamHOIMultiAgentEnv,
            env_config={"team_sizes": [2, 3], "body": "mover", "stage": "stage1", "episode_length": 50},
        )
        .env_runners(num_env_runners=0, num_envs_per_env_runner=2, rollout_fragment_length=50)
        .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, episode, **kwargs: "shared")
        .training(train_batch_size_per_learner=200, minibatch_size=100, num_epochs=2, lr=3e-4)
    )


def _train(config, iterations: int):
    import torch

    algo = config.build_algo()
    try:
        before = {k: v.clone() for k, v in algo.get_module("shared").state_dict().items()}
        for _ in range(iterations):
            result = algo.train()
        after = algo.get_module("shared").state_dict()
    finally:
        algo.stop()
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    return result, changed


def test_stock_ppo_trains_the_wrapper_for_two_iterations_on_movers(ray_one_cpu):
    """The docs/rllib.md recipe (stock PPO, default RLModule, one shared policy), small."""
    result, changed = _train(_mover_ppo_config(), 2)
    assert result["training_iteration"] == 2
    assert result["env_runners"]["num_env_steps_sampled_lifetime"] >= 400
    assert np.isfinite(float(result["learners"]["shared"]["total_loss"]))
    assert changed, "PPO updated no weight"


def test_ppo_trains_the_project_actor_critic_as_an_rl_module(ray_one_cpu):
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    from teamhoi.integrations.rllib_module import TeamHOIActorCriticModule, model_config_for
    from teamhoi.nn.actor_critic import NetworkConfig

    net = NetworkConfig(
        proprio_dim=10,
        action_dim=4,
        tokenizer_hidden=(32,),
        ffn_dim=32,
        num_layers=2,
        head_hidden=(32,),
        max_team_size=3,
        init="torch",
        tokenizer_final_relu=False,
        obs_norm_parts=["proprio"],
    )
    spec = RLModuleSpec(module_class=TeamHOIActorCriticModule, model_config=model_config_for(net, 3))
    config = _mover_ppo_config().rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={"shared": spec}))
    result, changed = _train(config, 1)
    assert np.isfinite(float(result["learners"]["shared"]["vf_loss"]))
    assert any(k.startswith("net.actor.") for k in changed) and any(k.startswith("net.critic.") for k in changed)
    assert not any("normalizer" in k for k in changed), "RLlib's learner does not update ActorCritic's normalisers"
