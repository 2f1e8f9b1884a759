"""Raw MuJoCo state of E environments, read once per step for every body kind.

Each field of every MjData is copied once into an (E, ...) buffer (one C-level copy per field
and environment); the bodies (teamhoi.sim.humanoid, teamhoi.sim.mover) then gather their
agents' rows from these buffers with numpy fancy indexing. The table is read the same way for
both bodies (`table_state`).
"""

from __future__ import annotations

import mujoco
import numpy as np

from teamhoi import rotations as rot
from teamhoi.sim.state import TableState

WXYZ_TO_XYZW = np.array([1, 2, 3, 0])


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """MuJoCo stores quaternions (w, x, y, z); the project uses (x, y, z, w)."""
    return q[..., WXYZ_TO_XYZW]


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

    def subset(self, envs: np.ndarray) -> RawStateBuffers:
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
