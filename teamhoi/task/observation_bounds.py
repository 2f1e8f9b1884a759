"""What the observations of a run can reach: per-element bounds |x| <= b derived from the body
and the task (docs/reliability.md "Poisoning guard"; issue 32 item 3).

A receiver of observations (the learner and discriminator services) refuses a chunk whose
values leave these bounds, and the learner measures how far a chunk strays from its
observation normaliser against them (`ObservationNormalizer.outlier_scores`). One bound for
all (1e4) let a caller place values 1000 standard deviations away from the statistics; here
each element is bounded by what produces it, with a margin:

- rotations as 6D (tangent-normal, spec 4.1 / 6) are unit vectors: |x| <= 1;
- angles (teammate angle, root heading): |x| <= pi;
- body positions relative to the root: at most the longest chain of the skeleton's rigid
  links (`humanoid_spec.BODY_OFFSETS`, hinge joints cannot stretch it) x BODY_MARGIN; the
  mover's hands by its construction;
- root height: ROOT_HEIGHT_MAX (a humanoid jumps well below it; physics does not launch it);
- velocities: what the physics can reach with a margin (LINEAR_SPEED_MAX,
  ANGULAR_SPEED_MAX for the humanoid, x VELOCITY_MARGIN of the mover's actuated limits);
  measured under random actions (tests/unit/test_task_observation_bounds.py): humanoid body
  velocities about 5 m/s and 41 rad/s, far inside;
- positions in the world (agents, table): the spawn circle (8 m, spec 3) plus the farthest
  goal (10 m) plus travelling the whole episode at TRAVEL_MARGIN x the body's top speed;
  relative positions (object token, teammate offsets, hand vectors) twice that plus the
  largest table;
- the goal token: the reach above times the stage's goal multiplier;
- AMP frames (spec 6): the same figures per feature slice, capped by the configured agent
  frame clip.

Each body's proprio bounds and top speed are its simulation's (`AgentBody.proprio_bounds`,
`travel_speed`; the figures in teamhoi.sim.reach). Pure data and numpy: no sockets, no MuJoCo
model is built.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from teamhoi.constants import EPISODE_LENGTH, GOAL_DIM, GOAL_DISTANCE_RANGE, OBJECT_DIM, TEAMMATE_DIM, goal_multiplier
from teamhoi.sim import humanoid_spec as hs
from teamhoi.sim.bodies import body_class
from teamhoi.sim.reach import ANGULAR_SPEED_MAX, EPS, LINEAR_SPEED_MAX, ROOT_HEIGHT_MAX, skeleton_extent
from teamhoi.sim.tables import load_table

TRAVEL_MARGIN = 2.0
SPAWN_RADIUS = 8.0  # spec 3 (teamhoi.task.env.SPAWN_RADIUS)
GOAL_DISTANCE_MAX = GOAL_DISTANCE_RANGE[1]  # spec 3
CONTROL_DT = 1.0 / 30.0  # spec 1


@dataclass(frozen=True)
class ObservationBounds:
    """|x| <= bound per element (arrays over the last axis; scalars for columns whose
    elements share one figure)."""

    proprio: np.ndarray  # (P,)
    object: np.ndarray  # (201,)
    goal: np.ndarray  # (3,)
    teammates: np.ndarray  # (9,)
    amp_frame: np.ndarray  # (125,) one AMP frame (spec 6)
    table_pose: np.ndarray  # (7,) position | quaternion
    agent_roots: np.ndarray  # (4,) position | heading yaw
    hand_vectors: float
    distance: float  # d_np of the AMP windows: table distances
    reach: float  # world positions: |xy| of any agent or table

    def part(self, name: str) -> np.ndarray:
        """The bound of an observation part (teamhoi.constants.OBS_PARTS)."""
        return getattr(self, name)


def _amp_frame(extent: float, clip: float | None) -> np.ndarray:
    b = np.concatenate(
        [
            [ROOT_HEIGHT_MAX],
            np.full(6, 1.0 + EPS),
            np.full(3, LINEAR_SPEED_MAX),
            np.full(3, ANGULAR_SPEED_MAX),
            np.full(6 * hs.NUM_JOINTS, 1.0 + EPS),
            np.full(hs.NUM_DOF, 2 * ANGULAR_SPEED_MAX),
            np.full(3 * len(hs.KEY_BODY_NAMES), extent),
        ]
    )
    return np.minimum(b, clip) if clip is not None else b


def _largest_table_radius(tables: list[str]) -> float:
    return max(0.5 * math.hypot(*load_table(t).size) for t in tables)


def observation_bounds(cfg, proprio_dim: int) -> ObservationBounds:
    """The bounds of a run (`TrainConfig`): its body, stage, episode length, tables and AMP
    frame clip. `proprio_dim` must be the body's (a mismatch is a configuration error)."""
    envs = cfg.envs
    extent = skeleton_extent()
    body = body_class(envs.body)
    proprio, speed = body.proprio_bounds(), body.travel_speed
    clip = cfg.amp.agent_frame_clip if body.has_amp and cfg.amp.enabled else None
    if proprio.shape[0] != proprio_dim:
        raise ValueError(
            f"observation_bounds: the {envs.body} body has {proprio.shape[0]} proprio values, the "
            f"network expects {proprio_dim}"
        )
    steps = envs.episode_length if envs.episode_length is not None else EPISODE_LENGTH[envs.stage]
    reach = SPAWN_RADIUS + GOAL_DISTANCE_MAX + TRAVEL_MARGIN * speed * steps * CONTROL_DT
    table = _largest_table_radius(list(envs.tables))
    relative = 2 * reach + table + extent  # any point of the scene seen from any agent
    gm = max(1.0, goal_multiplier(envs.stage))
    return ObservationBounds(
        proprio=proprio,
        object=np.full(OBJECT_DIM, relative),
        goal=np.full(GOAL_DIM, gm * (2 * reach + ROOT_HEIGHT_MAX + extent)),
        teammates=np.concatenate([[math.pi + EPS], np.full(2, 2 * reach), np.full(TEAMMATE_DIM - 3, 1.0 + EPS)]),
        amp_frame=_amp_frame(extent, clip),
        table_pose=np.concatenate([np.full(3, reach), np.full(4, 1.0 + EPS)]),
        agent_roots=np.concatenate([np.full(3, reach), [math.pi + EPS]]),
        hand_vectors=relative,
        distance=relative,
        reach=reach,
    )
