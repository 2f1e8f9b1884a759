"""Best achievable formation reward per table and team size (teamhoi.task.formation_best)."""

from __future__ import annotations

import pytest

from teamhoi.task.formation_best import best_even_formation, best_formation, best_rotation_blind_formation

TABLES = {"square": ("box", (1.6, 1.6)), "rectangle": ("box", (2.0, 1.2)), "round": ("round", (2.0, 2.0))}

# Figures the learning benchmark uses (issue #2). Round n = 5 is 0.969 here: the exhaustive
# optimum (all 5.9 M placements up to symmetry, checked once) is an UNEVEN placement
# (0, 14, 27, 37, 50); 0.955 is the best evenly spaced one (tested below).
EXPECTED = {
    "square": {2: 0.719, 3: 0.905, 4: 1.0, 5: 1.0, 6: 1.0, 7: 1.0, 8: 1.0},
    "rectangle": {2: 0.751, 3: 0.896, 4: 1.0, 5: 1.0, 6: 1.0, 7: 1.0, 8: 1.0},
    "round": {2: 0.700, 3: 0.780, 4: 1.0, 5: 0.969, 6: 0.989, 8: 1.0},
}


@pytest.mark.parametrize("table,n", [(t, n) for t, row in EXPECTED.items() for n in row], ids=lambda v: str(v))
def test_best_formation_figures(table, n):
    kind, size = TABLES[table]
    best = best_formation(kind, size, n)
    assert best.value == pytest.approx(EXPECTED[table][n], abs=0.005)
    assert len(set(best.indices)) == n


def test_evenly_spaced_round_five_and_exhaustive_flag():
    assert best_even_formation("round", (2.0, 2.0), 5).value == pytest.approx(0.955, abs=0.001)
    assert best_formation("box", (1.6, 1.6), 2).exhaustive
    assert best_formation("box", (1.6, 1.6), 1).value == 1.0
    with pytest.raises(ValueError, match="team size"):
        best_formation("round", (2.0, 2.0), 0)


def test_rotation_blind_bound_on_the_round_table():
    """A policy that cannot see a round table's yaw (spec 4's observations, were they all in
    the heading frame) can expect at most the mean over rotations of its best relative
    placement: opposite agents for n = 2 (0.560, 80% of the 0.700 optimum, which needs the
    pair on one of the table's axes)."""
    two = best_rotation_blind_formation("round", (2.0, 2.0), 2)
    assert two.indices == (0, 32)
    assert two.value == pytest.approx(0.560, abs=0.002)
    assert two.value < best_formation("round", (2.0, 2.0), 2).value
    three = best_rotation_blind_formation("round", (2.0, 2.0), 3)
    assert three.value == pytest.approx(0.767, abs=0.002) and three.value <= 0.780
    with pytest.raises(ValueError, match="round"):
        best_rotation_blind_formation("box", (1.6, 1.6), 2)
