"""`AgentBody`: what the carrying task needs of an agent's body, whatever the body is.

Two bodies implement it: the AMP humanoid (teamhoi.sim.humanoid.HumanoidBatch, the product,
spec 1) and the mover (teamhoi.sim.mover.MoverBatch, a test / warm-up disc agent).
teamhoi.sim.bodies registers them by name (`EnvConfig.body`). An implementation is bound to
one compiled scene (n agents + one table, built from its `agent_spec`) and serves the E
environments of a CarryEnv, each with its own MjData.

What the two bodies really differ in, and so what the interface holds:
- the scene: the MjSpec of one agent (attached n times, prefixed "a{i}/") and the physics
  step (`physics`: timestep x substeps = the 30 Hz control step);
- the layout: index arrays into the compiled model (`layout`; every layout also has
  `team_size`, `table_body`, `table_qpos`, `table_dof`);
- actions: (E, n, action_dim) in [-1, 1] -> MuJoCo controls (`apply_actions`);
- the state read: `kinematics(raw)` -> `AgentKinematics` (root, heading, hands, and either the
  body's own proprioception or the humanoid's 15-body `BodyState`);
- the reset write: spawn pose and table pose into one MjData (`write_reset`);
- the fall test (spec 3; a body that cannot fall answers False);
- the bodies that count as touching the table for t_coop (spec 10, `touch_body_names`);
- the export of an evaluated episode (teamhoi.evaluation.export): `scene_layout` and
  `replay_arrays`, the body's own arrays of a scene.npz from the recorded qpos;
- AMP frames or none: `has_amp` says whether the body is the AMP humanoid, whose style frames
  (spec 6) teamhoi.motion.amp computes from `AgentKinematics.body`. The frames and the
  humanoid's spec 4.1 proprioception are computed above this layer (motion, task), so the
  body hands over the skeleton state they are made from rather than computing them here.

What both share is implemented once here: the table's state and geoms, and the touch geoms.
What the layers above need without MuJoCo (dimensions, AMP or not, a skeleton or not) is the
body's `kind`, its entry of the one registry teamhoi.constants.BODIES; the class attributes
`name`, `action_dim`, `proprio_dim` and `has_amp` are read from it.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar

import mujoco
import numpy as np

from teamhoi.constants import BodyKind
from teamhoi.sim.raw_state import RawStateBuffers, table_state
from teamhoi.sim.scene import PhysicsSetting, agent_prefix
from teamhoi.sim.state import AgentKinematics, TableState


class AgentBody(abc.ABC):
    """The n agents of one body kind in E environments sharing one compiled model.

    Implementations are dataclasses with the fields `model`, `layout` and `num_envs`, built
    by `create(model, team_size, num_envs)`.
    """

    kind: ClassVar[BodyKind]  # its entry of teamhoi.constants.BODIES
    name: ClassVar[str]  # registry key (EnvConfig.body): kind.name
    physics: ClassVar[PhysicsSetting]
    action_dim: ClassVar[int]
    proprio_dim: ClassVar[int]  # P of AgentObs.proprio (E, n, P)
    touch_body_names: ClassVar[tuple[str, ...]]  # per agent, without the "a{i}/" prefix
    has_amp: ClassVar[bool]  # True: AgentKinematics.body is set and AMP frames exist
    travel_speed: ClassVar[float]  # m/s over the ground at most (observation bounds: world reach)

    model: mujoco.MjModel
    layout: Any
    num_envs: int

    # ---- scene --------------------------------------------------------------------------------

    @staticmethod
    @abc.abstractmethod
    def agent_spec() -> mujoco.MjSpec:
        """A fresh MjSpec of ONE agent, its root at the world origin (the scene attaches n)."""

    @classmethod
    @abc.abstractmethod
    def create(cls, model: mujoco.MjModel, team_size: int, num_envs: int) -> AgentBody:
        """Bind to a compiled scene of `team_size` agents of this kind (reads the layout)."""

    @property
    def team_size(self) -> int:
        return int(self.layout.team_size)

    # ---- per step -----------------------------------------------------------------------------

    @abc.abstractmethod
    def apply_actions(self, datas: list[mujoco.MjData], actions: np.ndarray, raw: RawStateBuffers) -> None:
        """Write the controls of actions (E, n, action_dim) (clipped to [-1, 1]) into every
        MjData. `raw` holds the state the actions are applied in (read after the last step
        or reset), for a body whose commands depend on it."""

    @abc.abstractmethod
    def kinematics(self, raw: RawStateBuffers) -> AgentKinematics:
        """The agents' state in the rows of `raw` (all E environments, or a reset subset)."""

    def table_state(self, raw: RawStateBuffers) -> TableState:
        return table_state(raw, self.layout.table_body)

    @abc.abstractmethod
    def fallen(self, datas: list[mujoco.MjData], kin: AgentKinematics) -> np.ndarray:
        """(E,) bool: some agent of the environment has fallen (spec 3)."""

    # ---- reset --------------------------------------------------------------------------------

    @abc.abstractmethod
    def write_reset(self, data: mujoco.MjData, root_xy: np.ndarray, yaw: np.ndarray, table_pos: np.ndarray) -> None:
        """One environment's reset state (spec 3): agent i's root at root_xy[i] (n, 2) facing
        yaw[i] (n,), at rest in its default pose; the table upright at table_pos (3,), at
        rest; the kinematics refreshed so the state can be read at once."""

    @staticmethod
    @abc.abstractmethod
    def proprio_bounds() -> np.ndarray:
        """(proprio_dim,) |x| <= b per element of its proprioception, from what its physics can
        reach (teamhoi.sim.reach; teamhoi.task.observation_bounds)."""

    # ---- export of a recorded episode -----------------------------------------------------------

    @staticmethod
    @abc.abstractmethod
    def scene_layout(model: mujoco.MjModel, team_size: int) -> Any:
        """The layout of a compiled scene of `team_size` agents (what `create` binds to)."""

    @staticmethod
    @abc.abstractmethod
    def replay_arrays(model: mujoco.MjModel, layout: Any, qpos: np.ndarray) -> dict[str, np.ndarray]:
        """The agents' arrays of a scene.npz (teamhoi.evaluation.export) from the qpos (T, nq)
        of an episode: `root_pos` (T, n, 3) and `root_quat` (T, n, 4) xyzw, and the body's own
        (the humanoid's dof and body arrays, the mover's hands); float64."""

    @staticmethod
    def scene_names() -> dict[str, np.ndarray]:
        """Constant name arrays the body adds to a scene.npz (the humanoid's dof and body names)."""
        return {}

    # ---- contacts -----------------------------------------------------------------------------

    def table_geoms(self) -> np.ndarray:
        """Geom ids of the table."""
        return np.flatnonzero(self.model.geom_bodyid == self.layout.table_body)

    def touch_geoms(self) -> np.ndarray:
        """Sorted geom ids of every agent's `touch_body_names` bodies (spec 10: what counts as
        touching the table for the cooperative-time metric)."""
        ids = []
        for i in range(self.team_size):
            for b in self.touch_body_names:
                bid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, agent_prefix(i) + b)
                ids.extend(np.flatnonzero(self.model.geom_bodyid == bid).tolist())
        return np.array(sorted(ids))


def replay_kinematics(model: mujoco.MjModel, qpos: np.ndarray, bodies: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World positions (T, *bodies.shape, 3) and wxyz rotations (.., 4) of the body ids `bodies`
    at every frame of `qpos` (T, nq): qpos is the whole state the kinematics depend on
    (`mj_kinematics`), so a recording keeps only it."""
    data = mujoco.MjData(model)
    T = qpos.shape[0]
    xpos = np.empty((T,) + bodies.shape + (3,))
    xquat = np.empty((T,) + bodies.shape + (4,))
    for t in range(T):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        xpos[t] = data.xpos[bodies]
        xquat[t] = data.xquat[bodies]
    return xpos, xquat
