"""The humanoid body in a batch of E MuJoCo environments: PD targets, state, reset poses.

`HumanoidBatch` is the AMP humanoid's implementation of teamhoi.sim.body.AgentBody. All E
environments share one MjModel (one team size and table) and each has its own MjData.
Reading is vectorised: the raw state buffers (teamhoi.sim.raw_state) hold every MjData's
fields, then every body of every agent is gathered with numpy fancy indexing; there is no
per-agent Python loop.

Time stepping (spec 1: 30 Hz control; "any MuJoCo step that is stable ... must be measured").
Humanoid: timestep 1/180 s, 6 substeps per control step, integrator `implicitfast` (the PD
damping kv of the position actuators is integrated implicitly; the stiffness kp is not),
pyramidal cone, Newton solver. 1/120 s diverges under random actions and 1/150 s is close
to the edge; 1/180 s keeps a margin for policies that explore far more violently than a
trained one (the measurements: docs/results/README.md, "Humanoid physics step").

The stiff light links (e.g. ankle x: kp 400 on ~0.011 kg m^2 incl. armature, omega * dt
= 1.6 at 1/120 s) are what limit the step: PhysX integrates its PD drives implicitly,
MuJoCo only the damping. The reference runs physics at 120 Hz. Stability is re-checked by
tests/unit/test_sim_stability.py and speed by `teamhoi bench env`. The mover test body
uses its own, coarser setting (teamhoi.sim.mover).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import mujoco
import numpy as np

from teamhoi.constants import BODIES, BodyKind
from teamhoi.sim import humanoid_spec as hs
from teamhoi.sim.body import AgentBody, replay_kinematics
from teamhoi.sim.raw_state import RawStateBuffers, refresh_kinematics, wxyz_to_xyzw
from teamhoi.sim.reach import ANGULAR_SPEED_MAX, EPS, LINEAR_SPEED_MAX, ROOT_HEIGHT_MAX, skeleton_extent
from teamhoi.sim.scene import HumanoidLayout, PhysicsSetting, humanoid_layout, humanoid_spec
from teamhoi.sim.state import AgentKinematics, BodyState

HUMANOID_PHYSICS = PhysicsSetting(1.0 / 180.0, 6, int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST))
# Self proprioception (spec 4.1): root height, 14 non-root body positions, 15 rotations as 6D,
# 15 linear and 15 angular velocities (teamhoi.task.observations.proprio computes it).
HUMANOID_PROPRIO_DIM = 1 + 3 * (hs.NUM_BODIES - 1) + 6 * hs.NUM_BODIES + 3 * hs.NUM_BODIES + 3 * hs.NUM_BODIES


def yaw_quat_wxyz(yaw: np.ndarray) -> np.ndarray:
    """(..., 4) MuJoCo quaternion of a rotation by `yaw` about z."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    q = np.zeros(half.shape + (4,))
    q[..., 0] = np.cos(half)
    q[..., 3] = np.sin(half)
    return q


def body_contact_forces(model: mujoco.MjModel, data: mujoco.MjData, body_ids: np.ndarray) -> np.ndarray:
    """|contact force| (N) on each of `body_ids` (any shape) in one environment.

    mj_rnePostConstraint fills cfrc_ext (external force on each body from contacts, com-based:
    torque then force); the force part's norm is the net contact force, which is what the
    reference's fall test reads (spec 3). Called only for environments that already meet the
    height part of the fall test, so its cost stays off the common path.
    """
    mujoco.mj_rnePostConstraint(model, data)
    return np.linalg.norm(data.cfrc_ext[body_ids, 3:], axis=-1)


@dataclass
class HumanoidBatch(AgentBody):
    """The n humanoids of E environments sharing one model (AgentBody "humanoid")."""

    kind: ClassVar[BodyKind] = BODIES["humanoid"]
    name: ClassVar[str] = kind.name
    physics: ClassVar[PhysicsSetting] = HUMANOID_PHYSICS
    action_dim: ClassVar[int] = kind.action_dim  # hs.NUM_DOF (tests/unit/test_constants.py)
    proprio_dim: ClassVar[int] = kind.proprio_dim  # HUMANOID_PROPRIO_DIM
    # spec 10: hands and forearms count as touching the table
    touch_body_names: ClassVar[tuple[str, ...]] = ("left_hand", "right_hand", "left_lower_arm", "right_lower_arm")
    has_amp: ClassVar[bool] = kind.has_amp
    travel_speed: ClassVar[float] = 10.0  # m/s, a sprinter's; the carrying task walks at about 1 m/s

    model: mujoco.MjModel
    layout: HumanoidLayout
    num_envs: int

    @staticmethod
    def proprio_bounds() -> np.ndarray:
        # root height | body positions relative to the root | rotations 6D | linear and angular velocities
        n = hs.NUM_BODIES
        return np.concatenate(
            [
                [ROOT_HEIGHT_MAX],
                np.full(3 * (n - 1), skeleton_extent()),
                np.full(6 * n, 1.0 + EPS),
                np.full(3 * n, LINEAR_SPEED_MAX),
                np.full(3 * n, ANGULAR_SPEED_MAX),
            ]
        )

    @staticmethod
    def agent_spec() -> mujoco.MjSpec:
        return humanoid_spec()

    @classmethod
    def create(cls, model: mujoco.MjModel, team_size: int, num_envs: int) -> HumanoidBatch:
        return cls(model=model, layout=humanoid_layout(model, team_size), num_envs=num_envs)

    @staticmethod
    def scene_layout(model: mujoco.MjModel, team_size: int) -> HumanoidLayout:
        return humanoid_layout(model, team_size)

    @staticmethod
    def replay_arrays(model: mujoco.MjModel, layout: HumanoidLayout, qpos: np.ndarray) -> dict[str, np.ndarray]:
        """Root (free joint), hinge angles and the 15 bodies' world poses (a team rollout of
        teamhoi.motion.formats.npz)."""
        T, n = qpos.shape[0], layout.team_size
        xpos, xquat = replay_kinematics(model, qpos, layout.body_ids)
        root = qpos[:, layout.root_qpos[:, None] + np.arange(7)]  # (T, n, 7) free joints
        return {
            "root_pos": root[..., :3],
            "root_quat": wxyz_to_xyzw(root[..., 3:]),
            "dof_pos": qpos[:, layout.hinge_qpos].reshape(T, n, -1),
            "body_pos": xpos,
            "body_quat": wxyz_to_xyzw(xquat),
        }

    @staticmethod
    def scene_names() -> dict[str, np.ndarray]:
        return {"dof_names": np.array(hs.DOF_NAMES), "body_names": np.array(hs.BODY_NAMES)}

    def __post_init__(self) -> None:
        self.scale, self.offset = hs.pd_action_scale_offset()
        act = self.layout.actuator_ids.ravel()
        # Actuators are compiled agent by agent in DOF order, so ctrl is normally exactly
        # the flattened (n, 28) target; keep the general gather for any other ordering.
        self._ctrl_contiguous = bool(np.array_equal(act, np.arange(act.size)) and act.size == self.model.nu)
        self._act_flat = act
        n = self.layout.team_size
        self._body_flat = self.layout.body_ids.ravel()
        self._exempt = np.zeros(hs.NUM_BODIES, dtype=bool)
        self._exempt[list(hs.FALL_EXEMPT_BODY_IDS)] = True
        self._fall_height = np.full(hs.NUM_BODIES, 0.2)  # spec 3
        self._fall_height[hs.HEAD_BODY_ID] = 0.3
        self._non_exempt_ids = self.layout.body_ids[:, ~self._exempt]  # (n, 11)
        self._n = n

    def pd_targets(self, actions: np.ndarray) -> np.ndarray:
        """target = offset + scale * a (spec 1), a clipped to [-1, 1]; (E, n, 28)."""
        a = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
        return self.offset + self.scale * a

    def apply_actions(
        self, datas: list[mujoco.MjData], actions: np.ndarray, raw: RawStateBuffers | None = None
    ) -> None:
        """PD targets of the actions into every MjData (`raw` unused: the targets need no state)."""
        targets = self.pd_targets(actions).reshape(len(datas), -1)
        for e, d in enumerate(datas):
            if self._ctrl_contiguous:
                d.ctrl[:] = targets[e]
            else:
                d.ctrl[self._act_flat] = targets[e]

    def body_state(self, raw: RawStateBuffers) -> BodyState:
        E, n = raw.xpos.shape[0], self._n
        ids = self.layout.body_ids
        lin, ang = raw.body_velocities(ids)
        return BodyState(
            body_pos=raw.xpos[:, ids].astype(np.float32),
            body_quat=wxyz_to_xyzw(raw.xquat[:, ids]).astype(np.float32),
            body_lin_vel=lin.astype(np.float32),
            body_ang_vel=ang.astype(np.float32),
            dof_pos=raw.qpos[:, self.layout.hinge_qpos].astype(np.float32).reshape(E, n, hs.NUM_DOF),
            dof_vel=raw.qvel[:, self.layout.hinge_dof].astype(np.float32).reshape(E, n, hs.NUM_DOF),
        )

    def kinematics(self, raw: RawStateBuffers) -> AgentKinematics:
        """Root, heading and hands of the 15-body state; the proprioception is left to the
        task (teamhoi.task.observations.proprio of `body`, computed when observed)."""
        body = self.body_state(raw)
        return AgentKinematics(
            root_pos=body.root_pos,
            root_quat=body.root_quat,
            hand_pos=self.hand_pos(body),
            proprio=None,
            body=body,
        )

    def hand_pos(self, body: BodyState) -> np.ndarray:
        """(E, n, 2, 3) hand positions, hand 0 = LEFT (docs/INTERFACES.md)."""
        return body.body_pos[:, :, list(hs.HAND_BODY_IDS)]

    def fallen(self, datas: list[mujoco.MjData], kin: AgentKinematics) -> np.ndarray:
        """(E,) spec 3 fall test of any agent: a non-foot/non-hand body with contact force
        > 0.1 N AND a non-foot/non-hand body below its height (0.2 m; head 0.3 m), per agent.
        """
        low = (kin.body.body_pos[..., 2] < self._fall_height) & ~self._exempt  # (E, n, 15)
        low_agent = low.any(axis=-1)  # (E, n)
        out = np.zeros(self.num_envs, dtype=bool)
        for e in np.flatnonzero(low_agent.any(axis=1)):
            force = body_contact_forces(self.model, datas[e], self._non_exempt_ids)  # (n, 11)
            touching = (force > 0.1).any(axis=-1)
            out[e] = bool((touching & low_agent[e]).any())
        return out

    def write_reset(self, data: mujoco.MjData, root_xy: np.ndarray, yaw: np.ndarray, table_pos: np.ndarray) -> None:
        """Spec 1/3 initial state: default pose (zero hinges), root at (x, y, 0.89), yaw,
        zero velocities; the table upright at `table_pos`, at rest."""
        mujoco.mj_resetData(self.model, data)
        lay = self.layout
        table_qpos = lay.table_qpos
        q = data.qpos
        for i in range(self._n):  # n <= 16 writes of 7 numbers: reset only
            a = lay.root_qpos[i]
            q[a : a + 3] = (root_xy[i, 0], root_xy[i, 1], hs.ROOT_HEIGHT_INIT)
            q[a + 3 : a + 7] = yaw_quat_wxyz(yaw[i])
        q[lay.hinge_qpos.ravel()] = 0.0
        q[table_qpos : table_qpos + 3] = table_pos
        q[table_qpos + 3 : table_qpos + 7] = (1.0, 0.0, 0.0, 0.0)
        data.qvel[:] = 0.0
        data.ctrl[:] = 0.0  # PD targets of the default pose until the first action
        refresh_kinematics(self.model, data)
