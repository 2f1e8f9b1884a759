"""The paper presets take the reference implementation's training recipe (issue 23, spec 4,
6, 7, 8, 9 and "Corrections of 2026-12-18"), and each recipe option does what it says.

RECIPE is the table: config key, the reference's value per preset, and the reference file
(sail-sg/TeamHOI) the value comes from. A later edit of a paper preset that drifts from it
fails here; the mover preset keeps what its benchmark was tuned with (MOVER).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from teamhoi.config import load_config

PAPER = ("stage1", "stage2", "finetune", "coohoi_star_2", "coohoi_star_4", "coohoi_star_8")
CFG = "cfg/teamhoi.yaml"
AGENT = "teamhoi/learning/common_agent.py"
TRANS = "teamhoi/learning/transformer/trans_agent.py"
NET = "teamhoi/learning/transformer/teamhoi_transformer.py"
TASK = "teamhoi/env/tasks/humanoid_multi_amp_teamhoi_task.py"
AMP_ENV = "teamhoi/env/tasks/humanoid_multi_amp.py"


def _per(stage12, finetune=None, coohoi=None):
    """{preset: value}: stage 1 / 1+2 value, fine-tune value, CooHOI* value (callable of n)."""
    finetune = stage12 if finetune is None else finetune
    out = {"stage1": stage12, "stage2": stage12, "finetune": finetune}
    for n in (2, 4, 8):
        out[f"coohoi_star_{n}"] = finetune if coohoi is None else coohoi(n)
    return out


# (issue item, config key, reference value per preset, reference file: what it says)
RECIPE = [
    ("gradient clipping", "ppo.max_grad_norm", _per(0.0), f"{CFG}: grad_norm 1.0, truncate_grads False"),
    ("gradient clipping (D)", "amp.max_grad_norm", _per(0.0), f"{TRANS}: D trained in the PPO step, never clipped"),
    ("minibatch unit", "ppo.minibatch_unit", _per("env_rows"), f"{AGENT}: minibatch_size counts env rows x slots"),
    (
        "minibatch",
        "ppo.minibatch_size",
        _per(16384, 8192, lambda n: 16384 if n <= 4 else 8192),
        f"{CFG}: minibatch_size 16384; {AGENT}: 8192 when num_agents > 4",
    ),
    (
        "input normalisation",
        "network.obs_norm_parts",
        _per(["proprio", "object", "goal"]),
        f"{AGENT}: RunningMeanStd over self_obs_size (427 entries)",
    ),
    ("input clamp", "network.obs_norm_clip", _per(5.0), "rl_games running_mean_std: clamp +-5"),
    (
        "value normalisation",
        "ppo.value_norm_update",
        _per("values_and_returns"),
        f"{AGENT}: value_mean_std(values) then value_mean_std(returns)",
    ),
    ("value clamp", "ppo.value_norm_clip", _per(5.0), "rl_games running_mean_std: clamp +-5"),
    ("time-limit truncation", "ppo.bootstrap_truncated", _per(True), f"{AGENT}: next_vals *= (1 - terminate)"),
    (
        "discriminator schedule",
        "amp.schedule",
        _per("per_ppo_minibatch"),
        f"{TRANS}: calc_gradients, one D loss per PPO mb",
    ),
    ("D rows per step", "amp.ppo_rows_factor", _per(1.5), f"{TRANS}: amp_multiplier = 1.5"),
    ("D demo windows", "amp.minibatch_size", _per(4096), f"{CFG}: amp_minibatch_size 4096"),
    ("D_full far samples", "amp.full_min_samples", _per(500), f"{TRANS}: n_outside > 500"),
    (
        "tokeniser last layer",
        "network.tokenizer_final_relu",
        _per(True),
        f"{NET}: _build_mlp units + [64], relu after each",
    ),
    ("initialisation", "network.init", _per("reference"), f"{NET}: torch.nn.init.zeros_(m.bias) in the tokenisers"),
    ("D logit init", "amp.logit_init_scale", _per(1.0), f"{NET}: uniform_(_disc_logits.weight, -1, 1)"),
    ("teammate padding", "network.teammate_padding", _per("zero"), f"{NET}: zero pad to training num_humanoids"),
    ("padding maximum", "network.max_team_size", _per(4, 8, lambda n: n), f"{NET}: 3 teammate tokens (stages 1-2), 7"),
    ("agent AMP frames", "amp.agent_frame_clip", _per(10.0), f"{AMP_ENV}: amp_obs.clamp(min=-10, max=10)"),
    ("fall gate", "envs.fall_grace_steps", _per(1), f"{TASK}: has_failed *= (progress_buf > 1)"),
    ("fall gate (table)", "shaping.grace_table_height", _per(False), f"{TASK}: table height test not gated"),
    ("PPO epochs", "ppo.epochs", _per(6), f"{CFG}: mini_epochs 6"),
    ("learning rate", "ppo.learning_rate", _per(2e-5), f"{CFG}: learning_rate 2e-5, lr_schedule constant"),
    ("horizon", "ppo.horizon", _per(32), f"{CFG}: horizon_length 32"),
    ("critic weight", "ppo.critic_coef", _per(5.0), f"{CFG}: critic_coef 5"),
]

# The mover preset (`teamhoi bench mover-formation`) keeps the values it was tuned with.
MOVER = {
    "ppo.max_grad_norm": 1.0,
    "ppo.minibatch_unit": "agent_samples",
    "ppo.value_norm_update": "returns",
    "ppo.value_norm_clip": None,
    "network.tokenizer_final_relu": False,
    "network.init": "torch",
    "network.teammate_padding": "mask",
    "envs.fall_grace_steps": 2,
    "shaping.grace_table_height": True,
    "ppo.bootstrap_truncated": True,
}


def _get(cfg, key):
    section, name = key.split(".")
    return getattr(getattr(cfg, section), name)


@pytest.mark.parametrize("item,key,expected,source", RECIPE, ids=[r[0] for r in RECIPE])
def test_paper_presets_take_the_reference_value(item, key, expected, source):
    for preset in PAPER:
        got = _get(load_config(preset), key)
        assert got == expected[preset], f"{preset} {key} = {got!r}, the reference ({source}) has {expected[preset]!r}"


def test_mover_preset_keeps_its_benchmark_recipe():
    cfg = load_config("mover_formation")
    for key, value in MOVER.items():
        assert _get(cfg, key) == value, key


# --------------------------------------------------------------------------- the options work


def _chunks(T=4, E=3, sizes=(1, 2, 3), seed=0):
    from teamhoi.rl.batch import RolloutChunk

    rng = np.random.default_rng(seed)
    out = []
    for n in sizes:
        out.append(
            RolloutChunk(
                team_size=n,
                table="square",
                policy_version=0,
                discriminator_version=0,
                obs_proprio=rng.normal(size=(T, E, n, 223)).astype(np.float32),
                obs_object=rng.normal(size=(T, E, n, 201)).astype(np.float32),
                obs_goal=rng.normal(size=(T, E, n, 3)).astype(np.float32),
                obs_teammates=rng.normal(size=(T, E, n, n - 1, 9)).astype(np.float32),
                actions=rng.normal(size=(T, E, n, 28)).astype(np.float32) * 0.1,
                log_probs=rng.normal(size=(T, E, n)).astype(np.float32),
                values=rng.normal(size=(T, E, n)).astype(np.float32),
                rewards=rng.random(size=(T, E, n)).astype(np.float32),
                dones=np.zeros((T, E), bool),
                bootstrap_values=np.zeros((E, n), np.float32),
                task_rewards=np.zeros((T, E, n), np.float32),
                style_rewards=np.zeros((T, E, n), np.float32),
                amp_windows=None,
                np_dist_windows=None,
            )
        )
    return out


def _small_net():
    from teamhoi.nn.actor_critic import NetworkConfig

    return NetworkConfig(
        proprio_dim=223,
        action_dim=28,
        tokenizer_hidden=(16,),
        token_dim=8,
        ffn_dim=16,
        num_layers=2,
        head_hidden=(16,),
        max_team_size=4,
        init="torch",
        tokenizer_final_relu=False,
        obs_norm_parts=["proprio"],
    )


def test_env_row_minibatches_keep_each_rows_agents_together():
    from teamhoi.rl.ppo import PPOConfig, build_batch, row_minibatches

    batch = build_batch(_chunks(), PPOConfig(), 28, torch.device("cpu"))
    assert batch.num_rows == 3 * 4 * 3 and batch.size == 4 * 3 * (1 + 2 + 3)
    g = torch.Generator().manual_seed(0)
    parts = row_minibatches(batch.row_starts, batch.row_sizes, 4, g)
    assert len(parts) == 4
    together = torch.cat(parts)
    assert sorted(together.tolist()) == list(range(batch.size))  # every sample once
    row_of = torch.repeat_interleave(torch.arange(batch.num_rows), batch.row_sizes)
    for idx in parts:  # a row is never split between minibatches
        rows = set(row_of[idx].tolist())
        assert int(sum(batch.row_sizes[list(rows)])) == idx.numel()


def test_minibatch_unit_sets_the_number_of_gradient_steps():
    from teamhoi.rl.ppo import PPOConfig, PPOLearner

    steps = {}
    for unit in ("env_rows", "agent_samples"):
        learner = PPOLearner(_small_net(), PPOConfig(minibatch_size=20, epochs=2, minibatch_unit=unit))
        steps[unit] = learner.update(_chunks()).minibatches
    assert steps["env_rows"] == 2 * math.ceil(36 / 20)  # 36 rows
    assert steps["agent_samples"] == 2 * math.ceil(72 / 20)  # 72 agent samples


def test_value_normaliser_sees_values_and_returns_and_clamps():
    from teamhoi.rl.ppo import PPOConfig, PPOLearner

    net = _small_net()
    chunks = _chunks()
    counts = {}
    for mode in ("returns", "values_and_returns"):
        learner = PPOLearner(net, PPOConfig(minibatch_size=64, epochs=1, value_norm_update=mode))
        learner.update(chunks)
        counts[mode] = float(learner.model.value_normalizer.count)
    assert counts["values_and_returns"] == 2 * counts["returns"] == 2 * 72
    from teamhoi.nn.actor_critic import ActorCritic, NetworkConfig

    clamped = ActorCritic(NetworkConfig(**{**net.__dict__, "value_norm_clip": 5.0}))
    assert float(clamped.normalize_value(torch.tensor(1e3))) == 5.0
    assert float(ActorCritic(net).normalize_value(torch.tensor(1e3))) > 5.0


def test_tokeniser_final_relu_and_reference_init():
    from teamhoi.nn.actor_critic import ActorCritic, NetworkConfig

    ref = ActorCritic(NetworkConfig(**{**_small_net().__dict__, "tokenizer_final_relu": True, "init": "reference"}))
    tok = ref.actor.tokenizers
    assert isinstance(tok.self_mlp[-1], torch.nn.ReLU) and isinstance(tok.teammate_mlp[-1], torch.nn.ReLU)
    assert all(float(m.bias.detach().abs().sum()) == 0 for m in tok.modules() if isinstance(m, torch.nn.Linear))
    plain = ActorCritic(_small_net()).actor.tokenizers
    assert isinstance(plain.self_mlp[-1], torch.nn.Linear)
    assert any(float(m.bias.detach().abs().sum()) > 0 for m in plain.modules() if isinstance(m, torch.nn.Linear))


def test_discriminator_logit_init_uniform():
    from teamhoi.nn.discriminator import Discriminator

    d = Discriminator(hidden=(32, 512), logit_init_scale=1.0)
    w = d.logit.weight
    assert float(w.abs().max()) <= 1.0 and float(w.abs().max()) > 0.9  # U(-1, 1) over 512 weights
    assert float(d.logit.bias.abs().sum()) == 0
    assert float(Discriminator(hidden=(32, 512)).logit.weight.abs().max()) < 0.1  # torch: U(+-1/sqrt(512))


def test_discriminator_steps_once_per_ppo_minibatch_and_gates_d_full():
    from teamhoi.rl.amp import AMP_INPUT_DIM, DiscriminatorLearner
    from teamhoi.rl.amp_config import AMPConfig

    def demos(count, rng):
        return rng.normal(size=(count, AMP_INPUT_DIM)).astype(np.float32)

    cfg = AMPConfig(
        hidden_sizes=(32, 16),
        minibatch_size=8,
        replay_size=512,
        demo_buffer_size=256,
        demo_refresh=8,
        schedule="per_ppo_minibatch",
        ppo_epochs=3,
        ppo_minibatch_size=10,
        full_min_samples=4,
        max_grad_norm=1.0,
        logit_init_scale=None,
    )
    learner = DiscriminatorLearner(cfg, demo_full=demos, demo_masked=demos)
    rows = np.array([1, 2, 3] * 10)  # 30 environment rows, 60 windows
    x = torch.randn(int(rows.sum()), AMP_INPUT_DIM)
    far = torch.zeros(x.shape[0], dtype=torch.bool)
    s1 = learner.update(x, far, rows)
    assert s1.steps_masked == 3 * 3  # ppo_epochs x ceil(30 rows / 10)
    assert s1.steps_full == 0  # nothing far
    far[:] = True
    s2 = learner.update(x, far, rows)
    assert s2.steps_full == 0  # the far replay is still empty (the reference needs > 500 far replay samples too)
    s3 = learner.update(x, far, rows)
    assert s3.steps_full == 9 and s3.steps_masked == 9


def test_agent_amp_frames_are_clamped_and_falls_count_from_the_second_step():
    from teamhoi.task.env import CarryEnv, EnvConfig

    env = CarryEnv(EnvConfig(team_size=1, table="square", stage="stage1", num_envs=1, amp_frame_clip=0.5))
    env.reset()
    step = env.step(np.zeros((1, 1, 28), np.float32))
    assert float(np.abs(step.amp_window).max()) <= 0.5
    free = CarryEnv(EnvConfig(team_size=1, table="square", stage="stage1", num_envs=1))
    free.reset()
    assert float(np.abs(free.step(np.zeros((1, 1, 28), np.float32)).amp_window).max()) > 0.5

    # Every step reads as a fall: only the gate decides which step may end the episode
    # (grace 1 = the reference: from the second step; grace 2: from the third).
    for grace, first in ((1, 2), (2, 3)):
        e = CarryEnv(EnvConfig(team_size=1, table="square", stage="stage1", num_envs=1, fall_grace_steps=grace))
        e.reset()
        e.agents.fallen = lambda datas, body: np.ones(1, bool)  # every step a fall
        ended = [bool(e.step(np.zeros((1, 1, 28), np.float32)).terminated[0]) for _ in range(3)]
        assert ended.index(True) + 1 == first, (grace, ended)


# --------------------------------------------------------------------------- the recipe's effects (issue 33)

REFERENCE_SCHEDULE = {  # envs, rows, minibatches per epoch, rows per minibatch, discriminator steps
    "stage1": (1024, 32768, 2, 16384, 12),
    "stage2": (1024, 32768, 2, 16384, 12),
    "finetune": (1024, 32768, 4, 8192, 24),
    "coohoi_star_2": (1024, 32768, 2, 16384, 12),
    "coohoi_star_4": (1024, 32768, 2, 16384, 12),
    "coohoi_star_8": (1024, 32768, 4, 8192, 24),
}


@pytest.mark.parametrize("preset", sorted(REFERENCE_SCHEDULE))
def test_one_iteration_at_full_size_is_the_references_batch(preset):
    """The README's 1024 environments x horizon 32, minibatches of 16384 rows (8192 with more
    than 4 agents) drawn as a permutation of the rows, one discriminator step each: a dry run
    of the learner's own split (teamhoi.rl.iteration_schedule), no training."""
    from teamhoi.rl.iteration_schedule import iteration_schedule

    cfg = load_config(preset)
    envs, rows, mbs, mb_rows, d_steps = REFERENCE_SCHEDULE[preset]
    s = iteration_schedule(cfg)
    assert (s.envs, s.rows, s.minibatches_per_epoch, s.discriminator_steps) == (envs, rows, mbs, d_steps)
    assert s.minibatch_rows == (mb_rows,) * mbs  # every row once, the reference's exact minibatch
    assert s.ppo_steps == 6 * mbs
    # The 1024 environments: the same number per team size (+-1), each size's split over the tables (+-1).
    per_size = {n: sum(e for m, _, e in s.groups if m == n) for n in cfg.envs.team_sizes}
    assert max(per_size.values()) - min(per_size.values()) <= 1 and sum(per_size.values()) == 1024
    assert s.agent_steps == 32 * sum(n * e for n, _, e in s.groups) == sum(s.minibatch_agent_steps)


def test_schedule_line_of_config_show(capsys):
    import argparse

    from teamhoi.commands import config as config_cmd

    args = argparse.Namespace(
        config_command="show",
        preset="finetune",
        config=None,
        overrides=[],
        preset_scale=None,
        init_from=None,
        format="yaml",
        schedule=True,
    )
    assert config_cmd.run(args) == 0
    assert capsys.readouterr().out == (
        "schedule: envs 1024, rows per iteration 32768, agent-steps per iteration "
        "163680, minibatches per epoch 4, discriminator steps per iteration 24\n"
    )


def test_the_dry_run_counts_what_the_learners_do():
    """The schedule of a small config equals the PPO learner's and the discriminator's counts
    on a batch of that layout (one code path, not a separate formula)."""
    from teamhoi.rl.iteration_schedule import iteration_schedule
    from teamhoi.rl.ppo import PPOLearner

    cfg = load_config(
        "smoke",
        overrides=[
            "envs.team_sizes=[1,2,3]",
            "envs.envs_per_group=3",
            "ppo.horizon=4",
            "ppo.minibatch_size=10",
            "ppo.epochs=2",
            "network.max_team_size=3",
        ],
    )
    s = iteration_schedule(cfg)
    assert (s.rows, s.agent_steps, s.minibatches_per_epoch) == (36, 72, 4)
    learner = PPOLearner(_small_net(), cfg.ppo)
    assert learner.update(_chunks(T=4, E=3, sizes=(1, 2, 3))).minibatches == s.ppo_steps == 8
    assert s.discriminator_steps == s.ppo_steps


def test_replay_holds_200k_rows_kept_row_by_row():
    from teamhoi.rl.amp import WindowBuffer, replay_capacity
    from teamhoi.rl.amp_config import AMPConfig

    for preset, agents_per_row in (("stage1", 2.5), ("stage2", 98272 / 32768), ("finetune", 163680 / 32768)):
        cfg = load_config(preset)
        assert cfg.envs.agents_per_row() == pytest.approx(agents_per_row)
        amp = AMPConfig.from_config(cfg.amp, ppo=cfg.ppo, agents_per_row=cfg.envs.agents_per_row())
        assert replay_capacity(amp) == round(200_000 * agents_per_row)  # 200k rows of the run's teams
        assert amp.replay_keep_prob == 0.01
    g = torch.Generator().manual_seed(0)
    buf = WindowBuffer(capacity=300, dim=2, keep_prob=0.1)
    rows = np.full(100, 3)
    assert buf.store(torch.zeros(300, 2), g, row_sizes=rows) == 300  # filled first, everything kept
    kept = [buf.store(torch.ones(300, 2), g, row_sizes=rows) for _ in range(200)]
    assert all(k % 3 == 0 for k in kept)  # a row's windows are kept or dropped together
    assert 0.08 < sum(kept) / (200 * 300) < 0.12  # keep probability per row


def _ratio_learner(**kw):
    from teamhoi.rl.amp import AMP_INPUT_DIM, DiscriminatorLearner
    from teamhoi.rl.amp_config import AMPConfig

    def demos(count, rng):
        return rng.normal(size=(count, AMP_INPUT_DIM)).astype(np.float32)

    cfg = AMPConfig(
        hidden_sizes=(32, 16),
        minibatch_size=40,
        replay_size=400,
        replay_keep_prob=0.5,
        demo_buffer_size=256,
        demo_refresh=8,
        ppo_epochs=2,
        ppo_minibatch_size=30,
        full_min_samples=10,
        **kw,
    )
    return DiscriminatorLearner(cfg, demo_full=demos, demo_masked=demos)


def test_discriminator_replay_to_current_is_one_to_one_and_normalisers_see_all_three():
    from teamhoi.rl.amp import AMP_INPUT_DIM

    learner = _ratio_learner()
    steps = []
    inner = learner._step

    def record(disc, opt, agent, demo, agent_total, demo_total, acc):
        steps.append((disc is learner.model.full, int(agent.shape[0]), int(demo.shape[0])))
        inner(disc, opt, agent, demo, agent_total, demo_total, acc)

    learner._step = record
    rng = np.random.default_rng(0)
    rows = np.full(60, 2)  # 60 rows of 2 agents; a step takes 1.5 x 40 = 60 rows = 120 windows
    for _ in range(4):
        x = torch.from_numpy(rng.normal(size=(120, AMP_INPUT_DIM)).astype(np.float32))
        far = torch.from_numpy(rng.random(120) < 0.5)
        before = float(learner.model.masked.normalizer.count)
        steps.clear()
        learner.update(x, far, rows)
    masked = [s for s in steps if not s[0]]
    full = [s for s in steps if s[0]]
    assert len(masked) == 4 and all(agent == 2 * 120 and demo == 40 for _, agent, demo in masked)  # 120 + 120 replay
    # D_masked's normaliser folded in each step's agent, replay and demo windows
    assert float(learner.model.masked.normalizer.count) - before == 4 * (240 + 40)
    assert full, "D_full never stepped"
    for _, agent, demo in full:  # demo = the current far windows; the rest are far replay windows
        assert 0.6 < (agent - demo) / demo < 1.6  # about 1:1 (both about half of 120 draws)
    assert len(learner.replay) == learner.replay.capacity == 400  # replay_size rows x 1 agent per row (default)


def test_stage_change_starts_with_empty_buffers_unless_asked(tmp_path):
    from teamhoi.train.init_from import init_learners, load_init_source
    from teamhoi.train.single_process import SingleProcessTrainer

    tiny = [
        "amp.hidden_sizes=[32,16]",
        "amp.replay_size=256",
        "amp.demo_buffer_size=256",
        "amp.demo_refresh=16",
        "train.iterations=1",
        "train.checkpoint_interval=0",
    ]
    src = SingleProcessTrainer(load_config("smoke", overrides=tiny + [f"train.output_dir={tmp_path / 'a'}"]))
    src.iteration()
    src.save(tmp_path / "a")
    assert len(src.disc.replay) > 0
    for take, expected in ((False, 0), (True, len(src.disc.replay))):
        cfg = load_config(
            "smoke",
            overrides=tiny
            + [f"train.output_dir={tmp_path / str(take)}", f"train.init_from_buffers={str(take).lower()}"],
        )
        trainer = SingleProcessTrainer(cfg)
        record = init_learners(trainer.learner, trainer.disc, load_init_source(tmp_path / "a"), cfg)
        assert len(trainer.disc.replay) == expected, record
        assert any("replay" in t for t in (record["taken"] if take else record["not_taken"]))


def test_initial_biases_and_tokens_are_the_references():
    from teamhoi.nn.discriminator import DiscriminatorPair
    from teamhoi.rl.rollout import build_actor_critic

    cfg = load_config("stage1")
    model = build_actor_critic(cfg, 223, 28)
    for net in (model.actor, model.critic):
        heads = [m for m in net.head.modules() if isinstance(m, torch.nn.Linear)]
        assert heads and all(float(m.bias.detach().abs().max()) == 0 for m in heads)  # composer.py: zeros_(bias)
        for block in net.backbone.blocks:
            a = block.attn
            for lin in (a.q, a.k, a.v, a.out):
                assert float(lin.bias.abs().max()) == 0  # nn.MultiheadAttention: in_proj / out_proj bias 0
            w = torch.cat([a.q.weight, a.k.weight, a.v.weight])
            bound = math.sqrt(6.0 / (4 * 64))  # xavier_uniform_ over the (192, 64) in_proj_weight
            assert bound * 0.95 < float(w.abs().max()) <= bound
    assert float(model.critic.tokenizers.action_token.abs().max()) == 0  # never initialised in the reference
    assert 0 < float(model.actor.tokenizers.action_token.abs().max()) < 0.2  # trunc_normal_(std=0.02)
    pair = DiscriminatorPair(
        cfg.amp.hidden_sizes, logit_init_scale=cfg.amp.logit_init_scale
    )  # as the learner builds it
    for disc in (pair.full, pair.masked):
        trunk = [m for m in disc.trunk.modules() if isinstance(m, torch.nn.Linear)]
        assert len(trunk) == 2 and all(float(m.bias.abs().max()) == 0 for m in trunk)
        assert float(disc.logit.bias.abs().max()) == 0
    # The mover keeps torch's init (its benchmark's): non-zero head biases.
    mover = build_actor_critic(load_config("mover_formation"), 10, 4)
    assert any(float(m.bias.abs().max()) > 0 for m in mover.actor.head.modules() if isinstance(m, torch.nn.Linear))


def test_value_denormalisation_clamps_its_input():
    from teamhoi.rl.rollout import build_actor_critic

    model = build_actor_critic(load_config("stage1"), 223, 28)
    vn = model.value_normalizer
    vn.update(torch.tensor([0.0, 2.0, 4.0]))
    edge = float(model.denormalize_value(torch.tensor(5.0)))
    assert float(model.denormalize_value(torch.tensor(1e3))) == edge  # rl_games: clamp(input, -5, 5) first
    assert float(model.denormalize_value(torch.tensor(-1e3))) == float(model.denormalize_value(torch.tensor(-5.0)))


def test_paper_presets_update_observation_statistics_per_minibatch():
    for preset in PAPER:
        assert load_config(preset).ppo.obs_norm_update == "per_minibatch", preset
    assert load_config("mover_formation").ppo.obs_norm_update == "per_update"


def test_chained_stage_two_starts_with_real_goal_statistics(tmp_path):
    """`--curriculum paper` (smoke sizes): stage 1 has goal multiplier 0 on the goal TOKEN only,
    so its goal normaliser, which stage 2 starts from, has the real goals' variance, and a
    goal of (0.3, 0.02) m is not saturated at the normaliser's clamp."""
    import json
    import subprocess
    import sys

    from teamhoi.nn.normalizers import RunningMeanStd
    from teamhoi.rl.iteration_schedule import iteration_schedule
    from teamhoi.train.checkpoint import load_checkpoint
    from teamhoi.train.curriculum import scaled_config
    from teamhoi.train.init_from import state_digest

    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "teamhoi.cli",
            "train",
            "--single-process",
            "--curriculum",
            "paper",
            "--preset-scale",
            "smoke",
            "--iterations-per-stage",
            "2,1,1",
            "--output",
            "cur",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    final1 = load_checkpoint(tmp_path / "cur/stage1/policy/ckpt_00000002.pt")["learner"]["model"]
    record = json.loads((tmp_path / "cur/stage2/init_from.json").read_text())
    assert record["start_weights_sha256"] == state_digest(final1)  # stage 2 starts from these statistics
    goal = RunningMeanStd(3)
    goal.load_state_dict(
        {k.rsplit(".", 1)[1]: v for k, v in final1.items() if k.startswith("obs_normalizer.norms.goal.")}
    )
    # Goals lie 3..10 m away in a random direction: each horizontal axis has variance ~ E[r^2] / 2 = 23.
    stage1 = scaled_config("stage1", "smoke")  # every agent sample of stage 1, once per epoch (per minibatch)
    assert float(goal.count) == 2 * stage1.ppo.epochs * iteration_schedule(stage1).agent_steps
    assert all(5.0 < float(v) < 80.0 for v in goal.var[:2]), goal.var
    z = goal.normalize(torch.tensor([0.3, 0.02, 0.0]))
    assert float(z[:2].abs().max()) < 1.0, z  # before the fix: variance ~0, (0.3, 0.02) -> (5, 5)


def test_total_envs_layout_and_its_refusals():
    from teamhoi.config import ConfigError

    shared = load_config("stage1", overrides=["envs.team_size_share=[1,1,2,2]"]).envs.group_envs()
    per_size = {n: sum(e for m, _, e in shared if m == n) for n in (1, 2, 3, 4)}
    assert per_size == {1: 171, 2: 171, 3: 341, 4: 341} and sum(per_size.values()) == 1024
    with pytest.raises(ConfigError, match="envs.total_envs: 100 and envs.agents_per_group 32"):
        load_config("stage1", overrides=["envs.agents_per_group=32", "envs.total_envs=100"])
    with pytest.raises(ConfigError, match="fewer than the 12"):
        load_config("stage1", overrides=["envs.total_envs=11"])
    with pytest.raises(ConfigError, match="without an environment"):
        load_config("stage1", overrides=["envs.total_envs=20", "envs.team_size_share=[0.1,10,10,10]"])
    # sized down in environments alone: the schedule follows
    from teamhoi.rl.iteration_schedule import iteration_schedule

    small = iteration_schedule(load_config("stage1", overrides=["envs.total_envs=96"]))
    assert (small.envs, small.rows, small.minibatches_per_epoch, small.discriminator_steps) == (96, 3072, 1, 6)
    # a per-group size given on a paper preset replaces its total (not ignored in silence)
    per_group = load_config("stage1", overrides=["envs.envs_per_group=8"]).envs
    assert per_group.total_envs is None and per_group.group_envs()[0] == (1, "square", 8)
    both = load_config("stage1", overrides=["envs.envs_per_group=8", "envs.total_envs=48"]).envs
    assert sum(e for _, _, e in both.group_envs()) == 48
