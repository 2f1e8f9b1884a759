"""The network's one schema (teamhoi.nn.network_config): the run config's `network` section is
the actor-critic's NetworkConfig, the run-derived fields come from one builder, and the form
stored in checkpoints and policy.json is read as it has always been written."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from teamhoi.config import TrainConfig, load_config
from teamhoi.nn.actor_critic import ActorCritic
from teamhoi.nn.network_config import STORED_DEFAULTS, NetworkConfig
from teamhoi.rl.rollout import network_config
from teamhoi.schema import ConfigError

torch.set_num_threads(1)

# learner.network_config of a mover_formation checkpoint written before the schemas were
# merged (tuples, the mirror named by its body), exactly as torch.load returns it.
OLD_MOVER = {
    "proprio_dim": 10,
    "action_dim": 4,
    "architecture": "teamhoi",
    "teammate_padding": "mask",
    "max_team_size": 8,
    "token_dim": 32,
    "tokenizer_hidden": (64,),
    "num_layers": 2,
    "heads": 2,
    "ffn_dim": 64,
    "head_hidden": (128, 128),
    "log_std": -1.0,
    "goal_multiplier": 0.0,
    "obs_norm_parts": ("proprio", "object", "goal", "teammates"),
    "obs_norm_clip": 5.0,
    "value_norm": True,
    "value_norm_clip": None,
    "tokenizer_final_relu": False,
    "init": "torch",
    "mirror_symmetry": "mover",
}


def test_the_run_configs_network_section_is_the_networks_config():
    assert TrainConfig.__dataclass_fields__["network"].default_factory is NetworkConfig
    section = load_config("stage1").network
    assert isinstance(section, NetworkConfig) and section.proprio_dim is None  # derived: not known yet
    keys = set(load_config("stage1").to_dict()["network"])
    derived = {f.name for f in dataclasses.fields(NetworkConfig) if f.metadata.get("derived")}
    # mirror_symmetry: not in the spec, so the run config's key is shaping.mirror_symmetry
    assert derived == {
        "proprio_dim",
        "action_dim",
        "goal_multiplier",
        "value_norm",
        "value_norm_clip",
        "mirror_symmetry",
    }
    assert not keys & derived and keys | derived == {f.name for f in dataclasses.fields(NetworkConfig)}


def test_the_builder_sets_the_run_derived_fields():
    cfg = load_config("stage1", overrides=["ppo.value_norm_clip=3.0"])
    net = network_config(cfg, 223, 28)
    assert (net.proprio_dim, net.action_dim, net.goal_multiplier) == (223, 28, 0.0)  # stage 1: no goal (spec 9)
    assert (net.value_norm, net.value_norm_clip) == (True, 3.0)
    assert net.obs_norm_parts == ["proprio", "object", "goal"]
    assert (
        dataclasses.replace(net, proprio_dim=None, action_dim=None, goal_multiplier=1.0, value_norm_clip=None)
        == cfg.network
    )  # every key straight from the section
    off = network_config(
        load_config("stage2", overrides=["ppo.obs_normalization=false", "ppo.value_normalization=false"]), 223, 28
    )
    assert (off.obs_norm_parts, off.value_norm, off.goal_multiplier) == ([], False, 1.0)
    with pytest.raises(ValueError, match="not run-level or derived.*allowed: \\['action_dim'"):
        NetworkConfig.from_config(cfg.network, token_dim=8)


def test_a_network_needs_the_bodys_dimensions():
    with pytest.raises(ValueError, match="proprio_dim / action_dim are None / None"):
        ActorCritic(load_config("smoke").network)


def test_section_errors_name_the_field_and_the_allowed_values():
    with pytest.raises(ConfigError, match="network.init: 'bad' is not allowed; allowed values: 'reference', 'torch'"):
        load_config("stage1", overrides=["network.init=bad"])
    with pytest.raises(ConfigError, match="config key 'network.proprio_dim' is not set in the run config"):
        load_config("stage1", overrides=["network.proprio_dim=5"])
    with pytest.raises(ConfigError, match="network.heads: 3 must divide network.token_dim=64"):
        NetworkConfig(heads=3)


def test_an_old_stored_config_loads_and_is_written_back_in_the_same_form():
    new = NetworkConfig.from_dict(OLD_MOVER)
    assert new.mirror_symmetry is True and new.tokenizer_hidden == [64]
    # The mover preset's network, built as a run builds it, is the stored one (stage 1: goal 0).
    assert new == network_config(load_config("mover_formation"), 10, 4)
    stored = new.to_dict()
    assert stored.keys() == OLD_MOVER.keys() and stored["mirror_symmetry"] == "mover"
    assert {k: tuple(v) if isinstance(v, list) else v for k, v in stored.items()} == OLD_MOVER
    assert NetworkConfig.from_dict(stored) == new
    assert NetworkConfig.from_dict({**OLD_MOVER, "mirror_symmetry": "none"}).mirror_symmetry is False


def test_a_stored_config_without_the_later_fields_gets_the_values_of_its_time():
    """Fields added after a checkpoint was written take the defaults the network had then,
    not today's method defaults."""
    early = {
        k: v
        for k, v in OLD_MOVER.items()
        if k not in ("tokenizer_final_relu", "init", "mirror_symmetry", "obs_norm_parts")
    }
    got = NetworkConfig.from_dict(early)
    assert (got.tokenizer_final_relu, got.init, got.mirror_symmetry, got.obs_norm_parts) == (
        False,
        "torch",
        False,
        ["proprio"],
    )
    assert NetworkConfig.from_dict({}).proprio_dim == STORED_DEFAULTS["proprio_dim"] == 223
    with pytest.raises(ValueError, match="unknown field\\(s\\) \\['width'\\]"):
        NetworkConfig.from_dict({**OLD_MOVER, "width": 3})


def test_a_learner_state_with_the_old_form_loads():
    from teamhoi.rl.ppo import PPOConfig, PPOLearner

    torch.manual_seed(0)
    net = NetworkConfig.from_dict(OLD_MOVER)
    learner = PPOLearner(net, PPOConfig(minibatch_size=64, epochs=1))
    state = learner.state_dict()
    assert state["network_config"]["mirror_symmetry"] == "mover"
    fresh = PPOLearner(NetworkConfig.from_dict(OLD_MOVER), PPOConfig(minibatch_size=64, epochs=1))
    fresh.load_state_dict({**state, "network_config": dict(OLD_MOVER)})
    for k, v in learner.model.state_dict().items():
        assert torch.equal(v, fresh.model.state_dict()[k]), k
    with pytest.raises(ValueError, match="network config differs.*token_dim"):
        fresh.load_state_dict({**state, "network_config": {**OLD_MOVER, "token_dim": 16}})
