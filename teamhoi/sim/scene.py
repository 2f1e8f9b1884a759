"""MuJoCo scene for one environment: a table (free body) and exactly n agents (spec 2, 3).

Built with `mujoco.MjSpec`: the floor, the table from its TableSpec, and n copies of the
agent's spec attached with the prefix "a{i}/" so every element name stays unique (e.g.
"a3/left_hand"). Agents collide with each other, the table and the floor. One compiled
MjModel is shared by the E environments of a CarryEnv, each with its own MjData.

This module imports no body: the agent's MjSpec and physics step come from its
teamhoi.sim.body.AgentBody implementation (teamhoi.sim.humanoid, where the humanoid's time
stepping is explained, and teamhoi.sim.mover), picked by name in teamhoi.sim.bodies. It also
loads the humanoid asset (`humanoid_spec`, used by teamhoi.motion.play too) and holds its
index layout (`HumanoidLayout`, see the note there).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from teamhoi.constants import MAX_TEAM_SIZE
from teamhoi.sim import humanoid_spec as hs
from teamhoi.sim.tables import TableSpec, load_table

ASSETS_DIR = Path(__file__).resolve().parents[2] / "assets"
HUMANOID_XML = ASSETS_DIR / "humanoid.xml"

CONTROL_DT = 1.0 / 30.0  # spec 1: policy at 30 Hz


@dataclass(frozen=True)
class PhysicsSetting:
    """Physics step of a scene: control_dt = timestep * substeps."""

    timestep: float
    substeps: int
    integrator: int  # mujoco.mjtIntegrator value

    @property
    def control_dt(self) -> float:
        return self.timestep * self.substeps


def agent_prefix(i: int) -> str:
    """Name prefix of agent i's elements in the scene ("a0/", "a1/", ...)."""
    return f"a{i}/"


def _check_team_size(n: int) -> None:
    if not isinstance(n, (int, np.integer)) or not 1 <= n <= MAX_TEAM_SIZE:
        raise ValueError(f"team_size must be an integer in 1..{MAX_TEAM_SIZE}, got {n!r}")


def add_floor(spec: mujoco.MjSpec) -> None:
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[50.0, 50.0, 0.1],
        friction=[hs.CONTACT_FRICTION, 0.005, 0.0001],
        rgba=[0.35, 0.4, 0.45, 1.0],
    )


RENDER_FLOOR_HALF_SIZE = 500.0  # m: a wide view of the spawn circle and goal reaches past 50 m
GRID_CELL = 1.0  # m, one square of the rendered floor's checker


def decorate_for_rendering(spec: mujoco.MjSpec) -> None:
    """Visual-only additions to a scene spec compiled for rendering (teamhoi.evaluation.video),
    never for stepping: a checker floor of GRID_CELL squares with grid lines (a texture and a
    material: MuJoCo's collision and dynamics read neither), a wider floor to draw, and a
    directional light that casts shadows, following the table (mode "track": a fixed offset
    from it in world orientation) so the team's shadows fall wherever it carries the table.
    The training scenes (`assemble_scene_spec`) stay exactly as built, so no figure changes."""
    spec.add_texture(
        name="grid",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.42, 0.45, 0.48],
        rgb2=[0.36, 0.39, 0.42],
        mark=mujoco.mjtMark.mjMARK_EDGE,
        markrgb=[0.6, 0.63, 0.66],
        width=512,
        height=512,
    )
    # texuniform: texrepeat counts repeats per metre; a checker texture holds 2 x 2 squares
    spec.add_material(
        name="grid",
        textures=["", "grid"],
        texrepeat=[0.5 / GRID_CELL, 0.5 / GRID_CELL],
        texuniform=True,
        reflectance=0.0,
    )
    floor = next(g for g in spec.geoms if g.name == "floor")
    floor.material = "grid"
    floor.rgba = [1.0, 1.0, 1.0, 1.0]  # the texture's own colours
    floor.size = [RENDER_FLOOR_HALF_SIZE, RENDER_FLOOR_HALF_SIZE, floor.size[2]]
    table = next(b for b in spec.bodies if b.name == "table")
    table.add_light(
        name="sun",
        mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACK,
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
        pos=[-1.5, -5.5, 10.0],
        dir=[0.15, 0.55, -1.0],
        castshadow=True,
        diffuse=[0.75, 0.75, 0.75],
        ambient=[0.05, 0.05, 0.05],
        specular=[0.1, 0.1, 0.1],
    )
    spec.visual.quality.shadowsize = 4096


def limit_shadow_area(model: mujoco.MjModel, half_size_m: float = 15.0) -> None:
    """A directional light's shadow map spans +- shadowclip * extent around its target; the
    wide rendered floor makes the extent large, so the map's texels would be coarse: keep it
    to +- `half_size_m` around the light (which follows the table)."""
    model.vis.map.shadowclip = half_size_m / max(float(model.stat.extent), 1e-6)


def add_table(spec: mujoco.MjSpec, table: TableSpec) -> mujoco.MjsBody:
    """The table as one free body whose frame is the top's centre (spec 2).

    Masses are given per geom (top_mass, leg_mass), not by density, so the YAML figures are
    exactly what the simulator uses. Placed at rest with its centre 0.85 m up (spec 3; the
    reset writes the pose again).
    """
    body = spec.worldbody.add_body(name="table", pos=[0.0, 0.0, table.standing_centre_height + 0.01])
    body.add_freejoint(name="table_root")
    friction = [hs.CONTACT_FRICTION, 0.005, 0.0001]
    half_t = 0.5 * table.thickness
    if table.kind == "box":
        body.add_geom(
            name="table_top",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[table.size[0] / 2, table.size[1] / 2, half_t],
            mass=table.top_mass,
            friction=friction,
            rgba=[0.55, 0.35, 0.2, 1.0],
        )
    else:
        body.add_geom(
            name="table_top",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[table.size[0] / 2, half_t, 0.0],
            mass=table.top_mass,
            friction=friction,
            rgba=[0.55, 0.35, 0.2, 1.0],
        )
    half_leg = 0.5 * table.leg_length
    for k, (x, y) in enumerate(table.leg_positions()):
        body.add_geom(
            name=f"table_leg{k}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[table.leg_size[0] / 2, table.leg_size[1] / 2, half_leg],
            pos=[x, y, -half_t - half_leg],
            mass=table.leg_mass,
            friction=friction,
            rgba=[0.45, 0.3, 0.15, 1.0],
        )
    return body


TABLE_LEG_PRIORITY = 1  # above every other geom's default 0


def set_table_leg_friction(spec: mujoco.MjSpec, friction: float) -> None:
    """Give the table legs their own sliding friction in every contact (CooHOI* stage 1,
    spec 11: "frictionless table legs").

    MuJoCo mixes two geoms' friction by taking the larger coefficient, so lowering the legs'
    own value alone would change nothing against the floor (friction 1); a higher geom
    `priority` makes the legs' friction, condim and solver parameters the ones used. With
    friction 0 the legs use condim 1 (frictionless normal contact) rather than a pyramidal
    cone with a vanishing coefficient.
    """
    if not np.isfinite(friction) or friction < 0:
        raise ValueError(f"table leg friction must be a finite number >= 0, got {friction!r}")
    legs = [g for g in spec.geoms if g.name.startswith("table_leg")]
    if not legs:
        raise KeyError("scene spec has no table_leg* geoms")
    for g in legs:
        g.friction = [float(friction), g.friction[1], g.friction[2]]
        g.priority = TABLE_LEG_PRIORITY
        g.condim = 1 if friction == 0 else 3


def humanoid_spec() -> mujoco.MjSpec:
    """A fresh MjSpec of the AMP humanoid asset."""
    return mujoco.MjSpec.from_file(str(HUMANOID_XML))


def assemble_scene_spec(
    team_size: int,
    table: str | TableSpec,
    agent_spec: Callable[[], mujoco.MjSpec],
    physics: PhysicsSetting,
    body_name: str,
) -> mujoco.MjSpec:
    """MjSpec of one environment: floor, table, `team_size` agents prefixed "a{i}/", each a
    fresh `agent_spec()`, stepped by `physics`. teamhoi.sim.bodies.build_scene_spec picks
    the agent spec and physics of a registered body by name."""
    _check_team_size(team_size)
    table_spec = load_table(table) if isinstance(table, str) else table
    spec = mujoco.MjSpec()
    spec.modelname = f"teamhoi_{body_name}_{team_size}_{table_spec.name}"
    spec.option.timestep = physics.timestep
    spec.option.integrator = physics.integrator
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
    add_floor(spec)
    add_table(spec, table_spec)
    for i in range(team_size):
        # Spread the default poses so the compiled model's qpos0 is collision-free; the
        # reset writes the real spawn poses (spec 3).
        frame = spec.worldbody.add_frame(pos=[3.0 + 1.0 * i, 0.0, 0.0])
        spec.attach(agent_spec(), prefix=agent_prefix(i), frame=frame)
    return spec


# The humanoid asset's index layout stays in this module although it serves only
# teamhoi.sim.humanoid: checkpoints name the environments' classes (teamhoi.rl.plain_state),
# and those written before the AgentBody interface name this class here.
@dataclass(frozen=True)
class HumanoidLayout:
    """Index arrays into a compiled humanoid scene, agents in index order.

    body_ids (n, 15) in humanoid_spec.BODY_NAMES order; root_qpos / root_dof (n,) the start of
    each free joint in qpos (7: xyz + wxyz) / qvel (6); hinge_qpos / hinge_dof (n, 28) in
    DOF_NAMES order; actuator_ids (n, 28) in the same order; table_body, table_qpos,
    table_dof likewise for the table.
    """

    team_size: int
    body_ids: np.ndarray
    root_qpos: np.ndarray
    root_dof: np.ndarray
    hinge_qpos: np.ndarray
    hinge_dof: np.ndarray
    actuator_ids: np.ndarray
    table_body: int
    table_qpos: int
    table_dof: int
    table_geoms: np.ndarray  # geom ids of the table


def _id(model: mujoco.MjModel, obj: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(model, obj, name)
    if i < 0:
        raise KeyError(f"scene has no {obj.name} named {name!r}")
    return i


def table_indices(model: mujoco.MjModel) -> tuple[int, int, int, np.ndarray]:
    """The table's body id, qpos and qvel addresses of its free joint, and its geom ids."""
    tb = _id(model, mujoco.mjtObj.mjOBJ_BODY, "table")
    tj = _id(model, mujoco.mjtObj.mjOBJ_JOINT, "table_root")
    geoms = np.flatnonzero(model.geom_bodyid == tb)
    return tb, int(model.jnt_qposadr[tj]), int(model.jnt_dofadr[tj]), geoms


def humanoid_layout(model: mujoco.MjModel, team_size: int) -> HumanoidLayout:
    J = mujoco.mjtObj.mjOBJ_JOINT
    body_ids = np.array(
        [[_id(model, mujoco.mjtObj.mjOBJ_BODY, agent_prefix(i) + b) for b in hs.BODY_NAMES] for i in range(team_size)]
    )
    root_j = [_id(model, J, agent_prefix(i) + "root") for i in range(team_size)]
    hinge_j = np.array([[_id(model, J, agent_prefix(i) + d) for d in hs.DOF_NAMES] for i in range(team_size)])
    act = np.array(
        [
            [_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, agent_prefix(i) + d) for d in hs.DOF_NAMES]
            for i in range(team_size)
        ]
    )
    tb, tq, td, tg = table_indices(model)
    return HumanoidLayout(
        team_size=team_size,
        body_ids=body_ids,
        root_qpos=model.jnt_qposadr[root_j].copy(),
        root_dof=model.jnt_dofadr[root_j].copy(),
        hinge_qpos=model.jnt_qposadr[hinge_j].copy(),
        hinge_dof=model.jnt_dofadr[hinge_j].copy(),
        actuator_ids=act,
        table_body=tb,
        table_qpos=tq,
        table_dof=td,
        table_geoms=tg,
    )
