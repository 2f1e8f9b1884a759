"""assets/humanoid.xml against the figures of teamhoi/sim/humanoid_spec.py (spec 1)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from teamhoi.sim import humanoid_spec as hs
from teamhoi.sim.scene import HUMANOID_XML

OBJ = mujoco.mjtObj


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(HUMANOID_XML))


def test_bodies_in_spec_order_with_parents_and_offsets(model):
    names = [mujoco.mj_id2name(model, OBJ.mjOBJ_BODY, i) for i in range(1, model.nbody)]
    assert tuple(names) == hs.BODY_NAMES
    parents = tuple(int(p) - 1 for p in model.body_parentid[1:])
    assert parents == hs.BODY_PARENTS
    np.testing.assert_allclose(model.body_pos[2:], hs.BODY_OFFSETS[1:], atol=1e-9)
    assert model.body_pos[1, 2] == pytest.approx(hs.ROOT_HEIGHT_INIT)


def test_root_is_free_and_hinges_follow_dof_names(model):
    assert model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    names = [mujoco.mj_id2name(model, OBJ.mjOBJ_JOINT, j) for j in range(1, model.njnt)]
    assert tuple(names) == hs.DOF_NAMES
    assert np.all(model.jnt_type[1:] == mujoco.mjtJoint.mjJNT_HINGE)
    assert np.all(model.jnt_limited[1:] == 1)
    np.testing.assert_allclose(model.jnt_range[1:, 0], hs.DOF_LOW, atol=1e-6)
    np.testing.assert_allclose(model.jnt_range[1:, 1], hs.DOF_HIGH, atol=1e-6)
    dof = model.jnt_dofadr[1:]
    np.testing.assert_allclose(model.dof_armature[dof], hs.DOF_ARMATURE)
    np.testing.assert_allclose(model.dof_damping[dof], hs.PASSIVE_DAMPING)


def test_hinge_axes_and_bodies(model):
    axes = {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}
    j = 1
    for spec in hs.JOINTS:
        for ax in spec.axes:
            np.testing.assert_allclose(model.jnt_axis[j], axes[ax])
            body = mujoco.mj_id2name(model, OBJ.mjOBJ_BODY, model.jnt_bodyid[j])
            assert body == spec.body
            j += 1


def test_pd_actuators(model):
    assert model.nu == hs.NUM_DOF
    names = [mujoco.mj_id2name(model, OBJ.mjOBJ_ACTUATOR, a) for a in range(model.nu)]
    assert tuple(names) == hs.DOF_NAMES
    np.testing.assert_array_equal(model.actuator_trnid[:, 0], np.arange(1, model.njnt))
    kp = model.actuator_gainprm[:, 0]
    np.testing.assert_allclose(kp, hs.DOF_KP)
    np.testing.assert_allclose(model.actuator_biasprm[:, 1], -hs.DOF_KP)  # force = kp (ctrl - q) - kv qdot
    np.testing.assert_allclose(model.actuator_biasprm[:, 2], -hs.DOF_KD)
    assert np.all(model.actuator_forcelimited == 1)
    np.testing.assert_allclose(model.actuator_forcerange[:, 1], hs.DOF_TORQUE_LIMIT)
    np.testing.assert_allclose(model.actuator_forcerange[:, 0], -hs.DOF_TORQUE_LIMIT)
    assert np.all(model.actuator_ctrllimited == 0)


def test_masses_and_geometry(model):
    total = float(model.body_mass.sum())
    assert total == pytest.approx(48.9, abs=0.1)
    expected = {"pelvis": 10.0, "torso": 12.0, "head": 3.88, "right_hand": 0.5, "left_foot": 1.0}
    for name, m in expected.items():
        assert model.body_mass[mujoco.mj_name2id(model, OBJ.mjOBJ_BODY, name)] == pytest.approx(m, abs=0.02)
    for hand in ("left_hand", "right_hand"):
        b = mujoco.mj_name2id(model, OBJ.mjOBJ_BODY, hand)
        (g,) = np.flatnonzero(model.geom_bodyid == b)
        assert model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
        assert model.geom_size[g, 0] == pytest.approx(0.04)
        np.testing.assert_allclose(model.geom_pos[g], 0.0, atol=1e-12)
    np.testing.assert_allclose(model.geom_friction[:, 0], hs.CONTACT_FRICTION)


def test_pd_scale_offset_examples():
    scale, offset = hs.pd_action_scale_offset()
    i = hs.DOF_NAMES.index("right_knee")
    assert offset[i] == pytest.approx(np.deg2rad(80)) and scale[i] == pytest.approx(0.7 * np.deg2rad(160))
    assert scale[hs.DOF_NAMES.index("right_shoulder_x")] == pytest.approx(np.pi)
    assert scale[hs.DOF_NAMES.index("abdomen_y")] == pytest.approx(1.2 * np.deg2rad(90))
