"""This project's actor-critic as an RLlib RLModule (imported on demand: needs ray[rllib]).

`TeamHOIActorCriticModule` runs `teamhoi.nn.actor_critic.ActorCritic` (spec 7: separate
actor and critic transformers over proprio, object, goal and teammate tokens) on the flat
observations of `teamhoi.integrations.rllib_env.TeamHOIMultiAgentEnv`, whose layout it
splits back into the network's inputs:

    [ proprio (P) | object (201) | goal (3) | teammates ((N-1) x 9) | mask (N-1) | count (1) ]

(the count is not a network input: the network sees the team through its teammate tokens).

Outputs: ACTION_DIST_INPUTS = [mean (A) | log_std (A)] for RLlib's TorchDiagGaussian (the
default distribution of a Box action space), with the network's fixed log-std (spec 7);
`compute_values` (ValueFunctionAPI, what RLlib's PPO learner calls) returns the critic's
value in reward units.

model_config keys (RLModuleSpec.model_config, a dict):
- "network": a NetworkConfig as its stored dict (`NetworkConfig(...).to_dict()`, e.g. of
  `teamhoi.rl.rollout.network_config(cfg, proprio_dim, action_dim)`);
- "max_team_size": N of the environment's observation layout (its `max_team_size`);
- "values_at_sampling" (default False): also run the critic in the env runners'
  exploration forward and return VF_PREDS. RLlib's PPO does not need it (its learner
  recomputes values), but this project's sampler evaluates actor and critic at every step,
  so `teamhoi bench rllib` sets it to compare equal inference work.

The running observation and value normalisers of ActorCritic are updated by this project's
learner only; under RLlib they keep their initial state (identity), which is a different
input scaling from a TeamHOI-trained policy. Load TeamHOI weights into `module.net` with
`load_inference_state_dict` to act with a trained policy.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.apis.value_function_api import ValueFunctionAPI
from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
from ray.rllib.core.rl_module.torch import TorchRLModule

from teamhoi.nn.actor_critic import ActorCritic, NetworkConfig, PolicyInput

MODEL_CONFIG_KEYS = ("network", "max_team_size", "values_at_sampling")
OBJECT_DIM, GOAL_DIM, TEAMMATE_DIM = 201, 3, 9


def model_config_for(network: NetworkConfig, max_team_size: int, values_at_sampling: bool = False) -> dict[str, Any]:
    """The model_config of this module for a NetworkConfig and an env's max_team_size."""
    return {
        "network": network.to_dict(),
        "max_team_size": int(max_team_size),
        "values_at_sampling": bool(values_at_sampling),
    }


class TeamHOIActorCriticModule(TorchRLModule, ValueFunctionAPI):
    """ActorCritic on the wrapper's flat observations (see the module docstring)."""

    def setup(self) -> None:
        mc = dict(self.model_config or {})
        # The algorithm merges its own defaults in (PPO: vf_share_layers); those are allowed.
        unknown = sorted(set(mc) - set(MODEL_CONFIG_KEYS) - {f.name for f in dataclasses.fields(DefaultModelConfig)})
        if unknown or "network" not in mc or "max_team_size" not in mc:
            raise ValueError(
                f"TeamHOIActorCriticModule: model_config needs 'network' and 'max_team_size' "
                f"(optional 'values_at_sampling'); unknown keys {unknown}"
            )
        self.net = ActorCritic(NetworkConfig.from_dict(dict(mc["network"])))
        self.values_at_sampling = bool(mc.get("values_at_sampling", False))
        N = int(mc["max_team_size"])
        P, A = self.net.cfg.proprio_dim, self.net.cfg.action_dim
        self.teammate_slots = N - 1
        cuts = [P, OBJECT_DIM, GOAL_DIM, (N - 1) * TEAMMATE_DIM, N - 1, 1]
        self.split_sizes = cuts
        expected = sum(cuts)
        obs_dim = int(self.observation_space.shape[0])
        if obs_dim != expected:
            raise ValueError(
                f"TeamHOIActorCriticModule: observation size {obs_dim} does not match the wrapper layout "
                f"of proprio_dim={P}, max_team_size={N} ({expected})"
            )
        if int(self.action_space.shape[0]) != A:
            raise ValueError(
                f"TeamHOIActorCriticModule: action size {self.action_space.shape[0]} != network action_dim {A}"
            )

    def policy_input(self, obs: torch.Tensor) -> PolicyInput:
        """Flat (B, D) observations -> the network's PolicyInput (teammate mask from the layout)."""
        proprio, obj, goal, tm, mask, _count = torch.split(obs.float(), self.split_sizes, dim=-1)
        B = obs.shape[0]
        return PolicyInput(proprio, obj, goal, tm.reshape(B, self.teammate_slots, TEAMMATE_DIM), mask > 0.5)

    def _dist_inputs(self, mean: torch.Tensor) -> torch.Tensor:
        return torch.cat([mean, torch.full_like(mean, self.net.log_std)], dim=-1)

    def _forward(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        mean = self.net.actor_mean(self.policy_input(batch[Columns.OBS]))
        return {Columns.ACTION_DIST_INPUTS: self._dist_inputs(mean)}

    def _forward_exploration(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        if not self.values_at_sampling:
            return self._forward(batch)
        mean, v_norm = self.net._heads(self.policy_input(batch[Columns.OBS]), actor=True, critic=True)
        return {
            Columns.ACTION_DIST_INPUTS: self._dist_inputs(mean),
            Columns.VF_PREDS: self.net.denormalize_value(v_norm),
        }

    def compute_values(self, batch: dict[str, Any], embeddings: Any = None) -> torch.Tensor:
        return self.net.value(self.policy_input(batch[Columns.OBS]))
