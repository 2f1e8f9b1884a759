"""The registry of agent bodies (name -> teamhoi.sim.body.AgentBody implementation) and the
scene of one environment built for a body named there.

`EnvConfig.body` names an entry; tests/unit/test_sim_bodies.py sweeps every entry through
the whole interface, so a new body is added here and nowhere else.
"""

from __future__ import annotations

import mujoco

from teamhoi import constants
from teamhoi.sim.body import AgentBody
from teamhoi.sim.humanoid import HumanoidBatch
from teamhoi.sim.mover import MoverBatch
from teamhoi.sim.scene import assemble_scene_spec
from teamhoi.sim.tables import TableSpec

BODIES: dict[str, type[AgentBody]] = {cls.name: cls for cls in (HumanoidBatch, MoverBatch)}
BODY_KINDS: tuple[str, ...] = tuple(BODIES)
if BODY_KINDS != constants.BODY_KINDS:  # the config validates body names without importing MuJoCo
    raise ImportError(f"teamhoi.sim.bodies registers {BODY_KINDS}; teamhoi.constants.BODY_KINDS says "
                      f"{constants.BODY_KINDS}: add the new body to both")


def body_class(kind: str) -> type[AgentBody]:
    """The registered body named `kind`; ValueError naming the allowed names otherwise."""
    if kind not in BODIES:
        raise ValueError(f"body must be one of {BODY_KINDS}, got {kind!r}")
    return BODIES[kind]


def build_scene_spec(team_size: int, table: str | TableSpec, body_kind: str = "humanoid") -> mujoco.MjSpec:
    """MjSpec of one environment: floor, table, `team_size` agents of body `body_kind`
    prefixed "a{i}/" (teamhoi.sim.scene.assemble_scene_spec)."""
    cls = body_class(body_kind)
    return assemble_scene_spec(team_size, table, cls.agent_spec, cls.physics, cls.name)


def build_scene(team_size: int, table: str | TableSpec, body_kind: str = "humanoid") -> mujoco.MjModel:
    """Compiled MjModel of one environment (see build_scene_spec)."""
    return build_scene_spec(team_size, table, body_kind).compile()
