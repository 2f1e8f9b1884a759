"""Typed, batched simulator state shared by the task, the AMP features and the trainer.

Arrays are numpy, float32 unless said, batched over E environments of ONE team size n.
Quaternions are (x, y, z, w) (spec conventions); world frame, z up.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


def _write_rows(dst: object, envs: np.ndarray, src: object) -> None:
    """dst.f[envs] = src.f for every array field f of a state dataclass (rows of a reset
    subset written back into the full batch)."""
    for f in dataclasses.fields(dst):
        getattr(dst, f.name)[envs] = getattr(src, f.name)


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

    def concat(self, other: BodyState) -> BodyState:
        """The rows of self followed by the rows of other."""
        return BodyState(
            *(np.concatenate([getattr(self, f.name), getattr(other, f.name)]) for f in dataclasses.fields(self))
        )

    def write_rows(self, envs: np.ndarray, sub: BodyState) -> None:
        _write_rows(self, envs, sub)


@dataclass
class TableState:
    """Pose and velocity of the table of each environment."""

    pos: np.ndarray  # (E, 3) centre of the top, world
    quat: np.ndarray  # (E, 4) (x, y, z, w)
    lin_vel: np.ndarray  # (E, 3)
    ang_vel: np.ndarray  # (E, 3)

    def write_rows(self, envs: np.ndarray, sub: TableState) -> None:
        _write_rows(self, envs, sub)


@dataclass
class AgentKinematics:
    """What the task reads of the agents after a step, for every body kind
    (teamhoi.sim.body.AgentBody.kinematics)."""

    root_pos: np.ndarray  # (E, n, 3)
    root_quat: np.ndarray  # (E, n, 4) xyzw
    hand_pos: np.ndarray  # (E, n, 2, 3) left first
    # (E, n, P) the body's own proprioception, or None for a body with a skeleton (`body`),
    # whose spec 4.1 proprioception the task computes from it (once per step, when observed)
    proprio: np.ndarray | None
    body: BodyState | None  # the AMP humanoid's 15 bodies; None for a body without a skeleton

    def write_rows(self, envs: np.ndarray, sub: AgentKinematics) -> None:
        """Write the rows of `sub` (environments `envs`, e.g. just reset) into this batch."""
        for name in ("root_pos", "root_quat", "hand_pos"):
            getattr(self, name)[envs] = getattr(sub, name)
        if self.proprio is not None:
            self.proprio[envs] = sub.proprio
        if self.body is not None:
            self.body.write_rows(envs, sub.body)
