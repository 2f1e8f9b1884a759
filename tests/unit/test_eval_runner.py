"""`teamhoi eval` building blocks: SR interval, unbiased episode quota, spec-10 summary, and
evaluation of a checkpoint in the trainer's format (tiny network, mover body)."""

from __future__ import annotations

import math
from dataclasses import asdict

import numpy as np
import pytest
import torch

from teamhoi.evaluation.policy import CheckpointPolicy, RandomPolicy, resolve_checkpoint
from teamhoi.evaluation.runner import (
    EvalSettings,
    episode_quota,
    format_table,
    run_episodes,
    summarize,
    wilson_interval,
)
from teamhoi.task.metrics import EpisodeMetrics


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(99, 100)
    assert lo == pytest.approx(0.9455, abs=1e-4) and hi == pytest.approx(0.9982, abs=1e-4) and hi <= 1.0
    assert all(math.isnan(v) for v in wilson_interval(0, 0))


@pytest.mark.parametrize("episodes,envs", [(10, 16), (20, 16), (16, 16), (33, 8), (1, 4)])
def test_episode_quota_is_balanced_and_exact(episodes, envs):
    q = episode_quota(episodes, envs)
    assert q.sum() == episodes and len(q) == min(episodes, envs)
    assert q.max() - q.min() <= 1 and np.all(np.diff(q) <= 0)  # trimmed from the highest index


def _ep(success, dist, coop, jerk, length=600):
    return EpisodeMetrics(
        env_index=0,
        team_size=2,
        table="square",
        length=length,
        success=success,
        distance=dist,
        coop_ratio=coop,
        mean_abs_jerk=jerk,
        return_mean=1.0,
    )


def test_summary_leaves_out_episodes_without_a_transport_window():
    eps = [_ep(True, 0.03, 0.9, 40.0), _ep(False, 2.0, 0.5, 60.0), _ep(False, 5.0, float("nan"), float("nan"))]
    r = summarize(eps, 2, "square")
    assert r["success_rate"] == pytest.approx(1 / 3) and r["episodes"] == 3
    assert r["distance_mean"] == pytest.approx((0.03 + 2.0 + 5.0) / 3)
    assert r["coop_ratio_mean"] == pytest.approx(0.7) and r["mean_abs_jerk"] == pytest.approx(50.0)
    assert r["episodes_with_window"] == 2
    lo, hi = r["success_ci95"]
    assert 0 < lo < 1 / 3 < hi < 1
    text = format_table([r])
    assert "square" in text and "33.3" in text and "70.0" in text and "50.0" in text


def test_random_policy_metrics_have_the_right_ranges():
    s = EvalSettings(
        team_size=3, table="round", episodes=5, stage="finetune", body="mover", episode_length=20, num_envs=3, seed=1
    )
    eps = run_episodes(RandomPolicy(action_dim=4, seed=1), s)
    assert len(eps) == 5
    counts = np.bincount([m.env_index for m in eps], minlength=3)
    np.testing.assert_array_equal(counts, episode_quota(5, 3))  # each env its first m episodes
    r = summarize(eps, 3, "round")
    assert 0.0 <= r["success_rate"] <= 1.0 and 0 <= r["success_ci95"][0] <= r["success_ci95"][1] <= 1
    for m in eps:
        assert 1 <= m.length <= 20 and m.team_size == 3 and m.table == "round"
        assert m.distance >= 0.03 - 1e-9 and (m.distance == pytest.approx(0.03) if m.success else m.distance > 0.03)
        assert math.isnan(m.coop_ratio) or 0.0 <= m.coop_ratio <= 1.0
        assert math.isnan(m.mean_abs_jerk) or m.mean_abs_jerk >= 0.0
    # the table starts 3..10 m from the goal and random movers cannot carry it there
    assert 2.5 < r["distance_mean"] < 10.5


def _write_checkpoint(run_dir, architecture="teamhoi"):
    from teamhoi.nn.actor_critic import ActorCritic, NetworkConfig
    from teamhoi.train.checkpoint import save_checkpoint

    torch.manual_seed(0)
    cfg = NetworkConfig(
        proprio_dim=10,
        action_dim=4,
        architecture=architecture,
        max_team_size=4,
        token_dim=16,
        tokenizer_hidden=(16,),
        num_layers=2,
        heads=2,
        ffn_dim=32,
        head_hidden=(32,),
        init="torch",
        tokenizer_final_relu=False,
        obs_norm_parts=["proprio"],
    )
    model = ActorCritic(cfg)
    state = {
        "config": {"preset": "test", "envs": {"stage": "stage2", "body": "mover"}},
        "learner": {"model": model.state_dict(), "network_config": asdict(cfg)},
    }
    save_checkpoint(run_dir, 3, state)
    return model


def test_checkpoint_policy_loads_the_newest_checkpoint_of_a_run_folder(tmp_path):
    torch.set_num_threads(1)
    with pytest.raises(FileNotFoundError, match="the folder holds no checkpoint"):
        resolve_checkpoint(tmp_path)
    model = _write_checkpoint(tmp_path)
    pol = CheckpointPolicy(tmp_path, deterministic=True)
    assert pol.path == tmp_path / "policy" / "ckpt_00000003.pt" and pol.iteration == 3 and pol.stage == "stage2"
    assert pol.task_variant == "teamhoi" and "deterministic" in pol.label
    for a, b in zip(model.state_dict().values(), pol.model.state_dict().values()):
        torch.testing.assert_close(a, b)
    s = EvalSettings(
        team_size=2, table="square", episodes=2, stage="stage2", body="mover", episode_length=8, num_envs=2
    )
    eps = run_episodes(pol, s)
    assert len(eps) == 2 and all(m.length == 8 for m in eps)  # movers do not fall: truncated
    with pytest.raises(ValueError, match="max_team_size 4"):
        pol.check_compatible(6, 10, 4)
    with pytest.raises(ValueError, match="--body"):
        pol.check_compatible(2, 223, 28)


def test_coohoi_checkpoint_evaluates_with_the_coohoi_task(tmp_path):
    torch.set_num_threads(1)
    _write_checkpoint(tmp_path, architecture="coohoi_star")
    pol = CheckpointPolicy(tmp_path)
    assert pol.task_variant == "coohoi_star"


def test_checkpoint_with_averaged_weights_evaluates_the_average(tmp_path):
    torch.set_num_threads(1)
    model = _write_checkpoint(tmp_path)
    ckpt_path = tmp_path / "policy" / "ckpt_00000003.pt"
    state = torch.load(ckpt_path, weights_only=False)
    average = {k: (v + 0.5 if torch.is_floating_point(v) else v) for k, v in state["learner"]["model"].items()}
    state["learner"]["average"] = average
    torch.save(state, ckpt_path)
    pol = CheckpointPolicy(tmp_path, deterministic=True)
    assert pol.averaged and "averaged weights" in pol.label and pol.describe()["averaged_weights"]
    for k, v in pol.model.state_dict().items():
        torch.testing.assert_close(v, average[k])
    last = CheckpointPolicy(tmp_path, deterministic=True, last_iterate=True)
    assert not last.averaged and "last weights" in last.label
    for k, v in last.model.state_dict().items():
        torch.testing.assert_close(v, model.state_dict()[k])


def test_checkpoint_with_a_selected_snapshot_evaluates_it_by_default(tmp_path):
    """select_best_window's snapshot is the run's product; --weights average / last pick the others."""
    torch.set_num_threads(1)
    model = _write_checkpoint(tmp_path)
    ckpt_path = tmp_path / "policy" / "ckpt_00000003.pt"
    state = torch.load(ckpt_path, weights_only=False)
    shift = lambda d, x: {k: (v + x if torch.is_floating_point(v) else v) for k, v in d.items()}  # noqa: E731
    state["learner"]["average"] = shift(state["learner"]["model"], 0.5)
    selected = shift(state["learner"]["model"], -0.25)
    state["selection"] = {"window": 4, "history": [], "best_score": 0.9, "best_iteration": 2, "best_state": selected}
    torch.save(state, ckpt_path)
    pol = CheckpointPolicy(tmp_path, deterministic=True)
    assert pol.weights_kind == "selected" and "iteration 2" in pol.label and pol.describe()["weights"] == "selected"
    for k, v in pol.model.state_dict().items():
        torch.testing.assert_close(v, selected[k])
    avg = CheckpointPolicy(tmp_path, deterministic=True, weights="average")
    assert avg.weights_kind == "averaged"
    for k, v in avg.model.state_dict().items():
        torch.testing.assert_close(v, state["learner"]["average"][k])
    last = CheckpointPolicy(tmp_path, deterministic=True, last_iterate=True)
    for k, v in last.model.state_dict().items():
        torch.testing.assert_close(v, model.state_dict()[k])
    with pytest.raises(ValueError, match="weights must be one of"):
        CheckpointPolicy(tmp_path, weights="best")


def test_one_forward_for_every_group_keeps_each_groups_episodes():
    """`run_group_episodes` (one policy forward a step for every env batch) keeps, per batch,
    the episodes and metrics of running that batch alone (one forward per group), bit for bit.
    The preset's network with teams of 3 and 8: batched, the trios' teammates are padded to 7
    (masked), and the attention's rounding follows the padded width unless every forward pads
    to the network's widest; the trios, with fewer episodes to finish, drop out while the
    eights run on alone."""
    from teamhoi.config import load_config
    from teamhoi.evaluation.policy import ModelPolicy
    from teamhoi.evaluation.runner import run_env_episodes, run_group_episodes
    from teamhoi.rl.rollout import build_inference_policy, carry_envs, group_specs

    torch.set_num_threads(1)
    cfg = load_config(
        "mover_formation",
        overrides=[
            "envs.tables=[square]",
            "envs.team_sizes=[3,8]",
            "envs.team_size_share=null",
            "envs.episode_length=6",
            "envs.eval_team_sizes=[]",
        ],
    )
    groups = group_specs(cfg, [3, 8], 2)
    quotas = [np.array([1, 1]), np.array([3, 2])]
    envs = carry_envs(cfg, groups, 5)
    torch.manual_seed(0)
    model = build_inference_policy(cfg, envs[0].obs_dims, envs[0].action_dim)
    policy = ModelPolicy(model, "mover", deterministic=True)
    batched = run_group_episodes(policy, envs, quotas)
    alone = [run_env_episodes(policy, env, q) for env, q in zip(carry_envs(cfg, groups, 5), quotas)]

    def kept(results) -> str:  # repr: exact floats, and NaN (a metric without a transport window) equals itself
        return repr([(asdict(r.metrics), r.ordinal, r.final_terms) for r in results])

    assert [len(r) for r in batched] == [2, 5]
    assert [kept(r) for r in batched] == [kept(r) for r in alone]
