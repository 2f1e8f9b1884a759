"""The smaller inference blob (ServiceSettings.inference_dtype, weight_store.cast_for_inference;
issue 36): weight matrices in bfloat16 or float16 halve what every node fetches per version.
Samplers load it into their float32 modules, so the only change is the weights' rounding.

Stated tolerances, on real observations of the smoke environments with the stage-1 network
and discriminator sizes (the networks' default config) at their initial weights:
- deterministic actions (the Gaussian mean): within 0.05 (bfloat16) / 0.01 (float16) action
  standard deviations, i.e. the shift is a few percent of the exploration noise;
- log-probs of the float32 policy's sampled actions: within 0.1 nats (bfloat16) / 0.02
  (float16) per agent, summed over the action dimensions;
- values: within 2 % (bfloat16) / 0.5 % (float16) of their largest magnitude, style rewards
  of their spread.
The default stays float32 (bit-identical to the learner's weights)."""

from __future__ import annotations

import copy
import math

import pytest
import torch

from services.weights.weight_store import cast_for_inference, decode_state_dict, encode_state_dict

TOLERANCE = {  # dtype: (mean / std, log-prob nats, value and style reward relative to their spread)
    "bfloat16": (0.05, 0.1, 0.02),
    "float16": (0.01, 0.02, 0.005),
}


@pytest.fixture(scope="module")
def sampled():
    from teamhoi.config import PRESETS
    from teamhoi.nn.network_config import NetworkConfig
    from teamhoi.rl.rollout import Sampler

    cfg = PRESETS["smoke"]()
    cfg.network = NetworkConfig(max_team_size=cfg.network.max_team_size)  # stage-1 widths and depth
    cfg.amp.hidden_sizes = [1024, 512]  # the stage-1 discriminators
    torch.manual_seed(0)
    sampler = Sampler(cfg)
    inputs = []
    for _ in range(2):  # observations along the episodes, not only the reset states
        sampler.collect()
        inputs.append(sampler._flat_obs()[0])
    return sampler, inputs


def _roundtrip(state, dtype):
    blob, fmt = encode_state_dict(cast_for_inference(state, dtype))
    return blob, decode_state_dict(blob, fmt)


@pytest.mark.parametrize("dtype", sorted(TOLERANCE))
def test_actions_and_log_probs_within_the_stated_tolerance(sampled, dtype):
    sampler, inputs = sampled
    mean_tol, logp_tol, rel_tol = TOLERANCE[dtype]
    full = sampler.policy
    blob32, _ = encode_state_dict(full.inference_state_dict())
    blob, state = _roundtrip(full.inference_state_dict(), dtype)
    assert len(blob) < 0.55 * len(blob32)  # the matrices are nearly all the bytes
    assert state["obs_normalizer.norms.proprio.mean"].dtype == torch.float64  # statistics untouched
    assert state["actor.head.0.weight"].dtype == getattr(torch, dtype)
    low = copy.deepcopy(full)
    low.load_inference_state_dict(state)
    assert all(p.dtype == torch.float32 for p in low.parameters())  # inference stays float32
    std = math.exp(float(full.log_std))
    g = torch.Generator().manual_seed(1)
    for inp in inputs:
        a, b = full.act(inp, deterministic=True), low.act(inp, deterministic=True)
        assert float((a.mean - b.mean).abs().max()) / std <= mean_tol
        sampled_actions = full.act(inp, generator=g).actions
        with torch.no_grad():
            lp32, v32, _ = full.evaluate(inp, sampled_actions)
            lp, v, _ = low.evaluate(inp, sampled_actions)
        assert float((lp32 - lp).abs().max()) <= logp_tol
        assert float((a.values - b.values).abs().max()) <= rel_tol * float(a.values.abs().max())
    assert float(full.log_std) == float(low.log_std)


@pytest.mark.parametrize("dtype", sorted(TOLERANCE))
def test_style_rewards_within_the_stated_tolerance(sampled, dtype):
    import numpy as np

    from teamhoi.motion.dataset import MotionDataset

    sampler, _ = sampled
    rel_tol = TOLERANCE[dtype][2]
    cfg = sampler.cfg
    windows = torch.as_tensor(
        MotionDataset.from_yaml(cfg.motion_path(cfg.amp.far_motions)).sample_windows(512, np.random.default_rng(0))
    )
    d_np = torch.rand(len(windows), 5, generator=torch.Generator().manual_seed(2))
    full = sampler.discriminators
    _, state = _roundtrip(full.state_dict(), dtype)
    low = copy.deepcopy(full)
    low.load_state_dict(state)
    r32, r = full.style_reward(windows, d_np), low.style_reward(windows, d_np)
    spread = float(r32.max() - r32.min()) or 1.0
    assert float((r32 - r).abs().max()) <= rel_tol * spread
