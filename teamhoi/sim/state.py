"""Typed, batched simulator state shared by the task, the AMP features and the trainer.

Arrays are numpy, float32 unless said, batched over E environments of ONE team size n.
Quaternions are (x, y, z, w) (spec conventions); world frame, z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class BodyState:
    """Kinematic state of every humanoid body of every agent, after a physics step."""

    body_pos: np.ndarray  # (E, n, 15, 3) world positions of the 15 bodies, body 0 = root
    body_quat: np.ndarray  # (E, n, 15, 4) world rotations (x, y, z, w)
    body_lin_vel: np.ndarray  # (E, n, 15, 3) world linear velocities
    body_ang_vel: np.ndarray  # (E, n, 15, 3) world angular velocities
    dof_pos: np.ndarray  # (E, n, 28) hinge angles in DoF order (teamhoi.sim.humanoid_spec)
    dof_vel: np.ndarray  # (E, n, 28) hinge rates

    @property
    def root_pos(self) -> np.ndarray:
        return self.body_pos[:, :, 0]

    @property
    def root_quat(self) -> np.ndarray:
        return self.body_quat[:, :, 0]


@dataclass
class TableState:
    """Pose and velocity of the table of each environment."""

    pos: np.ndarray  # (E, 3) centre of the top, world
    quat: np.ndarray  # (E, 4) (x, y, z, w)
    lin_vel: np.ndarray  # (E, 3)
    ang_vel: np.ndarray  # (E, 3)
