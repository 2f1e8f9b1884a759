"""The lean wire changes no training number (issue #27 item 3): one PPO update and one
discriminator update from chunks that went through the wire (object state instead of the
object token and teammate cues, AMP frames instead of windows) equal, bit for bit, those
from the sampler's chunks themselves, the input of the single-process trainer (which never
uses the wire). Resets inside the chunk and teams of 1 and 3 are covered."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from services.wire.codec import ChunkMeta, amp_to_proto, chunk_to_proto, proto_to_amp, proto_to_chunk
from services.wire.limits import InputLimits, service_chunk_spec
from teamhoi.config import load_config
from teamhoi.rl.rollout import Sampler, build_actor_critic
from teamhoi.train.core import build_discriminator_learner, build_ppo_learner, seed_everything


def _through_the_wire(msg):
    out = type(msg)()
    out.ParseFromString(msg.SerializeToString())
    return out


def _state_bits(state: dict) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy().copy() for k, v in state.items() if isinstance(v, torch.Tensor)}


def test_lean_wire_update_equals_in_process_update(tmp_path):
    cfg = load_config(
        "smoke",
        overrides=[
            "envs.team_sizes=[1, 3]",
            "network.max_team_size=3",
            "envs.episode_length=5",
            f"output_dir={tmp_path}",
        ],
    )
    seed_everything(cfg.seed)
    sampler = Sampler(cfg)
    chunks = sampler.collect().chunks
    assert any(c.dones[:-1].any() for c in chunks), "no reset inside the chunks: the test would miss resets"

    spec = service_chunk_spec(cfg, sampler.obs_dims.proprio, sampler.action_dim, cfg.network.log_std, InputLimits())
    learner_in, disc_in = [], []
    for c in chunks:
        meta = ChunkMeta(actor_id="actor-0", env_group=f"n{c.team_size}/{c.table}")
        msg = chunk_to_proto(c, meta)
        assert not msg.HasField("obs_object") and msg.HasField("table_pose")  # the lean form travelled
        learner_in.append(proto_to_chunk(_through_the_wire(msg), spec))
        w = proto_to_amp(_through_the_wire(amp_to_proto(c, meta)), spec)
        disc_in.append(dataclasses.replace(c, amp_windows=w.amp_windows, np_dist_windows=w.np_dist_windows))

    for c, d in zip(chunks, learner_in):  # the same bits reach the learner
        for name in ("obs_object", "obs_teammates", "obs_proprio", "actions", "rewards"):
            assert np.array_equal(getattr(c, name), getattr(d, name)), name
    for c, d in zip(chunks, disc_in):
        assert np.array_equal(c.amp_windows, d.amp_windows) and np.array_equal(c.np_dist_windows, d.np_dist_windows)

    def ppo_after(batch):
        seed_everything(cfg.seed)
        model = build_actor_critic(cfg, sampler.obs_dims.proprio, sampler.action_dim)
        build_ppo_learner(cfg, model, "cpu").update(batch)
        return _state_bits(model.state_dict())

    def disc_after(batch):
        seed_everything(cfg.seed)
        disc = build_discriminator_learner(cfg, "cpu")
        disc.update_from_chunks(batch)
        return _state_bits(disc.model.state_dict())

    for reference, lean in ((ppo_after(chunks), ppo_after(learner_in)), (disc_after(chunks), disc_after(disc_in))):
        assert reference.keys() == lean.keys()
        for k in reference:
            assert np.array_equal(reference[k], lean[k]), k
    # and the update moved the weights (the comparison is not of two untouched models)
    seed_everything(cfg.seed)
    fresh = _state_bits(build_actor_critic(cfg, sampler.obs_dims.proprio, sampler.action_dim).state_dict())
    assert any(not np.array_equal(fresh[k], v) for k, v in ppo_after(chunks).items())
