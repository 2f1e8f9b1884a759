"""Config presets, validation messages and YAML / command-line overrides (issue #4 part 4)."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

from teamhoi import config as C
from teamhoi.config import ConfigError, load_config
from teamhoi.schema import is_key


def _motions_present() -> bool:
    return all(
        (C.MOTIONS_DIR / n).exists()
        for n in ("far_table.yaml", "near_table.yaml", "far_table_stage1.yaml", "near_table_stage1.yaml")
    )


@pytest.mark.parametrize("name", sorted(C.PRESETS))
def test_every_preset_validates(name):
    cfg = C.PRESETS[name]()
    if cfg.amp.enabled and not _motions_present():
        pytest.skip("assets/motions/*.yaml not present yet (motion datasets)")
    cfg = load_config(name)
    assert cfg.preset == name


def test_stage_presets_follow_spec():
    s1, s2, ft = C.preset_stage1(), C.preset_stage2(), C.preset_finetune()
    assert s1.envs.team_sizes == [1, 2, 3, 4] and s1.envs.episode_length == 400
    assert s2.envs.team_sizes == [2, 3, 4] and s2.envs.episode_length == 600
    assert ft.envs.team_sizes == list(range(2, 9)) and ft.ppo.minibatch_size == 8192
    assert s1.amp.far_motions == "far_table_stage1.yaml" and s2.amp.far_motions == "far_table.yaml"
    for c in (s1, s2, ft):
        assert (c.ppo.horizon, c.ppo.gamma, c.ppo.gae_lambda, c.ppo.clip, c.ppo.epochs) == (32, 0.99, 0.95, 0.2, 6)
        assert c.ppo.learning_rate == 2e-5 and c.ppo.critic_coef == 5.0 and c.ppo.bounds_loss_coef == 10.0
        assert c.network.log_std == -2.9 and c.network.num_layers == 6 and c.network.head_hidden == [1024, 512]
    for n in (2, 4, 8):
        c = C.PRESETS[f"coohoi_star_{n}"]()
        assert c.envs.team_sizes == [n] and c.network.architecture == "coohoi_star"


def test_every_field_has_help_text():
    for cls in (C.TrainConfig, *C.SECTIONS.values()):
        for f in dataclasses.fields(cls):
            assert f.metadata.get("help"), f"{cls.__name__}.{f.name} has no help text"
    assert any("learning_rate" in line for line in C.describe())


@pytest.mark.parametrize(
    "override, fragment",
    [
        ("ppo.clip=1.5", "ppo.clip: 1.5 is out of range; allowed range [1e-06, 1.0]"),
        ("envs.body=robot", "envs.body: 'robot' is not allowed; allowed values: 'humanoid', 'mover'"),
        ("advantage_norm=batch", "advantage_norm: 'batch' is not allowed"),
        ("envs.team_sizes=[2,0]", "envs.team_sizes[1]: 0 is out of range"),
        ("envs.envs_per_group=many", "envs.envs_per_group: cannot parse 'many' as int"),
        ("ppo.minibatch_size=100000000", "ppo.minibatch_size"),
        ("amp.enabled=true", "amp.enabled: True is not allowed with envs.body='mover'"),
        ("envs.tables=[square,hexagon]", "envs.tables[1]: 'hexagon' is not allowed; allowed values"),
        ("network.heads=3", "network.heads: 3 must divide network.token_dim=32"),
    ],
)
def test_bad_values_name_field_and_limits(override, fragment):
    with pytest.raises(ConfigError) as e:
        load_config("mover_formation", overrides=[override])
    assert fragment in str(e.value)


def test_unknown_key_suggests_the_closest_keys_not_all_of_them():
    with pytest.raises(ConfigError) as e:
        load_config("mover_formation", overrides=["ppo.learnig_rate=1e-3"])
    msg = str(e.value)
    assert "unknown config key 'ppo.learnig_rate'; did you mean ppo.learning_rate" in msg
    assert "envs.team_sizes" not in msg and "\n" not in msg
    # The right field under the wrong section, and a bare field name.
    with pytest.raises(ConfigError, match=r"'envs.horizon'; did you mean .*ppo.horizon"):
        load_config("mover_formation", overrides=["envs.horizon=8"])
    with pytest.raises(ConfigError, match=r"'horizon'; did you mean .*ppo.horizon"):
        load_config("mover_formation", overrides=["horizon=8"])
    # Nothing close: the keys of that section only.
    with pytest.raises(ConfigError) as e:
        load_config("mover_formation", overrides=["ppo.xyzzy=1e-3"])
    msg = str(e.value)
    assert "unknown config key 'ppo.xyzzy'; the keys of ppo: " in msg and "learning_rate" in msg
    assert "envs_per_group" not in msg


def test_unknown_preset():
    with pytest.raises(
        ConfigError, match="unknown preset 'stage9'; did you mean stage2 or stage1.*teamhoi config list"
    ):
        load_config("stage9")
    with pytest.raises(ConfigError, match="unknown preset 'robot'; allowed values: stage1"):
        load_config("robot")


def test_cli_overrides_are_typed():
    cfg = load_config(
        "mover_formation",
        overrides=[
            "ppo.learning_rate=1e-3",
            "envs.team_sizes=[2, 3]",
            "envs.team_size_share=null",
            "seed=7",
            "envs.episode_length=null",
            "ppo.value_normalization=false",
            "envs.tables=square,round",
        ],
    )
    assert cfg.ppo.learning_rate == 1e-3 and isinstance(cfg.ppo.learning_rate, float)
    assert cfg.envs.team_sizes == [2, 3] and cfg.seed == 7 and cfg.envs.episode_length is None
    assert cfg.ppo.value_normalization is False and cfg.envs.tables == ["square", "round"]


def test_mover_preset_share_needs_one_entry_per_team_size():
    # The preset gives pairs twice the samples (envs.team_size_share, one factor per team size).
    cfg = load_config("mover_formation")
    assert cfg.envs.team_sizes == [2, 3, 4, 5, 6] and cfg.envs.team_size_share == [2.0, 1.0, 1.0, 0.7, 0.5]
    with pytest.raises(
        ConfigError,
        match=r"envs.team_size_share: .* has 5 entries; expected one per "
        r"envs.team_sizes entry \(2\) or null",
    ):
        load_config("mover_formation", overrides=["envs.team_sizes=[2,3]"])
    kept = load_config("mover_formation", overrides=["envs.team_sizes=[2,3]", "envs.team_size_share=[3,1]"])
    assert C.envs_for_team_size(kept.envs, 2) == 48 and C.envs_for_team_size(kept.envs, 3) == 11


def test_yaml_file_then_cli(tmp_path):
    p = tmp_path / "o.yaml"
    p.write_text(
        "seed: 11\nppo:\n  learning_rate: 1e-3\n  epochs: 2\nenvs:\n  team_sizes: [3, 4]\n  team_size_share: null\n"
    )
    cfg = load_config("mover_formation", yaml_path=p, overrides=["ppo.epochs=3"])
    assert cfg.seed == 11 and cfg.ppo.learning_rate == 1e-3 and cfg.envs.team_sizes == [3, 4]
    assert cfg.ppo.epochs == 3  # the command line wins over the file
    bad = tmp_path / "bad.yaml"
    bad.write_text("ppo:\n  epoch: 2\n")
    with pytest.raises(ConfigError, match="unknown config key 'ppo.epoch'"):
        load_config("mover_formation", yaml_path=bad)


def test_config_from_args_flags_win():
    args = argparse.Namespace(
        preset="mover_formation",
        config=None,
        overrides=["seed=3"],
        iterations=5,
        output="/tmp/x",
        resume=False,
        seed=9,
        device=None,
        redis_url=None,
        num_actors=None,
        advantage_norm="global",
    )
    cfg = C.config_from_args(args)
    assert (cfg.seed, cfg.iterations, cfg.output_dir, cfg.advantage_norm) == (9, 5, "/tmp/x", "global")


def test_round_trip_dict():
    cfg = load_config("mover_formation")
    assert C.TrainConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize(
    "key,value",
    [
        ("envs.still_weight", "0.5"),
        ("envs.spawn_radius", "[2.0,8.0]"),
        ("ppo.clip_final", "0.05"),
        ("ppo.log_std_final", "-2"),
        ("ppo.spread_shaping", "2"),
        ("train.eval_episodes", "8"),
    ],
)
def test_retired_keys_are_refused(key, value):
    from teamhoi.config import ConfigError, load_config

    with pytest.raises(ConfigError, match=rf"{key}' was retired.*teamhoi config show"):
        load_config("mover_formation", overrides=[f"{key}={value}"])
    sec, name = key.split(".")
    assert name not in {f.name for f in dataclasses.fields(C.SECTIONS.get(sec, C.TrainConfig))}


def test_a_retired_top_level_key_is_named_without_its_section():
    from teamhoi.config import ConfigError, load_config

    with pytest.raises(ConfigError, match=r"^config key 'train.eval_episodes' was retired"):
        load_config("smoke", overrides=["eval_episodes=4"])


def test_an_old_config_yaml_with_retired_keys_at_their_no_op_values_still_loads(tmp_path):
    """A config.yaml written before the retirement carries the keys at their spec values: they
    are skipped; any other value is refused."""
    import yaml

    from teamhoi.config import ConfigError, load_config

    old = {
        "envs": {"still_weight": 0.0, "spawn_radius": [8.0, 8.0]},
        "eval_episodes": 0,
        "ppo": {"clip_final": None, "log_std_final": None, "spread_shaping": 0.0, "epochs": 3},
    }
    path = tmp_path / "old.yaml"
    path.write_text(yaml.safe_dump(old))
    assert load_config("mover_formation", path).ppo.epochs == 3
    path.write_text(yaml.safe_dump({"ppo": {"spread_shaping": 2.0}}))
    with pytest.raises(ConfigError, match="ppo.spread_shaping' was retired"):
        load_config("mover_formation", path)
    path.write_text(yaml.safe_dump({"eval_episodes": 5}))
    with pytest.raises(ConfigError, match="train.eval_episodes' was retired"):
        load_config("mover_formation", path)


def test_the_mechanisms_not_in_the_method_are_the_shaping_section(tmp_path, caplog):
    """Issue 34: the `shaping` keys are off by default and in every non-mover preset, so the
    recipe's sections hold the spec's keys only; an old key given with --set is refused with
    one line naming its new key; a config.yaml saved before (old keys) loads, each value at its
    new key, logged."""
    import logging

    import yaml

    shaping_keys = {f"shaping.{f.name}" for f in dataclasses.fields(C.ShapingConfig)}
    # every moved key is a shaping key; the ones added since were born in the section
    assert shaping_keys - set(C.MOVED_KEYS.values()) == {"shaping.goal_distance_range"}
    assert set(C.MOVED_KEYS.values()) <= shaping_keys
    for old in C.MOVED_KEYS:  # gone from its old section
        sec, name = old.split(".")
        assert name not in {f.name for f in dataclasses.fields(C.SECTIONS.get(sec, C.TrainConfig)) if is_key(f)}
    for name in C.PRESETS:
        if not name.startswith("mover"):
            assert load_config(name).shaping == C.ShapingConfig(), name
    with pytest.raises(
        ConfigError,
        match=r"^config key 'ppo.team_noise_correlation' moved to 'shaping.team_noise_correlation' .*; give "
        r"shaping.team_noise_correlation instead",
    ):
        load_config("mover_formation", overrides=["ppo.team_noise_correlation=0"])
    with pytest.raises(ConfigError, match=r"^config key 'train.select_best_window' moved to 'shaping.select"):
        load_config("mover_formation", overrides=["select_best_window=3"])
    old = {
        "select_best_window": 7,
        "ppo": {"policy_average_decay": 0.5, "team_noise_correlation": 0.3, "team_noise_frame": "heading"},
        "network": {"mirror_symmetry": False},
        "envs": {"grace_table_height": False, "episode_length": 100},
    }
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(old))
    with caplog.at_level(logging.INFO, logger="teamhoi.config"):
        cfg = load_config("mover_formation", path)
    assert cfg.shaping == C.ShapingConfig(
        team_noise_correlation=0.3,
        team_noise_frame="heading",
        team_noise_team_sizes=[2],
        mirror_symmetry=False,
        policy_average_decay=0.5,
        select_best_window=7,
        grace_table_height=False,
    )
    assert cfg.envs.episode_length == 100
    assert "key ppo.policy_average_decay moved to shaping.policy_average_decay" in caplog.text
    assert C.TrainConfig.from_dict(old).shaping.select_best_window == 7  # a checkpoint's config dict


def test_reward_weights_are_a_mapping_by_term_name(tmp_path):
    """`envs.reward_weights`: one term by `--set envs.reward_weights.NAME=W`, or a mapping (YAML
    or `--set` flow); unknown names get one line listing the allowed ones; a saved config.yaml
    with the old positional list of ten still loads, as the same weights by name."""
    import yaml

    from teamhoi.config import ConfigError, load_config
    from teamhoi.constants import REWARD_TERMS

    assert load_config("smoke").envs.reward_weights == {}
    mover = load_config("mover_formation").envs.reward_weights
    assert mover == {"form": 1.2, "hand": 0.0, "contact": 0.0, "lift": 0.0}
    one = load_config("mover_formation", overrides=["envs.reward_weights.form=0.5"]).envs.reward_weights
    assert one == {**mover, "form": 0.5}  # one entry changes that term only
    flow = load_config("smoke", overrides=["envs.reward_weights={pos: 1, align: 0.3}"]).envs.reward_weights
    assert flow == {"pos": 1.0, "align": 0.3} and isinstance(flow["pos"], float)
    path = tmp_path / "w.yaml"
    path.write_text(yaml.safe_dump({"envs": {"reward_weights": {"putdown": 2}}}))
    assert load_config("mover_formation", path).envs.reward_weights == {"putdown": 2.0}  # a whole mapping replaces
    with pytest.raises(
        ConfigError, match=r"^envs.reward_weights: unknown name 'frm'; allowed names: " + ", ".join(REWARD_TERMS) + "$"
    ):
        load_config("smoke", overrides=["envs.reward_weights.frm=1"])
    with pytest.raises(ConfigError, match=r"^envs.reward_weights.form: -1.0 is out of range"):
        load_config("smoke", overrides=["envs.reward_weights.form=-1"])
    with pytest.raises(ConfigError, match=r"^envs.reward_weights: expected a mapping of name -> float"):
        load_config("smoke", overrides=["envs.reward_weights=[1, 2]"])
    old = [0.2, 0.4, 0.2, 1.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # a config.yaml from before the mapping
    path.write_text(yaml.safe_dump({"envs": {"reward_weights": old}}))
    assert load_config("smoke", path).envs.reward_weights == dict(zip(REWARD_TERMS, old))
    path.write_text(yaml.safe_dump({"envs": {"reward_weights": None}}))
    assert load_config("smoke", path).envs.reward_weights == {}


def test_mover_shaping_holds_the_keys_only_the_mover_preset_moves():
    """`MoverShaping`: every field sets a valid key to a value the defaults do not have and no
    humanoid preset gives it (the mover curriculum's stages start from mover_formation and
    share its shaping on purpose); the preset carries them all; each is validated against its key's
    limits when the component is built."""
    from teamhoi.config import PRESETS, ConfigError, MoverShaping, TrainConfig, load_config

    def value(cfg, key):
        sec, name = key.split(".")
        return getattr(cfg if sec == "train" else getattr(cfg, sec), name)

    shaping, mover, default = MoverShaping(), load_config("mover_formation"), TrainConfig()
    others = [c for c in (load_config(name) for name in PRESETS) if c.envs.body != "mover"]
    for name, key in MoverShaping.keys().items():
        assert value(mover, key) == getattr(shaping, name), key
        assert value(default, key) != getattr(shaping, name), f"{key}: the default already"
        assert all(value(o, key) != getattr(shaping, name) for o in others), f"{key}: another preset moves it too"
        assert dataclasses.fields(MoverShaping)[list(MoverShaping.keys()).index(name)].metadata["help"], key
    with pytest.raises(ConfigError, match=r"^MoverShaping.learning_rate: -1.0 is out of range"):
        MoverShaping(learning_rate=-1.0)
    with pytest.raises(ConfigError, match=r"^MoverShaping.team_noise_frame: 'world' is not allowed"):
        MoverShaping(team_noise_frame="world")


def test_learner_group_addresses_are_host_port_or_null():
    cfg = load_config(
        "smoke",
        None,
        ["learner.group_address=learner:29500", "amp.group_address=10.0.0.7:29501", "learner.group_timeout_s=30"],
    )
    assert cfg.learner.group_address == "learner:29500" and cfg.amp.group_address == "10.0.0.7:29501"
    assert cfg.learner.group_timeout_s == 30.0
    assert load_config("smoke").learner.group_address is None  # local followers by default
    for bad, why in (
        ("learner", "is not HOST:PORT"),
        (":29500", "is not HOST:PORT"),
        ("learner:0", "has port '0'"),
        ("learner:http", "has port 'http'"),
    ):
        with pytest.raises(ConfigError, match=rf"learner.group_address: '{bad}' {why}.*allowed: null"):
            load_config("smoke", None, [f"learner.group_address={bad}"])
    with pytest.raises(ConfigError, match="amp.group_address: 'x:70000' has port '70000'"):
        load_config("smoke", None, ["amp.group_address=x:70000"])
    with pytest.raises(ConfigError, match="learner.group_timeout_s"):
        load_config("smoke", None, ["learner.group_timeout_s=0"])


def test_init_from_changes_compare_a_moved_key_at_its_new_place():
    """`config show --init-from` of a source saved before issue 34 moved a key: no made-up
    change `None -> value` for the moved key, a real difference still shown."""
    from teamhoi.train.init_from import config_changes

    cfg = load_config("mover_formation")
    saved = cfg.to_dict()
    saved["ppo"]["team_noise_correlation"] = saved["shaping"].pop("team_noise_correlation")
    saved["select_best_window"] = saved["shaping"].pop("select_best_window")
    assert config_changes(saved, cfg) == []
    saved["ppo"]["team_noise_correlation"] = 0.5
    assert config_changes(saved, cfg) == [
        f"shaping.team_noise_correlation: 0.5 -> {cfg.shaping.team_noise_correlation!r}"
    ]
