"""The humanoid body in a batch of E MuJoCo environments: PD targets, state, reset poses.

All E environments share one MjModel (one team size and table) and each has its own MjData.
Reading is vectorised: each field of every MjData is copied once into an (E, ...) buffer
(one C-level copy per field and environment), then every body of every agent is gathered
with numpy fancy indexing; there is no per-agent Python loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from teamhoi import rotations as rot
from teamhoi.sim import humanoid_spec as hs
from teamhoi.sim.scene import HumanoidLayout, humanoid_layout
from teamhoi.sim.state import BodyState, TableState

WXYZ_TO_XYZW = np.array([1, 2, 3, 0])


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """MuJoCo stores quaternions (w, x, y, z); the project uses (x, y, z, w)."""
    return q[..., WXYZ_TO_XYZW]


def yaw_quat_wxyz(yaw: np.ndarray) -> np.ndarray:
    """(..., 4) MuJoCo quaternion of a rotation by `yaw` about z."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    q = np.zeros(half.shape + (4,))
    q[..., 0] = np.cos(half)
    q[..., 3] = np.sin(half)
    return q


def refresh_kinematics(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Positions, com frames and velocities (xpos, xquat, subtree_com, cvel) for the current
    qpos / qvel: what the task reads, at ~1/20 of mj_forward's cost (no collision, no
    constraint solve). Needed after mj_step, whose xpos / cvel still describe the start of
    its last substep, and after writing a reset state."""
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    mujoco.mj_comVel(model, data)


class RawStateBuffers:
    """(E, ...) float64 copies of the MjData fields the task reads, refreshed by `read`."""

    FIELDS = ("xpos", "xquat", "cvel", "subtree_com", "qpos", "qvel")

    def __init__(self, model: mujoco.MjModel, num_envs: int):
        E = num_envs
        self.xpos = np.zeros((E, model.nbody, 3))
        self.xquat = np.zeros((E, model.nbody, 4))
        self.cvel = np.zeros((E, model.nbody, 6))
        self.subtree_com = np.zeros((E, model.nbody, 3))
        self.qpos = np.zeros((E, model.nq))
        self.qvel = np.zeros((E, model.nv))
        self.root_of_body = model.body_rootid.copy()
        self._views: dict[str, list[np.ndarray]] | None = None
        self._views_of: list[mujoco.MjData] | None = None

    def __getstate__(self) -> dict:
        # the cached views point into this process's MjData memory: never pickle them
        state = self.__dict__.copy()
        state["_views"], state["_views_of"] = None, None
        return state

    def _field_views(self, datas: list[mujoco.MjData]) -> dict[str, list[np.ndarray]]:
        """Per field, the numpy views of every MjData's array (MuJoCo returns views of the
        MjData's own memory, valid for its lifetime: mj_resetData writes in place). Cached for
        the `datas` list they were made for: reading a cached view skips the binding's
        attribute lookup, which costs as much as the copy itself for these small arrays."""
        if self._views is None or self._views_of is not datas or len(self._views["qpos"]) != len(datas):
            self._views = {f: [getattr(d, f) for d in datas] for f in self.FIELDS}
            self._views_of = datas
        return self._views

    def read(self, datas: list[mujoco.MjData], envs=None) -> None:
        """Refresh all rows, or only the rows `envs` (e.g. environments just reset)."""
        views = self._field_views(datas)
        rows = range(len(datas)) if envs is None else envs
        for f in self.FIELDS:
            buf, src = getattr(self, f), views[f]
            for e in rows:
                buf[e] = src[e]

    def read_row(self, datas: list[mujoco.MjData], e: int) -> None:
        """Refresh row e only (the environment loop copies each state right after stepping
        it, while its MjData is still in cache)."""
        views = self._field_views(datas)
        for f in self.FIELDS:
            getattr(self, f)[e] = views[f][e]

    def subset(self, envs: np.ndarray) -> "RawStateBuffers":
        """A copy holding only the rows `envs` (same model)."""
        out = object.__new__(RawStateBuffers)
        for name in self.FIELDS:
            setattr(out, name, getattr(self, name)[envs])
        out.root_of_body = self.root_of_body
        out._views, out._views_of = None, None
        return out

    def body_velocities(self, body_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World linear velocity of each body's frame origin and its angular velocity.

        MuJoCo's cvel is the spatial velocity (angular, linear) at the subtree centre of mass
        of the body's kinematic-tree root, in world orientation; the velocity of the body
        origin p is v_c + w x (p - c).
        """
        cv = self.cvel[:, body_ids]
        ang = cv[..., :3]
        c = self.subtree_com[:, self.root_of_body[body_ids]]
        r = self.xpos[:, body_ids] - c
        lin = cv[..., 3:] + rot.cross(ang, r)
        return lin, ang


def table_state(raw: RawStateBuffers, table_body: int) -> TableState:
    lin, ang = raw.body_velocities(np.array([table_body]))
    return TableState(
        pos=raw.xpos[:, table_body].astype(np.float32),
        quat=wxyz_to_xyzw(raw.xquat[:, table_body]).astype(np.float32),
        lin_vel=lin[:, 0].astype(np.float32),
        ang_vel=ang[:, 0].astype(np.float32),
    )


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
class HumanoidBatch:
    """The n humanoids of E environments sharing one model."""

    model: mujoco.MjModel
    layout: HumanoidLayout
    num_envs: int

    @classmethod
    def create(cls, model: mujoco.MjModel, team_size: int, num_envs: int) -> "HumanoidBatch":
        return cls(model=model, layout=humanoid_layout(model, team_size), num_envs=num_envs)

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

    @property
    def action_dim(self) -> int:
        return hs.NUM_DOF

    def pd_targets(self, actions: np.ndarray) -> np.ndarray:
        """target = offset + scale * a (spec 1), a clipped to [-1, 1]; (E, n, 28)."""
        a = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
        return self.offset + self.scale * a

    def apply_actions(self, datas: list[mujoco.MjData], actions: np.ndarray) -> None:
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

    def hand_pos(self, body: BodyState) -> np.ndarray:
        """(E, n, 2, 3) hand positions, hand 0 = LEFT (docs/INTERFACES.md)."""
        return body.body_pos[:, :, list(hs.HAND_BODY_IDS)]

    def fallen(self, datas: list[mujoco.MjData], body: BodyState) -> np.ndarray:
        """(E,) spec 3 fall test of any agent: a non-foot/non-hand body with contact force
        > 0.1 N AND a non-foot/non-hand body below its height (0.2 m; head 0.3 m), per agent.
        """
        low = (body.body_pos[..., 2] < self._fall_height) & ~self._exempt  # (E, n, 15)
        low_agent = low.any(axis=-1)  # (E, n)
        out = np.zeros(self.num_envs, dtype=bool)
        for e in np.flatnonzero(low_agent.any(axis=1)):
            force = body_contact_forces(self.model, datas[e], self._non_exempt_ids)  # (n, 11)
            touching = (force > 0.1).any(axis=-1)
            out[e] = bool((touching & low_agent[e]).any())
        return out

    def write_reset(
        self,
        data: mujoco.MjData,
        root_xy: np.ndarray,
        yaw: np.ndarray,
        table_pos: np.ndarray,
        table_qpos: int,
        table_dof: int,
    ) -> None:
        """Spec 1/3 initial state: default pose (zero hinges), root at (x, y, 0.89), yaw,
        zero velocities; the table upright at `table_pos`, at rest."""
        mujoco.mj_resetData(self.model, data)
        lay = self.layout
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
