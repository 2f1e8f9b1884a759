"""The sampler's horizon passes (issue 36, "actors nearer the physics"): the critic and the
discriminators run once per batch of whole steps after the last step of a collect
(`Sampler._horizon_values`, `Sampler._horizon_style_rewards`) and give the same bits as
forwards of one step's rows each, which is what the sampler computed before.

Real MuJoCo humanoid environments of the smoke preset: 6 agent rows per step (teams of 1
and 2, two environments each), a count at which a batched GEMM with one output column
rounds a row differently from the per-step call (the reason `values_by_block` and
`logits_by_block` run their last layer per block); the tests fail if it ran batched.
The batched passes need one intra-op thread (a rollout actor's setting); with several, the
sampler keeps one step per batch (`Sampler._horizon_pieces`), also held here."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from teamhoi.config import load_config
from teamhoi.nn.actor_critic import concat_inputs, pack_observations
from teamhoi.nn.network_config import NetworkConfig
from teamhoi.rl.rollout import Sampler, build_actor_critic

OBS_PARTS = ("proprio", "object", "goal", "teammates")


def _sampler(*overrides: str) -> Sampler:
    """A smoke sampler whose critic gives clearly non-zero values."""
    cfg = load_config("smoke", overrides=list(overrides))
    torch.manual_seed(0)  # the networks' and discriminators' initial weights
    sampler = Sampler(cfg)
    torch.manual_seed(3)
    with torch.no_grad():
        for p in sampler.policy.critic.parameters():
            p.add_(0.2 * torch.randn_like(p))
    return sampler


@pytest.fixture(scope="module", params=[1, 2], ids=["1-thread", "2-threads"])
def collected(request):
    """A sampler (no truncation bootstrap: the reward is task and style alone), the chunks
    of its second collect (mid-episode states), under 1 or 2 intra-op threads."""
    threads = torch.get_num_threads()
    torch.set_num_threads(request.param)
    try:
        sampler = _sampler("ppo.bootstrap_truncated=false")
        sampler.collect()
        yield sampler, sampler.collect().chunks
    finally:
        torch.set_num_threads(threads)


def _step_inputs(sampler: Sampler, chunks, t: int):
    """Step t's observations of every group as the per-step forward batched them."""
    groups = [{k: getattr(c, "obs_" + k)[t] for k in OBS_PARTS} for c in chunks]
    return pack_observations(groups, pad_to=sampler.pad_teammates)


def _split(rows: torch.Tensor, chunks) -> list[np.ndarray]:
    out, start = [], 0
    for c in chunks:
        E, n = c.values.shape[1:]
        out.append(rows[start : start + E * n].detach().numpy().reshape(E, n))
        start += E * n
    return out


def _one_thread(collected) -> None:
    if torch.get_num_threads() != 1:
        pytest.skip("batched blocks give per-block bits with one intra-op thread only")


@torch.no_grad()
def test_chunk_values_are_the_per_step_critic(collected):
    sampler, chunks = collected
    T = chunks[0].values.shape[0]
    for t in range(T):
        ref = _split(sampler.policy.value(_step_inputs(sampler, chunks, t)), chunks)
        for c, v in zip(chunks, ref):
            np.testing.assert_array_equal(c.values[t], v, err_msg=f"values, step {t}, n={c.team_size}")
    pending = pack_observations([s.obs for s in sampler._pending], pad_to=sampler.pad_teammates)
    for c, v in zip(chunks, _split(sampler.policy.value(pending), chunks)):
        np.testing.assert_array_equal(c.bootstrap_values, v, err_msg=f"bootstrap values, n={c.team_size}")
    assert np.abs(np.concatenate([c.values.ravel() for c in chunks])).max() > 0.05


@torch.no_grad()
def test_chunk_style_rewards_are_the_per_step_discriminators(collected):
    sampler, chunks = collected
    T = chunks[0].values.shape[0]
    for t in range(T):
        windows = torch.from_numpy(np.concatenate([c.amp_windows[t].reshape(-1, 625) for c in chunks]))
        dist = torch.from_numpy(np.concatenate([c.np_dist_windows[t].reshape(-1, 5) for c in chunks]))
        ref = _split(sampler.discriminators.style_reward(windows, dist), chunks)
        for c, r in zip(chunks, ref):
            np.testing.assert_array_equal(c.style_rewards[t], r, err_msg=f"style, step {t}, n={c.team_size}")
            combined = sampler.reward_transform.combined(c.task_rewards[t], r, None)
            np.testing.assert_array_equal(c.rewards[t], combined, err_msg=f"rewards, step {t}")
    assert np.ptp(np.concatenate([c.style_rewards.ravel() for c in chunks])) > 0


@pytest.mark.parametrize(
    "network",
    [
        {},  # the smoke preset's small network, zero padding
        {"teammate_padding": "mask"},
        {"stage1": True},  # the stage presets' widths (NetworkConfig's defaults)
    ],
    ids=["smoke", "mask", "stage1"],
)
@torch.no_grad()
def test_values_by_block_are_per_block_values(collected, network):
    _one_thread(collected)
    sampler, chunks = collected
    cfg = load_config("smoke")
    if network.pop("stage1", False):
        cfg.network = NetworkConfig(max_team_size=cfg.network.max_team_size)
    for key, value in network.items():
        setattr(cfg.network, key, value)
    torch.manual_seed(5)
    model = build_actor_critic(cfg, sampler.obs_dims.proprio, sampler.action_dim).eval()
    steps = [_step_inputs(sampler, chunks, t) for t in range(chunks[0].values.shape[0])]
    rows = steps[0].batch_size
    ref = torch.cat([model.value(s) for s in steps])
    assert torch.equal(model.values_by_block(concat_inputs(steps), rows), ref)


@torch.no_grad()
def test_values_by_block_with_mirror_symmetry(collected):
    """The mover's mirrored critic: each block's rows and their reflections, as `_heads`
    batches one step (3 environments of teams of 2 and 3: 15 rows per step)."""
    _one_thread(collected)
    overrides = [
        "shaping.mirror_symmetry=true",
        "envs.team_sizes=[2,3]",
        "envs.team_size_share=null",
        "envs.agents_per_group=null",
        "envs.eval_team_sizes=[]",
        "envs.envs_per_group=3",
        "network.max_team_size=3",
        "ppo.horizon=5",
    ]
    torch.manual_seed(0)
    sampler = Sampler(load_config("mover_formation", overrides=overrides))
    assert sampler.policy.mirror is not None
    chunks = sampler.collect().chunks
    steps = [_step_inputs(sampler, chunks, t) for t in range(5)]
    ref = torch.cat([sampler.policy.value(s) for s in steps])
    assert torch.equal(sampler.policy.values_by_block(concat_inputs(steps), steps[0].batch_size), ref)
    for c, t in ((c, t) for c in chunks for t in range(5)):  # the sampler's own values too
        np.testing.assert_array_equal(c.values[t], _split(sampler.policy.value(steps[t]), chunks)[chunks.index(c)])


def test_style_rewards_by_block_are_per_block_calls(collected):
    _one_thread(collected)
    sampler, chunks = collected
    pair = sampler.discriminators
    rows = sum(c.amp_windows.shape[1] * c.amp_windows.shape[2] for c in chunks)
    T = chunks[0].amp_windows.shape[0]
    windows = [np.concatenate([c.amp_windows[t].reshape(-1, 625) for c in chunks]) for t in range(T)]
    dist = [np.concatenate([c.np_dist_windows[t].reshape(-1, 5) for c in chunks]) for t in range(T)]
    ref = torch.cat([pair.style_reward(torch.from_numpy(w), torch.from_numpy(d)) for w, d in zip(windows, dist)])
    both = pair.style_rewards_by_block(
        torch.from_numpy(np.concatenate(windows)), torch.from_numpy(np.concatenate(dist)), rows
    )
    assert torch.equal(both, ref)


def test_rows_that_are_not_whole_blocks_are_refused(collected):
    sampler, chunks = collected
    inp = _step_inputs(sampler, chunks, 0)
    with pytest.raises(ValueError, match="values_by_block: 6 rows are not whole blocks of 4"):
        sampler.policy.values_by_block(inp, 4)
    with pytest.raises(ValueError, match="style_rewards_by_block: 6 rows are not whole blocks of 4"):
        sampler.discriminators.style_rewards_by_block(torch.zeros(6, 625), torch.zeros(6, 5), 4)
