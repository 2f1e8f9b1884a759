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
    ("minibatch", "ppo.minibatch_size", _per(16384, 8192, lambda n: 16384 if n <= 4 else 8192),
     f"{CFG}: minibatch_size 16384; {AGENT}: 8192 when num_agents > 4"),
    ("input normalisation", "network.obs_norm_parts", _per(["proprio", "object", "goal"]),
     f"{AGENT}: RunningMeanStd over self_obs_size (427 entries)"),
    ("input clamp", "network.obs_norm_clip", _per(5.0), "rl_games running_mean_std: clamp +-5"),
    ("value normalisation", "ppo.value_norm_update", _per("values_and_returns"),
     f"{AGENT}: value_mean_std(values) then value_mean_std(returns)"),
    ("value clamp", "ppo.value_norm_clip", _per(5.0), "rl_games running_mean_std: clamp +-5"),
    ("time-limit truncation", "ppo.bootstrap_truncated", _per(True), f"{AGENT}: next_vals *= (1 - terminate)"),
    ("discriminator schedule", "amp.schedule", _per("per_ppo_minibatch"), f"{TRANS}: calc_gradients, one D loss per PPO mb"),
    ("D rows per step", "amp.ppo_rows_factor", _per(1.5), f"{TRANS}: amp_multiplier = 1.5"),
    ("D demo windows", "amp.minibatch_size", _per(4096), f"{CFG}: amp_minibatch_size 4096"),
    ("D_full far samples", "amp.full_min_samples", _per(500), f"{TRANS}: n_outside > 500"),
    ("tokeniser last layer", "network.tokenizer_final_relu", _per(True), f"{NET}: _build_mlp units + [64], relu after each"),
    ("initialisation", "network.init", _per("reference"), f"{NET}: torch.nn.init.zeros_(m.bias) in the tokenisers"),
    ("D logit init", "amp.logit_init_scale", _per(1.0), f"{NET}: uniform_(_disc_logits.weight, -1, 1)"),
    ("teammate padding", "network.teammate_padding", _per("zero"), f"{NET}: zero pad to training num_humanoids"),
    ("padding maximum", "network.max_team_size", _per(4, 8, lambda n: n), f"{NET}: 3 teammate tokens (stages 1-2), 7"),
    ("agent AMP frames", "amp.agent_frame_clip", _per(10.0), f"{AMP_ENV}: amp_obs.clamp(min=-10, max=10)"),
    ("fall gate", "envs.fall_grace_steps", _per(1), f"{TASK}: has_failed *= (progress_buf > 1)"),
    ("fall gate (table)", "envs.grace_table_height", _per(False), f"{TASK}: table height test not gated"),
    ("PPO epochs", "ppo.epochs", _per(6), f"{CFG}: mini_epochs 6"),
    ("learning rate", "ppo.learning_rate", _per(2e-5), f"{CFG}: learning_rate 2e-5, lr_schedule constant"),
    ("horizon", "ppo.horizon", _per(32), f"{CFG}: horizon_length 32"),
    ("critic weight", "ppo.critic_coef", _per(5.0), f"{CFG}: critic_coef 5"),
]

# The mover preset (`teamhoi bench mover-formation`) keeps the values it was tuned with.
MOVER = {"ppo.max_grad_norm": 1.0, "ppo.minibatch_unit": "agent_samples", "ppo.value_norm_update": "returns",
         "ppo.value_norm_clip": None, "network.tokenizer_final_relu": False, "network.init": "torch",
         "network.teammate_padding": "mask", "envs.fall_grace_steps": 2, "envs.grace_table_height": True,
         "ppo.bootstrap_truncated": True}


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
        out.append(RolloutChunk(
            team_size=n, table="square", policy_version=0, discriminator_version=0,
            obs_proprio=rng.normal(size=(T, E, n, 223)).astype(np.float32),
            obs_object=rng.normal(size=(T, E, n, 201)).astype(np.float32),
            obs_goal=rng.normal(size=(T, E, n, 3)).astype(np.float32),
            obs_teammates=rng.normal(size=(T, E, n, n - 1, 9)).astype(np.float32),
            actions=rng.normal(size=(T, E, n, 28)).astype(np.float32) * 0.1,
            log_probs=rng.normal(size=(T, E, n)).astype(np.float32),
            values=rng.normal(size=(T, E, n)).astype(np.float32),
            rewards=rng.random(size=(T, E, n)).astype(np.float32),
            dones=np.zeros((T, E), bool), bootstrap_values=np.zeros((E, n), np.float32),
            task_rewards=np.zeros((T, E, n), np.float32), style_rewards=np.zeros((T, E, n), np.float32),
            amp_windows=None, np_dist_windows=None,
        ))
    return out


def _small_net():
    from teamhoi.nn.actor_critic import NetworkConfig

    return NetworkConfig(proprio_dim=223, action_dim=28, tokenizer_hidden=(16,), token_dim=8, ffn_dim=16,
                         num_layers=2, head_hidden=(16,), max_team_size=4, init="torch", tokenizer_final_relu=False,
                         obs_norm_parts=["proprio"])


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

    cfg = AMPConfig(hidden_sizes=(32, 16), minibatch_size=8, replay_size=512, demo_buffer_size=256,
                    demo_refresh=8, schedule="per_ppo_minibatch", ppo_epochs=3, ppo_minibatch_size=10,
                    full_min_samples=4, max_grad_norm=1.0, logit_init_scale=None)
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
