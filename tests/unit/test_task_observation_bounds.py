"""Observation bounds from the body and the task (teamhoi.task.observation_bounds, issue 32
item 3): real rollouts under the initial (random) policy stay well inside them, and they are
tight where the figures are exact (unit vectors, the skeleton's rigid links)."""

from __future__ import annotations

import numpy as np
import pytest

from teamhoi.config import load_config
from teamhoi.rl.rollout import Sampler
from teamhoi.sim import humanoid_spec as hs
from teamhoi.sim.reach import BODY_MARGIN, longest_chain
from teamhoi.task.observation_bounds import observation_bounds

# An honest rollout uses at most this fraction of any element's bound, except where the bound
# is an exact figure (unit vectors <= 1, angles <= pi) or the AMP agent frame clip (reached by
# construction).
HONEST_FRACTION = 0.5
EXACT = np.pi + 1e-3


def test_longest_chain_is_the_hand_s():
    # pelvis -> torso -> upper arm -> lower arm -> hand (spec 1 offsets)
    o = hs.BODY_OFFSETS
    hand = sum(np.linalg.norm(o[b]) for b in (1, 3, 4, 5))
    assert longest_chain() == pytest.approx(hand) and 1.0 < hand < 1.1


@pytest.mark.parametrize("body", ["humanoid", "mover"])
def test_rollouts_stay_inside_the_bounds(body):
    over = ["torch_threads=1", "envs.envs_per_group=4"] + (
        ["envs.body=mover", "amp.enabled=false"] if body == "mover" else []
    )
    cfg = load_config("smoke", None, over)
    sampler = Sampler(cfg)
    b = observation_bounds(cfg, sampler.obs_dims.proprio)
    assert b.proprio.shape == (sampler.obs_dims.proprio,)
    worst: dict[str, float] = {}
    for _ in range(3):
        for c in sampler.collect().chunks:
            cols = {
                "obs_proprio": (c.obs_proprio, b.proprio),
                "obs_object": (c.obs_object, b.object),
                "obs_goal": (c.obs_goal, b.goal),
                "obs_teammates": (c.obs_teammates, b.teammates),
            }
            if c.table_pose is not None:
                cols.update(
                    table_pose=(c.table_pose, b.table_pose),
                    agent_roots=(c.agent_roots, b.agent_roots),
                    hand_vectors=(c.hand_vectors, b.hand_vectors),
                )
            if c.amp_windows is not None:
                frames = c.amp_windows.reshape(*c.amp_windows.shape[:-1], 5, 125)
                cols.update(amp_frame=(frames, b.amp_frame), np_dist=(c.np_dist_windows, b.distance))
            for name, (x, bound) in cols.items():
                if x.size:
                    bound = np.broadcast_to(bound, x.shape[-1:])
                    limit = np.where(bound <= EXACT, 1.0, 1.0 if name == "amp_frame" else HONEST_FRACTION)
                    frac = np.abs(x).reshape(-1, x.shape[-1]).max(0) / bound / limit
                    worst[name] = max(worst.get(name, 0.0), float(frac.max()))
    assert max(worst.values()) <= 1.0, worst
    # the tight figures: unit-vector 6D rotations are bounded by 1 (+ rounding)
    if body == "humanoid":
        assert b.proprio[43:133].max() < 1.01 and b.proprio[1:43].max() == pytest.approx(BODY_MARGIN * longest_chain())


def test_proprio_width_must_be_the_body_s():
    cfg = load_config("smoke", None, [])
    with pytest.raises(ValueError, match="proprio values"):
        observation_bounds(cfg, 11)
