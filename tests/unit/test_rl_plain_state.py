"""Sampler state as plain data (teamhoi.rl.plain_state): a checkpoint's environments load
with `torch.load(weights_only=True)` and nothing else; a restored sampler continues
bit-exactly; checkpoints that pickled the environments are refused for --resume; only
teamhoi classes can ever be named."""

from __future__ import annotations

import io
import pickle

import numpy as np
import pytest
import torch
from tiny_settings import TINY_NETWORK

from teamhoi.rl import plain_state

CFG = [
    "envs.team_sizes=[2]",
    "envs.team_size_share=null",
    "envs.tables=[square]",
    "envs.envs_per_group=2",
    "envs.episode_length=10",
    "ppo.horizon=4",
    *TINY_NETWORK,
    "network.max_team_size=4",
    "envs.eval_team_sizes=[]",
]


def _sampler():
    from teamhoi.config import load_config
    from teamhoi.rl.rollout import Sampler

    return Sampler(load_config("mover_formation", overrides=CFG))


def _weights_only_roundtrip(obj):
    from teamhoi.train.checkpoint import safe_globals

    buf = io.BytesIO()
    torch.save(obj, buf)
    buf.seek(0)
    with torch.serialization.safe_globals(safe_globals()):
        return torch.load(buf, weights_only=True)


def test_restored_sampler_continues_bit_exactly():
    a = _sampler()
    a.collect()  # mid-episode
    state = _weights_only_roundtrip(a.state_dict())
    assert not isinstance(state["envs"], bytes)
    b = _sampler()
    b.load_state_dict(state)
    b.set_policy(a.policy.state_dict(), a.policy_version)  # the weights come from the learner
    ra, rb = a.collect(), b.collect()
    for ca, cb in zip(ra.chunks, rb.chunks):
        for name in ("obs_proprio", "obs_object", "actions", "log_probs", "rewards", "dones", "bootstrap_values"):
            np.testing.assert_array_equal(getattr(ca, name), getattr(cb, name), err_msg=name)


def test_pickled_environments_are_refused_with_a_clear_message():
    s = _sampler()
    state = s.state_dict()
    state["envs"] = pickle.dumps([1, 2, 3])  # what checkpoints before plain state held
    with pytest.raises(ValueError, match=r"sampler\.envs: .*pickled.*--init-from"):
        s.load_state_dict(state)


def test_only_teamhoi_classes_are_named():
    class Foreign:
        pass

    with pytest.raises(plain_state.PlainStateError, match="cannot be stored"):
        plain_state.capture(Foreign())
    evil = {"__plain__": "object", "id": 0, "class": "os:system", "fields": {}}
    with pytest.raises(plain_state.PlainStateError, match="only teamhoi classes"):
        plain_state.restore(evil)


def test_aliases_and_types_survive():
    shared = np.arange(3.0)
    rng = np.random.default_rng(5)
    obj = {"a": shared, "b": shared, "t": (1, np.float32(2.5)), "r": rng, 3: [np.empty((0, 2))]}
    back = plain_state.restore(_weights_only_roundtrip(plain_state.capture(obj)))
    assert back["a"] is back["b"] and back["t"][1].dtype == np.float32 and isinstance(back["t"], tuple)
    assert back[3][0].shape == (0, 2)
    assert back["r"].random() == rng.random()
