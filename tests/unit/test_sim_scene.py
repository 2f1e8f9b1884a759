"""Scene construction (spec 2/3): n = 1..16 agents and every table of assets/tables."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from teamhoi.sim import humanoid_spec as hs
from teamhoi.sim.bodies import build_scene
from teamhoi.sim.scene import humanoid_layout
from teamhoi.sim.tables import DEFAULT_TABLES, list_tables, load_table


def test_every_table_file_loads_and_matches_spec2_masses():
    names = list_tables()
    for base in DEFAULT_TABLES:
        for variant in (base, f"small_{base}", f"large_{base}", f"heavy_{base}"):
            assert variant in names
    assert load_table("square").top_mass == pytest.approx(61.4, abs=0.1)
    assert load_table("rectangle").top_mass == pytest.approx(57.6, abs=0.1)
    assert load_table("round").top_mass == pytest.approx(75.4, abs=0.1)
    assert load_table("heavy_rectangle").top_mass == pytest.approx(288.0, abs=0.1)
    assert load_table("large_square").top_mass == pytest.approx(116.2, abs=0.1)
    assert load_table("round").standing_centre_height == pytest.approx(0.84)


def test_unknown_table_names_the_allowed_ones():
    with pytest.raises(ValueError, match="allowed tables: .*rectangle.*round"):
        load_table("kitchen")


@pytest.mark.parametrize("table", list_tables())
def test_scene_for_every_table(table):
    spec = load_table(table)
    m = build_scene(2, table)
    tb = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "table")
    assert m.body_mass[tb] == pytest.approx(spec.top_mass + 4 * spec.leg_mass)
    assert m.body_mass.sum() == pytest.approx(spec.top_mass + 4 * spec.leg_mass + 2 * 48.89, abs=0.2)
    # standing on its legs: bottom of the legs at z = centre - thickness / 2 - leg_length
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    legs = np.flatnonzero(m.geom_bodyid == tb)[1:]
    bottoms = d.geom_xpos[legs, 2] - m.geom_size[legs, 2]
    np.testing.assert_allclose(bottoms, d.xpos[tb, 2] - spec.standing_centre_height, atol=1e-9)


@pytest.mark.parametrize("n", range(1, 17))
def test_scene_for_every_team_size(n):
    m = build_scene(n, "round")
    lay = humanoid_layout(m, n)
    assert lay.body_ids.shape == (n, hs.NUM_BODIES) and lay.hinge_qpos.shape == (n, hs.NUM_DOF)
    assert len(np.unique(lay.body_ids)) == n * hs.NUM_BODIES
    assert m.nu == n * hs.NUM_DOF
    assert m.nq == 7 + n * (7 + hs.NUM_DOF)
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"a{n - 1}/left_foot") >= 0


def test_agents_collide_with_each_other_and_the_table():
    m = build_scene(2, "square")
    d = mujoco.MjData(m)
    lay = humanoid_layout(m, 2)
    # agent 0 inside the table's edge, agent 1 overlapping agent 0
    for i, x in enumerate((0.75, 0.9)):
        q = lay.root_qpos[i]
        d.qpos[q : q + 3] = (x, 0.0, 0.89)
    mujoco.mj_forward(m, d)
    bodies = {tuple(sorted((m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]))) for c in d.contact}
    agent = {b: i for i in range(2) for b in lay.body_ids[i]}
    pairs = {
        (
            agent.get(a, "table" if a == lay.table_body else "world"),
            agent.get(b, "table" if b == lay.table_body else "world"),
        )
        for a, b in bodies
    }
    assert any({p[0], p[1]} == {0, 1} for p in pairs), pairs
    assert any("table" in p and 0 in p for p in pairs), pairs


def test_bad_team_size_raises():
    for n in (0, 17):
        with pytest.raises(ValueError, match="team_size must be an integer in 1..16"):
            build_scene(n, "round")
    with pytest.raises(ValueError, match="body must be one of"):
        build_scene(2, "round", "robot")
