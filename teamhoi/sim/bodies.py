"""The simulation of every agent body of the registry teamhoi.constants.BODIES (name ->
`BodyKind`), and the scene of one environment built for a body named there.

The registry is the constants' (the config, the services and the evaluation read a body's
traits there without importing MuJoCo); this module maps each entry to its
teamhoi.sim.body.AgentBody implementation and checks, at import, that every entry has exactly
one and no implementation is unregistered. tests/unit/test_sim_bodies.py sweeps every entry
through the whole interface, so a new body is its `BodyKind` there plus its class here.
"""

from __future__ import annotations

import mujoco

from teamhoi.constants import BODIES, BODY_KINDS, body_kind
from teamhoi.sim.body import AgentBody
from teamhoi.sim.humanoid import HumanoidBatch
from teamhoi.sim.mover import MoverBatch
from teamhoi.sim.scene import assemble_scene_spec
from teamhoi.sim.tables import TableSpec

_IMPLEMENTATIONS: dict[str, type[AgentBody]] = {cls.kind.name: cls for cls in (HumanoidBatch, MoverBatch)}
if tuple(_IMPLEMENTATIONS) != BODY_KINDS or any(c.kind is not BODIES[k] for k, c in _IMPLEMENTATIONS.items()):
    raise ImportError(
        f"teamhoi.sim.bodies implements {tuple(_IMPLEMENTATIONS)}; teamhoi.constants.BODIES "
        f"registers {BODY_KINDS}: give every registered body exactly one AgentBody class"
    )


def body_class(kind: str) -> type[AgentBody]:
    """The simulation of the registered body `kind`; ValueError naming the allowed names otherwise."""
    return _IMPLEMENTATIONS[body_kind(kind).name]


def build_scene_spec(team_size: int, table: str | TableSpec, body_kind: str = "humanoid") -> mujoco.MjSpec:
    """MjSpec of one environment: floor, table, `team_size` agents of body `body_kind`
    prefixed "a{i}/" (teamhoi.sim.scene.assemble_scene_spec)."""
    cls = body_class(body_kind)
    return assemble_scene_spec(team_size, table, cls.agent_spec, cls.physics, cls.name)


def build_scene(team_size: int, table: str | TableSpec, body_kind: str = "humanoid") -> mujoco.MjModel:
    """Compiled MjModel of one environment (see build_scene_spec)."""
    return build_scene_spec(team_size, table, body_kind).compile()
