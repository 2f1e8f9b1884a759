"""ppo.values_from='learner' (issue 36, "actors nearer the physics"): samplers run the actor
alone and the learner evaluates the critic on the chunk's observations before its update.
Real MuJoCo humanoid environments (the smoke preset, AMP on) and the real learner: the
actions, log-probs, rewards and observations are the same bits as with the sampler's
critic, the learner's values agree with the sampler's to float rounding, and so does the
update; a lagged setup is refused."""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest
import torch

from teamhoi.config import load_config
from teamhoi.rl.batch import RolloutChunk
from teamhoi.rl.rollout import Sampler, build_actor_critic
from teamhoi.schema import ConfigError
from teamhoi.train.core import build_ppo_learner

# Columns a learner-valued sampler writes exactly as a sampler-valued one does: all but values.
SAME_BITS = (
    "obs_proprio",
    "obs_object",
    "obs_goal",
    "obs_teammates",
    "actions",
    "log_probs",
    "task_rewards",
    "style_rewards",
    "rewards",
    "dones",
    "bootstrap_values",
    "amp_windows",
)


def _config(values_from: str):
    return load_config("smoke", overrides=[f"ppo.values_from={values_from}", "ppo.horizon=6"])


def _sample(values_from: str) -> tuple[list[RolloutChunk], Sampler]:
    """Two collects of a fresh sampler whose critic gives clearly non-zero values."""
    cfg = _config(values_from)
    torch.manual_seed(0)  # the discriminators' initial weights (the style reward)
    sampler = Sampler(cfg)
    torch.manual_seed(3)
    model = build_actor_critic(cfg, sampler.obs_dims.proprio, sampler.action_dim)
    with torch.no_grad():
        for p in model.critic.parameters():
            p.add_(0.2 * torch.randn_like(p))
    sampler.set_policy(model.inference_state_dict(), 0)
    chunks = sampler.collect().chunks + sampler.collect().chunks
    return chunks, sampler


@pytest.fixture(scope="module")
def both():
    return _sample("sampler"), _sample("learner")


def test_sampler_without_the_critic_samples_the_same_bits(both):
    (ref, _), (lrn, _) = both
    assert len(ref) == len(lrn) == 4
    for a, b in zip(ref, lrn):
        for name in SAME_BITS:
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert np.abs(a.values).max() > 0.05, "the reference critic must give non-zero values"
        assert not b.values.any(), "a learner-valued sampler sends zeros as values"


def _learner(sampler: Sampler):
    """A learner of the sampler's run holding the weights it sampled with (version 0)."""
    return build_ppo_learner(sampler.cfg, copy.deepcopy(sampler.policy), "cpu")


def test_learner_values_are_the_samplers_and_the_update_agrees(both):
    (ref, sampler_ref), (lrn, sampler_lrn) = both
    learner_ref, learner_lrn = _learner(sampler_ref), _learner(sampler_lrn)
    for a, b in zip(ref, lrn[:2]):  # the first collect's chunks: version 0, as the learner
        valued = learner_lrn.with_critic_values(b)
        np.testing.assert_allclose(valued.values, a.values, rtol=1e-5, atol=1e-6)
    # Adam would blow the rounding of gradients that are ~0 by symmetry (the key biases) up
    # to the learning rate, so the update is compared by its statistics, not its weights.
    ref_stats, lrn_stats = learner_ref.update(ref[:2]), learner_lrn.update(lrn[:2])
    assert ref_stats.policy_version == lrn_stats.policy_version == 1
    for key in ("value_loss", "policy_loss", "explained_variance", "advantage_std_before", "return_mean"):
        assert getattr(lrn_stats, key) == pytest.approx(getattr(ref_stats, key), rel=1e-4, abs=1e-6), key


def test_a_chunk_of_another_version_is_refused(both):
    _, (lrn, sampler) = both
    stale = replace(lrn[0], policy_version=5)
    with pytest.raises(ValueError, match="policy version 5 reached the learner at version 0"):
        _learner(sampler).update([stale])


def test_values_from_learner_needs_policy_lag_0():
    with pytest.raises(ConfigError, match="ppo.values_from='learner' needs max_policy_lag 0"):
        load_config("smoke", overrides=["ppo.values_from=learner", "max_policy_lag=1"])
