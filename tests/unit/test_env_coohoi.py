"""CooHOI* task variant of the environment (spec 11): validated options, fixed one-to-one
designated contact points, approach-angle reward replacing the formation / walking-position
terms, and the stage-1 physics options (frictionless table legs, scaled table mass)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from teamhoi import rotations as rot
from teamhoi.task import geometry as geo
from teamhoi.task import rewards as R
from teamhoi.task.env import CarryEnv, EnvConfig

FORMATION = ("r_pos", "r_form", "r_cov", "r_ang")


def _env(body="mover", n=4, table="rectangle", stage="stage2", E=3, **kw) -> CarryEnv:
    return CarryEnv(EnvConfig(team_size=n, table=table, stage=stage, num_envs=E, body=body, seed=3, **kw))


# ---- configuration ---------------------------------------------------------------------------------


def test_task_variant_is_validated_with_the_allowed_values():
    assert EnvConfig(team_size=2, table="square", stage="stage1", num_envs=1).task_variant == "teamhoi"
    with pytest.raises(
        ValueError, match=r"task_variant: 'coohoi' is not allowed; allowed values: 'teamhoi', 'coohoi_star'"
    ):
        EnvConfig(team_size=2, table="square", stage="stage1", num_envs=1, task_variant="coohoi")


@pytest.mark.parametrize(
    "field,value",
    [
        ("table_leg_friction", -0.1),
        ("table_leg_friction", float("nan")),
        ("table_leg_friction", True),
        ("table_mass_scale", 0.0),
        ("table_mass_scale", -1.0),
        ("table_mass_scale", "half"),
    ],
)
def test_physics_options_are_validated(field, value):
    with pytest.raises(ValueError, match=f"EnvConfig.{field}"):
        EnvConfig(team_size=1, table="square", stage="stage1", num_envs=1, **{field: value})


# ---- designated points and rewards --------------------------------------------------------------------


def test_designated_points_are_one_to_one_ccw_and_fixed_per_episode():
    env = _env(n=4, E=4, task_variant="coohoi_star")
    env.reset()
    fixed = R.coohoi_fixed_contact_points(env.state.perimeter_local, 4)
    first = env.designated_idx.copy()
    root = env.state.agents.root_pos[..., :2]
    for e in range(env.num_envs):
        assert sorted(first[e].tolist()) == sorted(fixed.tolist())  # a permutation: one point each
        # agents ranked counter-clockwise from the bottom-left get the points in the same rank
        agent_rank = np.argsort(R.ccw_order_from_bottom_left(root[e]))
        pts = env.state.perimeter_local[first[e], :2]
        point_rank = np.argsort(R.ccw_order_from_bottom_left(pts))
        np.testing.assert_array_equal(agent_rank, point_rank)
    for _ in range(3):
        env.step(env.random_actions())
    np.testing.assert_array_equal(env.designated_idx, first)  # fixed within the episode


def test_coohoi_rewards_replace_formation_and_position_terms():
    env = _env(n=3, E=3, task_variant="coohoi_star")
    env.reset()
    for _ in range(3):
        s = env.step(env.random_actions())
    t = s.rewards
    assert "r_approach" in t.computed and not set(FORMATION) & set(t.computed)
    for name in FORMATION:
        assert np.all(getattr(t, name) == 0.0), name
    # the approach reward from the state the step ended in (no episode ended: 3 steps)
    st = env.state
    kin, table, rim = st.agents, st.table, st.rim
    des = geo.gather_points(rim[..., :2], env.designated_idx)
    expect = R.coohoi_approach_reward(kin.root_pos[..., :2].astype(np.float64), table.pos[:, :2], des)
    np.testing.assert_allclose(t.r_approach, expect, atol=1e-5)
    assert np.all((t.r_approach >= 0) & (t.r_approach <= 1))
    w = env.weights
    total = (
        (w.pos + w.form) * t.r_approach
        + w.vel * t.r_vel
        + w.face_ang * t.r_face
        + w.hand * t.r_hand
        + w.contact * t.r_contact
        + w.lift * t.r_lift
        + w.transport * t.r_transport
        + w.align * t.r_align
        + w.putdown * t.r_putdown
    )
    np.testing.assert_allclose(s.task_reward, total, atol=1e-5)


def test_teamhoi_variant_is_unchanged_by_the_coohoi_option():
    a, b = _env(n=2, E=2), _env(n=2, E=2, task_variant="teamhoi")
    sa, sb = a.reset(), b.reset()
    for _ in range(3):
        act = a.random_actions()
        sa, sb = a.step(act), b.step(act)
    assert "r_approach" not in sa.rewards.computed and np.all(sa.rewards.r_approach == 0)
    np.testing.assert_array_equal(sa.task_reward, sb.task_reward)
    np.testing.assert_array_equal(sa.obs.object, sb.obs.object)


def test_walking_terms_aim_at_the_designated_point():
    """An agent standing 0.3 m outside its designated point (on the ray from the centre) gets
    r_vel = 1 (near condition on the designated point's distance) and r_approach = 1."""
    pts, _, _ = geo.perimeter_points("box", (1.6, 1.6))
    des = 10
    radial = pts[des, :2] / np.linalg.norm(pts[des, :2])
    root_xy = pts[des, :2] + 0.3 * radial  # on the ray centre -> point: approach angle 0
    other = np.array([3.0, 3.0])  # a second agent far away, designated point 42
    rp = np.array([[[*root_xy, 0.9], [*other, 0.9]]])
    inp = R.RewardInputs(
        table_kind=np.array([0]),
        table_size=np.array([[1.6, 1.6]]),
        table_pos=np.array([[0.0, 0.0, 0.84]]),
        table_quat=np.array([[0.0, 0.0, 0.0, 1.0]]),
        root_pos=rp,
        prev_root_pos=rp.copy(),
        root_quat=np.tile([0.0, 0.0, 0.0, 1.0], (1, 2, 1)),
        hand_pos=np.tile(rp[:, :, None], (1, 1, 2, 1)),
        target_pos=np.array([[5.0, 0.0, 0.94]]),
        putdown=np.array([False]),
        dt=1 / 30,
        designated_idx=np.array([[des, 42]]),
    )
    t = R.compute_rewards(inp, R.RewardWeights.stage1())
    assert t.r_vel[0, 0] == pytest.approx(1.0) and t.r_approach[0, 0] == pytest.approx(1.0, abs=1e-6)
    assert t.r_vel[0, 1] == 0.0  # standing still far away: no approach speed
    with pytest.raises(ValueError, match="designated_idx"):
        R.RewardInputs(**{**inp.__dict__, "designated_idx": np.array([[0, 64]])})


def test_object_observation_starts_at_the_designated_point():
    env = _env(n=2, E=2, task_variant="coohoi_star")
    s = env.reset()
    st = env.state
    kin, rim = st.agents, st.rim
    first = geo.gather_points(rim, env.designated_idx)  # (E, n, 3)
    yaw = rot.heading_angle(kin.root_quat.astype(np.float64))
    local = geo.to_heading_frame(yaw, first - kin.root_pos)
    np.testing.assert_allclose(s.obs.object[..., 3:6], local, atol=1e-5)


# ---- stage-1 physics options ---------------------------------------------------------------------------


def _slide_distance(env: CarryEnv, speed: float = 1.0, steps: int = 60) -> float:
    """Push the standing table to `speed` m/s along x and let it slide (no agent touches it)."""
    env.reset()
    m, d = env.model, env.datas[0]
    mujoco.mj_forward(m, d)
    for _ in range(30):  # let it settle on its legs
        mujoco.mj_step(m, d)
    x0 = float(d.qpos[env.agents.layout.table_qpos])
    d.qvel[env.agents.layout.table_dof] = speed
    for _ in range(steps):
        mujoco.mj_step(m, d)
    return float(d.qpos[env.agents.layout.table_qpos]) - x0


def test_frictionless_legs_let_the_table_slide():
    normal = _slide_distance(_env(n=1, E=1, table="square"))
    frictionless = _env(n=1, E=1, table="square", table_leg_friction=0.0)
    legs = [i for i in range(frictionless.model.ngeom) if frictionless.model.geom(i).name.startswith("table_leg")]
    assert len(legs) == 4 and np.all(frictionless.model.geom_friction[legs, 0] == 0.0)
    assert np.all(frictionless.model.geom_condim[legs] == 1) and np.all(frictionless.model.geom_priority[legs] == 1)
    slid = _slide_distance(frictionless)
    # with friction 1 the table stops within ~v^2 / (2 mu g) = 5 cm; frictionless it keeps going
    assert normal < 0.1 and slid > 3 * normal and slid > 0.2, (normal, slid)


def test_table_mass_scale_halves_the_table():
    full, half = _env(n=1, E=1), _env(n=1, E=1, table_mass_scale=0.5)
    m_full = full.model.body_mass[full._table_body]
    m_half = half.model.body_mass[half._table_body]
    assert m_half == pytest.approx(0.5 * m_full) and m_full == pytest.approx(57.6 + 4 * full.table.leg_mass, rel=1e-6)


def test_pickled_env_continues_identically():
    """Samplers pickle their envs for bit-exact resume: the designated points travel with the
    env, and the cached views into MjData memory (state reads, warning counters) are rebuilt
    for the unpickled copy instead of pointing at the original's buffers."""
    import pickle

    env = _env(body="humanoid", n=2, E=2, task_variant="coohoi_star", episode_length=6)
    env.reset()
    for _ in range(2):
        env.step(env.random_actions() * 0.3)
    clone = pickle.loads(pickle.dumps(env))
    np.testing.assert_array_equal(clone.designated_idx, env.designated_idx)
    rng = np.random.default_rng(0)
    for _ in range(8):  # crosses an episode end (auto-reset) at step 6
        a = rng.uniform(-0.3, 0.3, size=(2, 2, env.action_dim)).astype(np.float32)
        s1, s2 = env.step(a), clone.step(a)
        np.testing.assert_array_equal(s1.obs.proprio, s2.obs.proprio)
        np.testing.assert_array_equal(s1.task_reward, s2.task_reward)
    assert clone.raw._views_of is clone.datas
    assert np.shares_memory(clone._warning_views()[0], clone.datas[0].warning.number)
