"""What a body's physics can reach, with margins: the figures the per-element observation
bounds of teamhoi.task.observation_bounds are built from (docs/reliability.md "Poisoning
guard"). Each body's own proprio bounds and top speed are its simulation's
(`AgentBody.proprio_bounds`, `AgentBody.travel_speed`); these are the figures they share with
the task's bounds. Pure numpy, no MuJoCo."""

from __future__ import annotations

import numpy as np

from teamhoi.sim import humanoid_spec as hs

EPS = 1e-3  # rounding of float32 unit vectors and angles
BODY_MARGIN = 1.25
ROOT_HEIGHT_MAX = 3.0  # m; standing root 0.89 m (spec 1)
LINEAR_SPEED_MAX = 100.0  # m/s of any humanoid body
ANGULAR_SPEED_MAX = 500.0  # rad/s of any humanoid body; joint velocities: twice (relative of two bodies)
VELOCITY_MARGIN = 4.0  # x the mover's actuated limits


def longest_chain() -> float:
    """Upper bound of any humanoid body's distance from the root: the sum of the link offsets
    on its path to the root (the triangle inequality; the links are rigid)."""
    lengths = np.zeros(hs.NUM_BODIES)
    for b in range(1, hs.NUM_BODIES):
        lengths[b] = lengths[hs.BODY_PARENTS[b]] + float(np.linalg.norm(hs.BODY_OFFSETS[b]))
    return float(lengths.max())


def skeleton_extent() -> float:
    """How far any body part of an agent reaches from its root, with the margin."""
    return BODY_MARGIN * longest_chain()
