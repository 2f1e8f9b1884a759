"""The "mover": a TEST / WARM-UP body, not the product (the product is the AMP humanoid).

A holonomic disc agent of human footprint used by the learning-core tests, the formation
benchmark and warm-up runs, where the humanoid's 28-DoF control would take far too long to
learn on two CPU cores. It shares the carrying task's observations (minus the humanoid's
proprioception), termination on the table and rewards; it has no AMP (amp_window is None).

Body (per agent, prefixed "a{i}/" in the scene):
- "root": a cylinder of radius 0.2 m spanning z 0.09 .. 1.69 m (a standing person's
  footprint and height), 50 kg, whose frame sits at the humanoid's root height 0.89 m; it
  moves on slide x, slide y and hinge z joints ("root_x", "root_y", "root_yaw"), so it
  collides with teammates and the table but never touches the floor (no ground friction).
- "hands": a body on a vertical slide ("hand_z") carrying two hand spheres (r 0.04 m, the
  humanoid's hand size) 0.30 m in front of the root and 0.25 m to either side (0.5 m apart,
  the r_hand separation band), at 0.65 m when hand_z = 0: below the table top (0.82-0.86 m),
  so a mover standing at the walking gap can step along the rim without touching the table.
  Hands collide with the table, so pushing them up under its rim lifts it.

Action a in [-1, 1]^4 (heading frame of the agent):
  a0 forward velocity * 2.5 m/s, a1 leftward velocity * 2.5 m/s, a2 yaw rate * 3 rad/s,
  a3 hand-height target: 0.65 + 0.40 * a3 m (0.25 .. 1.05 m), approached at <= ~0.8 m/s.
Velocities are tracked by MuJoCo `velocity` actuators (kv, force-limited) on the world slide
joints: the heading-frame command is rotated into the world once per control step.

Proprioception (MOVER_PROPRIO_DIM = 10 values, heading frame): root linear velocity xy (2),
yaw rate (1), both hand positions relative to the root (6, left first), hand slide rate (1).

Physics: timestep 1/60 s, 2 substeps per 30 Hz control step, implicitfast (the velocity
actuators' kv is integrated implicitly). tests/unit/test_sim_mover.py checks that it is stable
and bounded under random actions with 8 movers around a table and that four movers lift a
square table to 0.94 m. Not 1/30 s x 1: with contacts that soft (MuJoCo clamps their time
constant to 2 x timestep) the movers cannot lift the table (docs/results/README.md,
"mover-formation design choices"). Speed: `teamhoi bench env --body mover`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import mujoco
import numpy as np

from teamhoi import rotations as rot
from teamhoi.constants import BODIES, MOVER_ACTION_DIM, MOVER_PROPRIO_DIM, BodyKind
from teamhoi.sim.body import AgentBody, replay_kinematics
from teamhoi.sim.raw_state import RawStateBuffers, refresh_kinematics
from teamhoi.sim.reach import BODY_MARGIN, VELOCITY_MARGIN
from teamhoi.sim.scene import PhysicsSetting, agent_prefix, table_indices
from teamhoi.sim.state import AgentKinematics

MOVER_PHYSICS = PhysicsSetting(1.0 / 60.0, 2, int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST))

MOVER_RADIUS = 0.2
MOVER_ROOT_HEIGHT = 0.89  # the humanoid's root height (spec 1)
MOVER_HALF_HEIGHT = 0.8
MOVER_MASS = 50.0
HAND_RADIUS = 0.04
HAND_FORWARD = 0.30
HAND_HALF_SEPARATION = 0.25
# Neutral hand height (a3 = 0): below the table top (0.82-0.86 m), so a mover standing at the
# walking gap (0.3 m, spec 5) can step sideways round the table without its hands, 0.3 m in
# front, dragging the top along (the formation is measured in the table's frame, so a dragged
# table cancels a team's turn; tests/unit/test_sim_mover.py, docs/results/README.md). 0.65 +
# 0.40 still lifts the rim above the 0.94 m carrying height.
HAND_HEIGHT_DEFAULT = 0.65
HAND_HEIGHT_RANGE = 0.40  # target = default +- range

MAX_SPEED = 2.5  # m/s
MAX_YAW_RATE = 3.0  # rad/s
BASE_KV = 800.0  # N s/m: time constant m / kv ~ 0.06 s
# Horizontal drive force per world axis (N): brakes from 2.5 m/s in 0.09 s. Stronger than a
# person's friction-limited push (mu m g ~ 490 N) because with that the movers overshoot into
# the table and each other (docs/results/README.md, "mover-formation design choices"). The
# strong drive lets a team shove and turn a table; r_cov is measured in the table's own
# frame, so that changes no reward by itself.
BASE_FORCE = 1500.0
YAW_KV = 200.0
YAW_TORQUE = 300.0
HAND_KP = 4000.0
HAND_KV = 400.0  # time constant kv / kp = 0.1 s
# The slide target is at most this far from the current hand height (rate limit ~0.8 m/s):
# an unlimited jump let the hands tunnel through the 4 cm table top in one 1/60 s substep.
HAND_TARGET_MAX_LEAD = 0.08
HAND_FORCE = 500.0  # N: eight hands lift a 5x heavy round table (~380 kg) only together
HAND_MASS = 2.0
# The grip point that puts a hand pressing on the top's underside level with the perimeter
# points (spec 2: 0.01 m below the bottom face; the sphere's centre is then 0.03 m below
# them): EnvSettings.mover_grip_height. With the centre as the hand's position, spec 5's
# contact (e_k < 0.04 m) leaves a pressing hand +-0.026 m of xy, so the root must stand within
# about +-2.6 cm of its spot while r_pos pays fully over 0.1-0.5 m; level, +-0.04 m.
GRIP_HEIGHT_LEVEL = 0.03

# The widths are declared with the body's kind (teamhoi.constants.BODIES["mover"]).
MOVER_JOINTS = ("root_x", "root_y", "root_yaw", "hand_z")


def mover_spec() -> mujoco.MjSpec:
    """MjSpec of one mover, its root frame at (0, 0, 0.89)."""
    spec = mujoco.MjSpec()
    spec.modelname = "mover"
    root = spec.worldbody.add_body(name="root", pos=[0.0, 0.0, MOVER_ROOT_HEIGHT])
    root.add_joint(name="root_x", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0], damping=0.0)
    root.add_joint(name="root_y", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 1, 0], damping=0.0)
    root.add_joint(name="root_yaw", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1], damping=0.0)
    root.add_geom(
        name="body",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[MOVER_RADIUS, MOVER_HALF_HEIGHT, 0.0],
        pos=[0.0, 0.0, MOVER_HALF_HEIGHT + 0.09 - MOVER_ROOT_HEIGHT],
        mass=MOVER_MASS,
        friction=[1.0, 0.005, 0.0001],
        rgba=[0.3, 0.5, 0.8, 1.0],
    )
    # a nose, so the heading is visible in renders; it does not collide
    root.add_geom(
        name="nose",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[0.05, 0, 0],
        pos=[MOVER_RADIUS, 0, 0.7],
        contype=0,
        conaffinity=0,
        mass=0.01,
        rgba=[0.9, 0.9, 0.2, 1.0],
    )
    hands = root.add_body(name="hands", pos=[0.0, 0.0, HAND_HEIGHT_DEFAULT - MOVER_ROOT_HEIGHT])
    hands.add_joint(
        name="hand_z",
        type=mujoco.mjtJoint.mjJNT_SLIDE,
        axis=[0, 0, 1],
        range=[-HAND_HEIGHT_RANGE - 0.02, HAND_HEIGHT_RANGE + 0.02],
        limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        damping=1.0,
    )
    for name, side in (("left_hand", 1.0), ("right_hand", -1.0)):
        h = hands.add_body(name=name, pos=[HAND_FORWARD, side * HAND_HALF_SEPARATION, 0.0])
        h.add_geom(
            name=name,
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[HAND_RADIUS, 0, 0],
            mass=HAND_MASS / 2,
            friction=[1.0, 0.005, 0.0001],
            rgba=[0.9, 0.5, 0.3, 1.0],
        )
    for jn, kv, f in (
        ("root_x", BASE_KV, BASE_FORCE),
        ("root_y", BASE_KV, BASE_FORCE),
        ("root_yaw", YAW_KV, YAW_TORQUE),
    ):
        a = spec.add_actuator(name=jn, target=jn, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_velocity(kv=kv)
        a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.forcerange = [-f, f]
    a = spec.add_actuator(name="hand_z", target="hand_z", trntype=mujoco.mjtTrn.mjTRN_JOINT)
    a.set_to_position(kp=HAND_KP, kv=HAND_KV)
    a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    a.forcerange = [-HAND_FORCE, HAND_FORCE]
    return spec


def hand_lift_force(gain: float = 1.0) -> float:
    """N: the most one mover's hand slide pushes up at rest, with its servo's kp and kv scaled by
    `gain` (EnvSettings.mover_hand_gain): kp x HAND_TARGET_MAX_LEAD (the target leads the hand by
    at most that) up to the actuator's HAND_FORCE, less the hands' own weight."""
    return min(HAND_FORCE, gain * HAND_KP * HAND_TARGET_MAX_LEAD) - HAND_MASS * 9.81


def set_hand_gain(spec: mujoco.MjSpec, gain: float) -> None:
    """Scale the hand slide servos' kp and kv of every mover in a scene spec by `gain`
    (EnvSettings.mover_hand_gain): the stall force kp x lead grows with it while the no-load
    speed kp x lead / kv and the time constant kv / kp stay. ValueError when the scene has no
    mover (another body) or the gain is not a positive finite number."""
    if not np.isfinite(gain) or gain <= 0:
        raise ValueError(f"mover_hand_gain must be a finite number > 0, got {gain!r}")
    hands = [a for a in spec.actuators if a.name.endswith("/hand_z")]
    if not hands:
        raise ValueError(
            "mover_hand_gain: the scene has no mover hand slides (a{i}/hand_z); it applies to body 'mover' only"
        )
    for a in hands:
        a.gainprm[0] *= gain
        a.biasprm[1] *= gain
        a.biasprm[2] *= gain


def set_grip_height(spec: mujoco.MjSpec, height: float) -> None:
    """Make every mover hand's reported position (its body frame: `kinematics().hand_pos`, so
    observations, rewards, metrics, recordings) a grip point `height` m above its sphere's centre
    (EnvSettings.mover_grip_height, GRIP_HEIGHT_LEVEL): each hand body moves up by `height` and
    its sphere down by as much, so the sphere, its mass and every contact stay where they were.
    ValueError when the scene has no mover or the height is outside [0, HAND_RADIUS]."""
    if not np.isfinite(height) or not 0.0 <= height <= HAND_RADIUS:
        raise ValueError(f"mover_grip_height must be within [0, {HAND_RADIUS}] m, got {height!r}")
    for b in _mover_hand_bodies(spec, "mover_grip_height"):
        b.pos = [b.pos[0], b.pos[1], b.pos[2] + height]
        for g in b.geoms:
            g.pos = [g.pos[0], g.pos[1], g.pos[2] - height]


def set_hand_forward(spec: mujoco.MjSpec, forward: float) -> None:
    """Put every mover's hands `forward` m in front of its root axis instead of HAND_FORWARD
    (EnvSettings.mover_hand_forward). A mover walked into a table rests with its disc against
    the edge, d_np = MOVER_RADIUS + PERIMETER_INSET = 0.22 m; with hands 0.30 m forward they
    are then 0.08 m inside the perimeter points, out of spec 5's contact (e < 0.04) and of
    r_contact's slope, so that resting place is an attractor without contact. At 0.22 it
    puts them on a box table's points, but a round rim curves ~0.03 m away over the hands'
    0.5 m and they miss it; at 0.25 they are 0.03 m inside a box's points and on a round
    one's. Below 0.24 the hand spheres overlap the disc, which they never touch (a body's
    geoms do not collide with its parent's: the hands are welded to the slide body under the
    root). ValueError
    when the scene has no mover or `forward` is outside [MOVER_RADIUS, HAND_FORWARD]."""
    if not np.isfinite(forward) or not MOVER_RADIUS <= forward <= HAND_FORWARD:
        raise ValueError(f"mover_hand_forward must be within [{MOVER_RADIUS}, {HAND_FORWARD}] m, got {forward!r}")
    for b in _mover_hand_bodies(spec, "mover_hand_forward"):
        b.pos = [forward, b.pos[1], b.pos[2]]


def _mover_hand_bodies(spec: mujoco.MjSpec, option: str) -> list:
    """The hand bodies (a{i}/left_hand, a{i}/right_hand) of every mover in a scene spec; a
    mover is known by its hand slide (a humanoid's hands bear the same names). ValueError
    naming `option` when there is none."""
    movers = {a.name[: -len("hand_z")] for a in spec.actuators if a.name.endswith("/hand_z")}
    hands = [b for b in spec.bodies if b.name in {m + h for m in movers for h in ("left_hand", "right_hand")}]
    if not hands:
        raise ValueError(f"{option}: the scene has no mover hands (a{{i}}/left_hand); it applies to body 'mover' only")
    return hands


@dataclass(frozen=True)
class MoverLayout:
    team_size: int
    qpos: np.ndarray  # (n, 4) qpos address of root_x, root_y, root_yaw, hand_z
    dof: np.ndarray  # (n, 4)
    actuator_ids: np.ndarray  # (n, 4)
    root_body: np.ndarray  # (n,)
    hand_bodies: np.ndarray  # (n, 2) left, right
    table_body: int
    table_qpos: int
    table_dof: int


def mover_layout(model: mujoco.MjModel, team_size: int) -> MoverLayout:
    def jid(i, j):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, agent_prefix(i) + j)

    def bid(i, b):
        return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, agent_prefix(i) + b)

    joints = np.array([[jid(i, j) for j in MOVER_JOINTS] for i in range(team_size)])
    if (joints < 0).any():
        raise KeyError("scene is not a mover scene (missing a{i}/root_x ... joints)")
    acts = np.array(
        [
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, agent_prefix(i) + j) for j in MOVER_JOINTS]
            for i in range(team_size)
        ]
    )
    tb, tq, td, _ = table_indices(model)
    return MoverLayout(
        team_size=team_size,
        qpos=model.jnt_qposadr[joints].copy(),
        dof=model.jnt_dofadr[joints].copy(),
        actuator_ids=acts,
        root_body=np.array([bid(i, "root") for i in range(team_size)]),
        hand_bodies=np.array([[bid(i, "left_hand"), bid(i, "right_hand")] for i in range(team_size)]),
        table_body=tb,
        table_qpos=tq,
        table_dof=td,
    )


@dataclass
class MoverBatch(AgentBody):
    """The n movers of E environments sharing one model (AgentBody "mover")."""

    kind: ClassVar[BodyKind] = BODIES["mover"]
    name: ClassVar[str] = kind.name
    physics: ClassVar[PhysicsSetting] = MOVER_PHYSICS
    action_dim: ClassVar[int] = kind.action_dim  # MOVER_ACTION_DIM
    proprio_dim: ClassVar[int] = kind.proprio_dim  # MOVER_PROPRIO_DIM
    touch_body_names: ClassVar[tuple[str, ...]] = ("left_hand", "right_hand")  # the hand spheres
    has_amp: ClassVar[bool] = kind.has_amp  # False: no style prior, amp_window is None
    travel_speed: ClassVar[float] = MAX_SPEED

    model: mujoco.MjModel
    layout: MoverLayout
    num_envs: int

    @staticmethod
    def proprio_bounds() -> np.ndarray:
        # root velocity xy (2), yaw rate (1), both hands relative to the root (6), hand slide rate (1)
        hand_reach = BODY_MARGIN * (
            math.hypot(HAND_FORWARD, HAND_HALF_SEPARATION) + HAND_HEIGHT_DEFAULT + HAND_HEIGHT_RANGE
        )
        return np.concatenate(
            [
                np.full(2, VELOCITY_MARGIN * MAX_SPEED),
                [VELOCITY_MARGIN * MAX_YAW_RATE],
                np.full(6, hand_reach),
                [VELOCITY_MARGIN * HAND_TARGET_MAX_LEAD / (1 / 60.0)],
            ]
        )

    @staticmethod
    def agent_spec() -> mujoco.MjSpec:
        return mover_spec()

    @classmethod
    def create(cls, model: mujoco.MjModel, team_size: int, num_envs: int) -> MoverBatch:
        return cls(model=model, layout=mover_layout(model, team_size), num_envs=num_envs)

    @staticmethod
    def scene_layout(model: mujoco.MjModel, team_size: int) -> MoverLayout:
        return mover_layout(model, team_size)

    @staticmethod
    def replay_arrays(model: mujoco.MjModel, layout: MoverLayout, qpos: np.ndarray) -> dict[str, np.ndarray]:
        """Root position and heading, and both hands' world positions (no skeleton)."""
        T, n = qpos.shape[0], layout.team_size
        xpos, _ = replay_kinematics(
            model, qpos, np.concatenate([layout.root_body[:, None], layout.hand_bodies], axis=1)
        )
        yaw = qpos[:, layout.qpos[:, 2]]  # (T, n)
        quat = np.zeros((T, n, 4))
        quat[..., 2], quat[..., 3] = np.sin(0.5 * yaw), np.cos(0.5 * yaw)
        return {"root_pos": xpos[:, :, 0], "root_quat": quat, "hand_pos": xpos[:, :, 1:]}

    def controls(self, actions: np.ndarray, yaw: np.ndarray, hand_q: np.ndarray) -> np.ndarray:
        """(E, n, 4) actuator controls: world vx, vy, yaw rate, hand slide target (rate
        limited: at most HAND_TARGET_MAX_LEAD from the current slide position hand_q)."""
        a = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
        v_local = a[..., :2] * MAX_SPEED
        c, s = np.cos(yaw), np.sin(yaw)
        ctrl = np.empty(a.shape)
        ctrl[..., 0] = c * v_local[..., 0] - s * v_local[..., 1]
        ctrl[..., 1] = s * v_local[..., 0] + c * v_local[..., 1]
        ctrl[..., 2] = a[..., 2] * MAX_YAW_RATE
        lead = np.clip(a[..., 3] * HAND_HEIGHT_RANGE - hand_q, -HAND_TARGET_MAX_LEAD, HAND_TARGET_MAX_LEAD)
        ctrl[..., 3] = hand_q + lead
        return ctrl

    def apply_actions(self, datas: list[mujoco.MjData], actions: np.ndarray, raw: RawStateBuffers) -> None:
        yaw = raw.qpos[:, self.layout.qpos[:, 2]]
        ctrl = self.controls(actions, yaw, raw.qpos[:, self.layout.qpos[:, 3]])
        ids = self.layout.actuator_ids.ravel()
        for e, d in enumerate(datas):
            d.ctrl[ids] = ctrl[e].ravel()

    def kinematics(self, raw: RawStateBuffers) -> AgentKinematics:
        lay = self.layout
        root_pos = raw.xpos[:, lay.root_body]
        yaw = raw.qpos[:, lay.qpos[:, 2]]
        hand = raw.xpos[:, lay.hand_bodies]  # (E, n, 2, 3)
        qv = raw.qvel[:, lay.dof]  # (E, n, 4)
        rel = hand - root_pos[:, :, None]
        rel_local = np.concatenate(
            [rot.rotate_2d(rel[..., :2], -yaw[..., None]), rel[..., 2:]], axis=-1
        )  # (E, n, 2, 3)
        proprio = np.concatenate(
            [
                rot.rotate_2d(qv[..., :2], -yaw),  # world xy -> heading frame
                qv[..., 2:3],
                rel_local.reshape(*rel_local.shape[:2], 6),
                qv[..., 3:4],
            ],
            axis=-1,
        )
        quat = np.zeros(yaw.shape + (4,))
        quat[..., 2] = np.sin(0.5 * yaw)
        quat[..., 3] = np.cos(0.5 * yaw)
        return AgentKinematics(
            root_pos=root_pos.astype(np.float32),
            root_quat=quat.astype(np.float32),
            hand_pos=hand.astype(np.float32),
            proprio=proprio.astype(np.float32),
            body=None,
        )

    def fallen(self, datas: list[mujoco.MjData], kin: AgentKinematics) -> np.ndarray:
        """A mover cannot fall (its root slides at a fixed height): never."""
        return np.zeros(self.num_envs, dtype=bool)

    def write_reset(self, data: mujoco.MjData, root_xy: np.ndarray, yaw: np.ndarray, table_pos: np.ndarray) -> None:
        """Movers at (x, y) with yaw, hands at the default height, at rest; table upright."""
        mujoco.mj_resetData(self.model, data)
        lay = self.layout
        # the slides are relative to each mover's compiled default position (qpos0 = 0)
        base = self.model.body_pos[lay.root_body]  # (n, 3) attach-frame offsets in world
        data.qpos[lay.qpos[:, 0]] = root_xy[:, 0] - base[:, 0]
        data.qpos[lay.qpos[:, 1]] = root_xy[:, 1] - base[:, 1]
        data.qpos[lay.qpos[:, 2]] = yaw
        data.qpos[lay.qpos[:, 3]] = 0.0
        tq = lay.table_qpos
        data.qpos[tq : tq + 3] = table_pos
        data.qpos[tq + 3 : tq + 7] = (1.0, 0.0, 0.0, 0.0)
        data.qvel[:] = 0.0
        data.ctrl[:] = 0.0
        refresh_kinematics(self.model, data)


__all__ = [
    "MOVER_ACTION_DIM",
    "MOVER_PHYSICS",
    "MOVER_PROPRIO_DIM",
    "MoverBatch",
    "hand_lift_force",
    "mover_spec",
    "set_grip_height",
    "set_hand_forward",
    "set_hand_gain",
]
