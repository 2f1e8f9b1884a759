"""Best-snapshot selection (`select_best_window`, teamhoi.train.selection): a pure function
of the training episodes' end-of-episode r_form; the formula is checked by hand."""

from __future__ import annotations

import pytest
import torch

from teamhoi.train.selection import BestPolicySelector

BEST = {(2, "square"): 0.5, (2, "round"): 1.0, (3, "square"): 0.8, (3, "round"): 0.4}


def _selector(window: int = 2) -> BestPolicySelector:
    return BestPolicySelector(window, list(BEST), lambda n, t: BEST[(n, t)])


def _snap(value: float):
    calls = []

    def snapshot():
        calls.append(value)
        return {"w": torch.tensor([value])}

    return snapshot, calls


def test_score_is_min_over_sizes_of_mean_over_tables_of_ratio():
    sel = _selector(window=3)
    snap, _ = _snap(1.0)
    # n=2: square mean(0.2, 0.4)/0.5 = 0.6, round 0.9/1.0 = 0.9 -> 0.75
    r = sel.observe(
        1, {(2, "square"): [0.2, 0.4], (2, "round"): [0.9], (3, "square"): [0.4], (3, "round"): [0.1, 0.3]}, snap
    )
    # n=3: square 0.4/0.8 = 0.5, round 0.2/0.4 = 0.5 -> 0.5; n=2 0.75 -> min 0.5
    assert r.score == pytest.approx(0.5)
    assert r.improved and r.best_iteration == 1


def test_no_score_until_every_group_has_an_episode_and_window_pools_iterations():
    sel = _selector(window=2)
    snap, calls = _snap(1.0)
    r = sel.observe(1, {(2, "square"): [0.5], (2, "round"): [1.0], (3, "square"): [0.8]}, snap)
    assert r.score is None and not r.improved and calls == [] and sel.best_state is None
    # The next iteration brings the missing group; the window pools both iterations.
    r = sel.observe(2, {(3, "round"): [0.2]}, snap)
    assert r.score == pytest.approx(min((1.0 + 1.0) / 2, (1.0 + 0.5) / 2))
    # The next iteration pushes the first record out of the window: (2, *) and (3, square)
    # have no episode in it any more.
    r = sel.observe(3, {(3, "round"): [0.4]}, snap)
    assert r.score is None and r.best_iteration == 2 and len(calls) == 1


def test_snapshot_is_kept_only_when_the_score_improves():
    sel = _selector(window=1)
    full = {(2, "square"): [0.5], (2, "round"): [1.0], (3, "square"): [0.8], (3, "round"): [0.4]}
    worse = {k: [v[0] / 2] for k, v in full.items()}
    s1, c1 = _snap(1.0)
    s2, c2 = _snap(2.0)
    s3, c3 = _snap(3.0)
    assert sel.observe(1, worse, s1).improved
    assert sel.observe(2, full, s2).improved
    r = sel.observe(3, worse, s3)
    assert not r.improved and c3 == [] and r.best_iteration == 2 and r.best_score == pytest.approx(1.0)
    assert float(sel.best_state["w"]) == 2.0
    m = sel.metrics(r)
    assert m["selection/score"] == pytest.approx(0.5) and m["selection/best_iteration"] == 2.0


def test_state_round_trip_and_window_mismatch():
    sel = _selector(window=2)
    snap, _ = _snap(1.5)
    sel.observe(1, {k: [0.3] for k in BEST}, snap)
    other = _selector(window=2)
    other.load_state_dict(sel.state_dict())
    assert other.best_score == sel.best_score and float(other.best_state["w"]) == 1.5
    assert other.score() == sel.score()
    with pytest.raises(ValueError, match="select_best_window"):
        _selector(window=3).load_state_dict(sel.state_dict())


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="select_best_window"):
        BestPolicySelector(0, list(BEST), lambda n, t: 1.0)
    with pytest.raises(ValueError, match="best achievable"):
        BestPolicySelector(1, [(2, "square")], lambda n, t: 0.0)
