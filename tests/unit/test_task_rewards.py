"""Reward terms of spec 5 against hand-worked scenes (teamhoi.task.rewards)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from teamhoi import rotations as rot
from teamhoi.task import geometry as geo
from teamhoi.task import rewards as R
from teamhoi.task.rewards import RewardInputs, RewardWeights, compute_rewards

DT = 1.0 / 30.0
TABLE_Z = 0.85


def _scene(
    kind: str,
    size: tuple[float, float],
    root_xy,
    yaw=None,
    hands=None,
    prev_xy=None,
    target=(5.0, 0.0, 0.94),
    putdown=False,
    table_z=TABLE_Z,
    table_yaw=0.0,
) -> RewardInputs:
    """One scene (E = 1): table at the origin (height table_z), agents at root_xy (n, 2)."""
    root_xy = np.asarray(root_xy, dtype=np.float64).reshape(-1, 2)
    n = root_xy.shape[0]
    root = np.concatenate([root_xy, np.full((n, 1), 0.9)], axis=1)[None]
    prev = (
        root.copy()
        if prev_xy is None
        else np.concatenate([np.asarray(prev_xy, float).reshape(n, 2), np.full((n, 1), 0.9)], 1)[None]
    )
    if yaw is None:  # face the table centre
        yaw = np.arctan2(-root_xy[:, 1], -root_xy[:, 0])
    quat = rot.quat_about_axis(np.asarray(yaw, dtype=np.float64).reshape(n), rot.Z_AXIS)[None]
    if hands is None:  # hands far from the table, 0.5 m apart, level
        hands = np.stack([root[0] + [0, 0.25, 0.0], root[0] + [0, -0.25, 0.0]], axis=1)
        hands = hands + np.array([0, 0, 5.0])  # well away from the rim
    return RewardInputs(
        table_kind=np.array([geo.table_kind_code(kind)]),
        table_size=np.array([size], dtype=np.float64),
        table_pos=np.array([[0.0, 0.0, table_z]]),
        table_quat=rot.quat_about_axis(np.array([table_yaw]), rot.Z_AXIS),
        root_pos=root,
        prev_root_pos=prev,
        root_quat=quat,
        hand_pos=np.asarray(hands, dtype=np.float64).reshape(1, n, 2, 3),
        target_pos=np.array([target], dtype=np.float64),
        putdown=np.array([putdown]),
        dt=DT,
    )


def _outside(kind, size, idx, gap=0.3):
    pts, nrm, _ = geo.perimeter_points(kind, size)
    idx = np.asarray(idx)
    return pts[idx, :2] - gap * nrm[idx]


def _gripping_hands(kind, size, idx, below=0.0, table_z=TABLE_Z):
    """Hands of agents at perimeter points idx: on the rim points idx -2 / +2 (about 0.4 m apart
    on the big tables), `below` m under them."""
    pts, _, _ = geo.perimeter_points(kind, size)
    out = []
    for i in np.asarray(idx):
        left, right = pts[(i + 2) % 64].copy(), pts[(i - 2) % 64].copy()
        left[2] += table_z - below
        right[2] += table_z - below
        out.append([left, right])
    return np.array(out)


# ---- formation -------------------------------------------------------------------------------


def test_two_agents_opposite_round_table_spread_and_coverage():
    inp = _scene("round", (2.0, 2.0), _outside("round", (2.0, 2.0), [0, 32]))
    t = compute_rewards(inp, RewardWeights())
    np.testing.assert_allclose(t.r_ang, 1.0, atol=1e-6)
    # hull of points +-2 around 0 and 32: along x the hit is r cos(4 pi / 64), across r sin(4 pi / 64)
    along, across = math.cos(4 * math.pi / 64), math.sin(4 * math.pi / 64)
    assert abs(along - 0.981) < 1e-3 and abs(across - 0.195) < 1e-3
    np.testing.assert_allclose(t.r_cov, 0.5 * (along + across), atol=1e-6)  # ~0.588
    np.testing.assert_allclose(t.r_form, 0.75 * 0.5 * (along + across) + 0.25, atol=1e-6)


def test_single_agent_coverage_and_spread_are_one():
    inp = _scene("box", (1.6, 1.6), [[0.3, -1.4]])
    t = compute_rewards(inp, RewardWeights())
    assert t.r_cov.item() == 1.0 and t.r_ang.item() == 1.0 and t.r_form.item() == 1.0


@pytest.mark.parametrize("idx", [[8, 24, 40, 56], [0, 16, 32, 48]], ids=["sides", "corners"])
def test_four_agents_around_square_table_form_perfectly(idx):
    size = (1.6, 1.6)
    t = compute_rewards(_scene("box", size, _outside("box", size, idx)), RewardWeights())
    np.testing.assert_allclose(t.r_ang, 1.0, atol=1e-6)
    np.testing.assert_allclose(t.r_cov, 1.0, atol=1e-6)
    np.testing.assert_allclose(t.r_form, 1.0, atol=1e-6)


def test_agents_bunched_on_one_side_cover_nothing_and_spread_badly():
    size = (1.6, 1.6)
    t = compute_rewards(_scene("box", size, _outside("box", size, [6, 8, 10])), RewardWeights())
    np.testing.assert_allclose(t.r_cov, 0.0, atol=1e-12)  # centre outside the hull
    assert (t.r_ang < 0.01).all()


def test_angular_gaps_hand_worked():
    # three agents at 0, 90 and 180 degrees about the centre
    xy = np.array([[[2.0, 0.0], [0.0, 2.0], [-2.0, 0.0]]])
    gp, gm = R.angular_gaps(xy, np.zeros((1, 2)))
    np.testing.assert_allclose(gp, [[np.pi / 2, np.pi / 2, np.pi]])
    np.testing.assert_allclose(gm, [[np.pi, np.pi / 2, np.pi / 2]])
    ideal = 2 * np.pi / 3
    expected0 = math.exp(-3 * 0.5 * ((np.pi / 2 - ideal) ** 2 + (np.pi - ideal) ** 2))
    np.testing.assert_allclose(R.r_ang(xy, np.zeros((1, 2)))[0, 0], expected0)


# ---- walking ---------------------------------------------------------------------------------


def test_r_pos_near_condition_and_shape():
    np.testing.assert_allclose(
        R.r_pos(np.array([0.3, 0.45, 0.1, 0.6, 2.0])), [1.0, 1.0, 1.0, math.exp(-2 * 0.09), math.exp(-2 * 1.7**2)]
    )


def test_r_vel_band_sign_and_near_lock():
    n_in = np.array([[1.0, 0.0]])
    far = np.array([3.0])
    v = lambda s: np.array([[s, 0.0]])  # noqa: E731
    assert R.r_vel(v(2.0), n_in, far)[0] == 1.0
    np.testing.assert_allclose(R.r_vel(v(1.0), n_in, far)[0], math.exp(-2 * 0.25))
    np.testing.assert_allclose(R.r_vel(v(3.0), n_in, far)[0], math.exp(-2 * 0.25))
    assert R.r_vel(v(-1.0), n_in, far)[0] == 0.0  # walking away
    assert R.r_vel(v(0.0), n_in, np.array([0.35]))[0] == 1.0  # standing at its spot


def test_walking_terms_through_compute_rewards():
    size = (1.6, 1.6)
    # agent 3 m below the table, walking up (along the inward normal of point 8) at 2 m/s
    xy = np.array([[0.0, -3.78]])
    inp = _scene("box", size, xy, yaw=[np.pi / 2], prev_xy=xy - [0.0, 2.0 * DT])
    t = compute_rewards(inp, RewardWeights())
    np.testing.assert_allclose(t.np_dist, 3.0, atol=1e-6)
    np.testing.assert_allclose(t.r_pos, math.exp(-2 * 2.7**2), rtol=1e-5)
    np.testing.assert_allclose(t.r_vel, 1.0, atol=1e-6)
    np.testing.assert_allclose(t.r_face, 1.0, atol=1e-6)  # far: faces the centre
    t_away = compute_rewards(_scene("box", size, xy, yaw=[-np.pi / 2]), RewardWeights())
    np.testing.assert_allclose(t_away.r_face, 0.0, atol=1e-6)


def test_r_face_switches_from_centre_to_normal_near_the_table():
    heading = np.array([[[1.0, 0.0]]])
    normal = np.array([[[0.0, 1.0]]])  # near: facing along the rim gives nothing...
    root = np.array([[[0.0, -1.0]]])
    centre = np.array([[1.0, -1.0]])  # ...while the centre is straight ahead
    near = R.r_face(heading, normal, root, centre, np.array([[0.3]]))
    far = R.r_face(heading, normal, root, centre, np.array([[3.0]]))
    w_near = 1 / (1 + math.exp(-10 * (0.3 - 1.0)))
    np.testing.assert_allclose(near, w_near, rtol=1e-9)
    np.testing.assert_allclose(far, 1 / (1 + math.exp(-10 * 2.0)), rtol=1e-9)


# ---- hands, contact, lift ------------------------------------------------------------------------


def test_hand_contact_and_lift_when_gripping_the_rim():
    size = (1.6, 1.6)
    # table raised so its rim (z_local -0.03) is at 0.94, hands 0.02 m under points 6 and 10
    tz = 0.97
    hands = _gripping_hands("box", size, [8], below=0.02, table_z=tz)
    inp = _scene("box", size, _outside("box", size, [8]), hands=hands, table_z=tz)
    t = compute_rewards(inp, RewardWeights.stage1())
    np.testing.assert_allclose(t.hand_dist, 0.02, atol=1e-6)
    assert t.hand_contact.tolist() == [[[1.0, 1.0]]]
    sep = 4 * 0.0975  # the hands hold points 4 apart: 0.39 m < 0.4
    expected_hand = math.exp(-5 * 0.02) * 1.0 * math.exp(-5 * (0.4 - sep) ** 2) * 1.0
    np.testing.assert_allclose(t.r_hand, expected_hand, rtol=1e-5)
    np.testing.assert_allclose(t.r_contact, 1 - 0.02 / 0.06, rtol=1e-5)
    np.testing.assert_allclose(t.r_lift, 1.0, atol=1e-6)


def test_hand_terms_hand_worked():
    hands = np.array([[[[0.0, 0.25, -0.03], [0.0, -0.25, 0.05]]]])  # left below its point, right above
    near_pts = np.array([[[[0.0, 0.25, 0.0], [0.0, -0.25, 0.0]]]])
    e = np.array([[[0.03, 0.05]]])
    r = R.r_hand(hands, near_pts, e, np.array([[0.5]]))
    prox = 0.5 * (math.exp(-5 * 0.03) + math.exp(-5 * 0.05))
    z_above = 0.5 * (1.0 + math.exp(-3 * 1.0))
    same = math.exp(-20 * 0.08**2)
    np.testing.assert_allclose(r, prox * z_above * 1.0 * same, rtol=1e-9)
    assert R.r_hand(hands, near_pts, e, np.array([[1.2]]))[0, 0] == 0.0  # too far from the rim
    np.testing.assert_allclose(R.r_contact(e), [[min(1 - 0.03 / 0.06, 1 - 0.05 / 0.06)]])
    np.testing.assert_allclose(R.r_contact(np.array([[[0.0, 0.07]]])), [[0.0]])
    # lift: only the hand in contact (e < 0.04) counts
    held = np.array([[[[0, 0, 0.94], [0, 0, 0.84]]]])
    np.testing.assert_allclose(R.r_lift(held, np.array([[[True, False]]])), [[0.5]])
    np.testing.assert_allclose(R.r_lift(held, np.array([[[True, True]]])), [[0.5 * (1 + math.exp(-0.5))]])


# ---- carrying -------------------------------------------------------------------------------------


def _carrying_scene(idx, putdown=False, target=(2.0, 0.0, 0.94), kind="box", size=(1.6, 1.6), yaw=None):
    tz = 0.97
    return _scene(
        kind,
        size,
        _outside(kind, size, idx),
        yaw=yaw,
        hands=_gripping_hands(kind, size, idx, 0.01, tz),
        table_z=tz,
        target=target,
        putdown=putdown,
    )


def test_transport_and_align_need_the_whole_team_carrying():
    idx = [8, 24, 40, 56]
    t = compute_rewards(_carrying_scene(idx), RewardWeights())
    np.testing.assert_allclose(t.r_transport, math.exp(-0.15 * 4.0), rtol=1e-6)
    assert (t.r_pos == 1.0).all()  # locked while carrying (transport weight non-zero)
    # the agent farthest from the target (+x) is the one at -x (index 56); it faces +x
    np.testing.assert_allclose(t.r_align, 1.0, atol=1e-6)
    # one hand off the rim: no transport, no alignment
    inp = _carrying_scene(idx)
    inp.hand_pos[0, 1, 0, 2] += 0.5
    t2 = compute_rewards(inp, RewardWeights())
    assert (t2.r_transport == 0).all() and (t2.r_align == 0).all()


def test_align_hand_worked_and_done_radius():
    heading = np.array([[[1.0, 0.0], [0.0, 1.0]]])  # agent 0 faces +x, agent 1 faces +y
    root = np.array([[[0.0, -1.0, 0.9], [0.0, 1.0, 0.9]]])
    table = np.array([[0.0, 0.0, 0.9]])
    target = np.array([[0.0, -3.0, 0.94]])  # agent 1 is farthest; it faces away (+y vs -y)
    assert R.r_align(root, heading, table, target, np.array([True]))[0] == 0.0
    target2 = np.array([[3.0, 3.0, 0.94]])  # agent 0 farthest; faces +x, target at 45 deg
    np.testing.assert_allclose(R.r_align(root, heading, table, target2, np.array([True])), [math.sqrt(0.5)])
    near_target = np.array([[0.0, -0.4, 0.94]])
    assert R.r_align(root, heading, table, near_target, np.array([True]))[0] == 1.0
    assert R.r_align(root, heading, table, near_target, np.array([False]))[0] == 0.0


def test_stage1_does_not_lock_r_pos_while_carrying():
    t = compute_rewards(_carrying_scene([8, 24, 40, 56]), RewardWeights.stage1())
    np.testing.assert_allclose(t.np_dist, 0.3, atol=1e-6)
    np.testing.assert_allclose(t.r_pos, 1.0, atol=1e-6)  # near condition anyway
    inp = _carrying_scene([8, 24, 40, 56])
    inp.root_pos[..., :2] *= 1.8  # step back: far from the spot, still "holding" (hands unchanged)
    t1 = compute_rewards(inp, RewardWeights.stage1())
    t2 = compute_rewards(inp, RewardWeights.stage2())
    assert (t1.r_pos < 0.9).all() and (t2.r_pos == 1.0).all()


# ---- putdown ----------------------------------------------------------------------------------------


def test_putdown_terms_and_holding_rule():
    idx = [8, 24, 40, 56]
    inp = _scene("box", (1.6, 1.6), _outside("box", (1.6, 1.6), idx), putdown=True, target=(0.0, 0.0, 0.94))
    t = compute_rewards(inp, RewardWeights())
    # hands far from the table (released) and standing still: 0.8 * 1 + 0.2 * 1
    np.testing.assert_allclose(t.r_putdown, 1.0, atol=1e-9)
    for name in R.PUTDOWN_HELD_TERMS:
        assert (getattr(t, name) == 1.0).all(), name
    # in stage 1 (putdown weight 0) nothing is held and r_putdown is not computed
    t1 = compute_rewards(inp, RewardWeights.stage1())
    assert (t1.r_hand < 1e-9).all() and (t1.r_contact == 0).all() and (t1.r_putdown == 0).all()
    assert "r_putdown" not in t1.computed


def test_putdown_hand_height_term():
    hands = np.array([[[[0, 0, 0.65], [0, 0, 0.85]]]])
    vel = np.zeros((1, 1, 2))
    on_table = np.array([[[0.03, 0.03]]])
    r = R.r_putdown(hands, on_table, vel, np.array([True]))
    np.testing.assert_allclose(r, 0.8 * math.exp(-5 * 0.2) + 0.2)
    released = np.array([[[0.08, 0.2]]])
    np.testing.assert_allclose(
        R.r_putdown(hands, released, np.array([[[1.0, 0.0]]]), np.array([True])), 0.8 + 0.2 * math.exp(-2.0)
    )
    assert R.r_putdown(hands, on_table, vel, np.array([False]))[0, 0] == 0.0


# ---- weights and the total ---------------------------------------------------------------------------


def test_stage_weight_tables():
    assert RewardWeights().as_array().tolist() == [0.2, 0.4, 0.2, 0.6, 0.7, 0.7, 0.7, 1.0, 0.4, 1.0]
    assert RewardWeights.stage2() == RewardWeights.finetune() == RewardWeights()
    s1 = RewardWeights.stage1()
    assert (s1.transport, s1.align, s1.putdown) == (0.0, 0.0, 0.0)
    assert s1.as_array()[:7].tolist() == [0.2, 0.4, 0.2, 0.6, 0.7, 0.7, 0.7]
    assert RewardWeights.for_stage("stage1") == s1
    with pytest.raises(ValueError, match="stage must be one of"):
        RewardWeights.for_stage("stage3")
    with pytest.raises(ValueError, match="RewardWeights.lift"):
        RewardWeights(lift=-1.0)


def test_weights_by_term_name():
    """`envs.reward_weights` names the terms of teamhoi.constants.REWARD_TERMS, RewardWeights'
    fields in spec 5's order; a named term replaces the stage's weight, the others keep it."""
    import dataclasses

    from teamhoi.constants import REWARD_TERMS

    assert tuple(f.name for f in dataclasses.fields(RewardWeights)) == REWARD_TERMS
    w = RewardWeights.for_config("stage1", {"form": 1.2, "lift": 0.0})
    assert w.as_array().tolist() == [0.2, 0.4, 0.2, 1.2, 0.7, 0.7, 0.0, 0.0, 0.0, 0.0]
    assert RewardWeights.for_config("stage2", {}) == RewardWeights.for_config("stage2") == RewardWeights()
    with pytest.raises(ValueError, match=r"unknown reward term\(s\) \['frm'\]; allowed: pos, vel"):
        RewardWeights.for_config("stage1", {"frm": 1.0})


def test_total_is_the_raw_weighted_sum():
    rng = np.random.default_rng(3)
    pos = rng.uniform(-3, 3, size=(3, 2))
    inp = _scene("round", (2.0, 2.0), pos, yaw=rng.uniform(-3, 3, 3), prev_xy=pos - rng.normal(size=(3, 2)) * 0.05)
    w = RewardWeights()
    t = compute_rewards(inp, w)
    expected = (
        w.pos * t.r_pos
        + w.vel * t.r_vel
        + w.face_ang * np.sqrt(t.r_face * t.r_ang)
        + w.form * t.r_form
        + w.hand * t.r_hand * t.r_cov
        + w.contact * t.r_contact
        + w.lift * t.r_lift * t.r_cov
        + w.transport * t.r_transport
        + w.align * t.r_align
        + w.putdown * t.r_putdown
    )
    np.testing.assert_allclose(t.total, expected, rtol=1e-6)
    assert t.total.dtype == np.float32 and t.total.shape == (1, 3)


def test_zero_weight_terms_are_not_computed():
    inp = _scene("box", (2.0, 1.2), [[0.0, -1.2], [0.0, 1.2]])
    w = RewardWeights(face_ang=0.0, form=0.0, hand=0.0, lift=0.0, transport=0.0, align=0.0, putdown=0.0)
    t = compute_rewards(inp, w)
    assert set(t.computed) == {"r_pos", "r_vel", "r_contact"}
    for name in ("r_face", "r_ang", "r_cov", "r_form", "r_hand", "r_lift"):
        assert (getattr(t, name) == 0).all(), name
    full = compute_rewards(inp, RewardWeights())
    assert full.r_cov.max() > 0 and full.r_ang.max() > 0
    np.testing.assert_allclose(t.total, 0.2 * full.r_pos + 0.4 * full.r_vel + 0.7 * full.r_contact, rtol=1e-6)


def test_inputs_are_validated_with_field_names():
    inp = _scene("box", (1.6, 1.6), [[0.0, -1.2]])
    with pytest.raises(ValueError, match="RewardInputs.hand_pos"):
        RewardInputs(**{**inp.__dict__, "hand_pos": np.zeros((1, 1, 3))})
    with pytest.raises(ValueError, match="RewardInputs.dt"):
        RewardInputs(**{**inp.__dict__, "dt": 0.0})


def test_rotated_table_gives_the_same_rewards():
    """Rewards are defined in the table's frame: rotating and shifting the whole scene is a no-op."""
    rng = np.random.default_rng(7)
    size = (2.0, 1.2)
    xy = _outside("box", size, [3, 20, 41]) + rng.normal(scale=0.2, size=(3, 2))
    base = _scene("box", size, xy, yaw=rng.uniform(-3, 3, 3))
    a = 0.9
    turned = _scene(
        "box",
        size,
        rot.rotate_2d(xy, np.array(a)),
        yaw=rot.heading_angle(base.root_quat[0]) + a,
        table_yaw=a,
        target=tuple(rot.rotate_2d(base.target_pos[0, :2], np.array(a))) + (0.94,),
    )
    t0, t1 = compute_rewards(base, RewardWeights()), compute_rewards(turned, RewardWeights())
    for name in R.TERM_NAMES + ("total", "np_dist"):
        np.testing.assert_allclose(getattr(t1, name), getattr(t0, name), atol=1e-5, err_msg=name)


# ---- CooHOI* pieces (spec 11) ---------------------------------------------------------------------------


def test_coohoi_assignment_is_one_to_one_in_ccw_order():
    pts, _, _ = geo.perimeter_points("box", (1.6, 1.6))
    point_idx = R.coohoi_fixed_contact_points(pts, 4)
    assert point_idx.tolist() == [0, 16, 32, 48]  # the four corners, from the bottom-left
    # agents near the corners, listed in a scrambled order
    root = np.array([[[2.0, 2.0], [-2.0, -2.1], [-2.0, 2.0], [2.1, -2.0]]])
    assigned = R.coohoi_assign_contact_points(root, np.zeros((1, 2)), point_idx, pts[None, :, :2])
    assert assigned.tolist() == [[32, 0, 48, 16]]
    assert sorted(assigned[0].tolist()) == point_idx.tolist()


def test_coohoi_approach_reward():
    root = np.array([[[2.0, 0.0], [0.0, 2.0], [-2.0, 0.0]]])
    target = np.array([[[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]])
    np.testing.assert_allclose(R.coohoi_approach_reward(root, np.zeros((1, 2)), target), [[1.0, 0.5, 0.0]], atol=1e-12)


def test_one_weighted_sum_serves_both_totals_and_their_needed_terms():
    rng = np.random.default_rng(5)
    t = {name: rng.uniform(0, 1, (2, 3)) for name in R.TERM_NAMES}
    w = RewardWeights()
    teamhoi = (
        w.pos * t["r_pos"]
        + w.vel * t["r_vel"]
        + w.face_ang * np.sqrt(t["r_face"] * t["r_ang"])
        + w.form * t["r_form"]
        + w.hand * t["r_hand"] * t["r_cov"]
        + w.contact * t["r_contact"]
        + w.lift * t["r_lift"] * t["r_cov"]
        + w.transport * t["r_transport"]
        + w.align * t["r_align"]
        + w.putdown * t["r_putdown"]
    )
    np.testing.assert_allclose(R.total_reward(t, w), teamhoi, rtol=1e-12)
    coohoi = (
        (w.pos + w.form) * t["r_approach"]
        + w.vel * t["r_vel"]
        + w.face_ang * t["r_face"]
        + w.hand * t["r_hand"]
        + w.contact * t["r_contact"]
        + w.lift * t["r_lift"]
        + w.transport * t["r_transport"]
        + w.align * t["r_align"]
        + w.putdown * t["r_putdown"]
    )
    np.testing.assert_allclose(R.coohoi_total_reward(t, w), coohoi, rtol=1e-12)
    # each weight alone needs its product's terms (and r_form its inputs r_cov, r_ang)
    zero = {f.name: 0.0 for f in dataclasses.fields(RewardWeights)}
    alone = {
        "pos": {"r_pos"},
        "face_ang": {"r_face", "r_ang"},
        "form": {"r_form", "r_cov", "r_ang"},
        "hand": {"r_hand", "r_cov"},
        "lift": {"r_lift", "r_cov"},
    }
    for name, need in alone.items():
        only = RewardWeights(**{**zero, name: 1.0})
        assert R.required_terms(only) == need, name
    assert R.coohoi_required_terms(RewardWeights(**{**zero, "form": 1.0})) == {"r_approach"}
    assert R.coohoi_required_terms(RewardWeights(**{**zero, "hand": 1.0})) == {"r_hand"}
    assert R.required_terms(RewardWeights(**zero)) == set()
    assert np.all(R.total_reward(t, RewardWeights(**zero)) == 0.0)
