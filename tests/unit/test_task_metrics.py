"""Spec 10 metrics: jerk counting rule, window, cooperative ratio, incremental tracker."""

from __future__ import annotations

import math

import numpy as np
import pytest

from teamhoi.task import metrics as M

DT = 1.0 / 30.0


def test_jerk_of_a_cubic_is_six_a():
    t = np.arange(40) * DT
    a = 0.7
    traj = np.zeros((1, 40, 64, 3))
    traj[0, :, :, 0] = (a * t**3)[:, None]  # x only: mean over 3 axes divides by 3
    j = M.mean_abs_jerk(traj, np.array([5]), np.array([30]), DT)
    np.testing.assert_allclose(j, [6 * a / 3], rtol=1e-6)


def test_jerk_counting_rule():
    rng = np.random.default_rng(0)
    traj = rng.normal(size=(4, 20, 64, 3))
    start = np.array([2, 3, 5, 0])
    end = np.array([12, 6, 7, 19])
    j = M.mean_abs_jerk(traj, start, end, DT)
    for e in range(4):
        p = traj[e, start[e] : end[e] + 1]  # positions p_start .. p_end
        if len(p) < 4:
            assert j[e] == 0.0
            continue
        jerk = np.diff(p, n=3, axis=0) / DT**3
        np.testing.assert_allclose(j[e], np.abs(jerk).mean(), rtol=1e-9)
    assert j[2] == 0.0  # only 2 velocities counted: no jerk


def test_success_distance_and_coop_helpers():
    ok = M.success(np.array([0.01, 0.05]))
    assert ok.tolist() == [True, False]
    np.testing.assert_allclose(M.final_distance(np.array([0.2, 1.5]), ok), [0.03, 1.5])
    hd = np.array([[[0.05, 0.1]], [[0.05, 0.13]]])
    assert M.cooperative_step(hd, np.array([True, True])).tolist() == [True, False]
    assert M.cooperative_step(hd, np.array([False, True])).tolist() == [False, False]
    r = M.cooperative_time_ratio(
        np.array([[1, 0, 1, 1], [1, 1, 1, 1]], bool), np.array([[1, 1, 1, 0], [0, 0, 0, 0]], bool)
    )
    np.testing.assert_allclose(r[0], 2 / 3)
    assert math.isnan(r[1])


def _episode(rng, steps=60, open_at=10, putdown_at=40):
    """A synthetic carry: the table rises and moves from step open_at, putdown at putdown_at."""
    table = np.zeros((steps, 3))
    table[:, 2] = 0.84
    table[open_at:, 2] = 0.9
    table[open_at:, 0] = 0.3 + 0.05 * np.arange(steps - open_at)
    rim = rng.normal(scale=0.01, size=(steps, 64, 3)) + table[:, None, :]
    hand = np.full((steps, 2, 2), 0.5)
    hand[open_at:] = 0.1  # within 0.16 of the table (and within 0.12: cooperative)
    hand[open_at + 5 : open_at + 8, 1, 0] = 0.14  # three non-cooperative steps
    putdown = np.zeros(steps, bool)
    putdown[putdown_at:] = True
    return table, rim, hand, putdown


def test_tracker_matches_the_batch_definitions():
    rng = np.random.default_rng(1)
    steps, open_at, putdown_at = 60, 10, 40
    table, rim, hand, putdown = _episode(rng, steps, open_at, putdown_at)
    target = np.array([[2.0, 0.0, 0.94]])
    tr = M.EpisodeTracker(1, 2, "square", DT)
    tr.reset(np.array([0]), np.array([[0.0, 0.0, 0.85]]))
    for t in range(steps):
        tr.update(
            table_pos=table[t][None],
            target_pos=target,
            rim_world=rim[t][None],
            hand_dist=hand[t][None],
            touching=np.array([True]),
            putdown=putdown[t][None],
            task_reward=np.array([[1.0, 3.0]]),
        )
    (m,) = tr.finish(np.array([0]))
    np.testing.assert_allclose(
        m.mean_abs_jerk, M.mean_abs_jerk(rim[None], np.array([open_at]), np.array([putdown_at]), DT)[0], rtol=1e-9
    )
    window = putdown_at - open_at
    np.testing.assert_allclose(m.coop_ratio, (window - 3) / window)
    assert m.length == steps and m.team_size == 2 and m.table == "square"
    np.testing.assert_allclose(m.return_mean, 2.0 * steps)
    d_min = np.min(np.linalg.norm(table[:, :2] - target[0, :2], axis=-1))
    assert m.success == (d_min < 0.03)
    np.testing.assert_allclose(m.distance, 0.03 if m.success else np.linalg.norm(table[-1, :2] - target[0, :2]))


def test_tracker_without_window_and_reset():
    tr = M.EpisodeTracker(2, 1, "round", DT)
    tr.reset(np.array([0, 1]), np.zeros((2, 3)))
    for _ in range(5):
        tr.update(
            table_pos=np.array([[0, 0, 0.84], [0, 0, 0.84]]),
            target_pos=np.array([[0.01, 0, 0.94], [3, 0, 0.94]]),
            rim_world=np.zeros((2, 64, 3)),
            hand_dist=np.ones((2, 1, 2)),
            touching=np.zeros(2, bool),
            putdown=np.zeros(2, bool),
            task_reward=np.ones((2, 1)),
        )
    m0, m1 = tr.finish(np.array([0, 1]))
    assert math.isnan(m0.mean_abs_jerk) and math.isnan(m0.coop_ratio)
    assert m0.success and m0.distance == 0.03
    assert not m1.success and m1.distance == pytest.approx(3.0)
    tr.reset(np.array([1]), np.zeros((1, 3)))
    tr.update(
        table_pos=np.zeros((2, 3)),
        target_pos=np.ones((2, 3)),
        rim_world=np.zeros((2, 64, 3)),
        hand_dist=np.ones((2, 1, 2)),
        touching=np.zeros(2, bool),
        putdown=np.zeros(2, bool),
        task_reward=np.ones((2, 1)),
    )
    (m1b,) = tr.finish(np.array([1]))
    assert m1b.length == 1 and m1b.return_mean == 1.0


def test_tracker_validates_arguments():
    with pytest.raises(ValueError, match="num_envs"):
        M.EpisodeTracker(0, 2, "square", DT)
    with pytest.raises(ValueError, match="dt"):
        M.EpisodeTracker(1, 2, "square", 0.0)
