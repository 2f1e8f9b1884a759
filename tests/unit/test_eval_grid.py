"""The paper's evaluation grid and reported figures (spec 12), the shard plan and its exact
merge, and the bootstrap interval of means (teamhoi.evaluation.grid / shards / runner)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from teamhoi.evaluation import grid as G
from teamhoi.evaluation.runner import EpisodeResult, mean_interval
from teamhoi.evaluation.shards import ShardResult, merge, plan_shards, shard_seed
from teamhoi.sim.tables import list_tables
from teamhoi.task.metrics import EpisodeMetrics


def test_paper_grid_has_every_cell_of_tables_1_3_4_once():
    cells = G.paper_cells([1, 3, 4])
    keys = [c.key for c in cells]
    assert len(keys) == len(set(keys)) == 72  # normal 3x7 + heavy 3x7 + small 3x4 + large 3x6
    assert set(c.table for c in cells) <= set(list_tables())  # every asset exists
    assert "large_round:16" in keys and "small_square:8" in keys and "heavy_rectangle:5" in keys
    assert "small_round:16" not in keys  # Table 4 goes to 16 agents only on the large tables
    t1 = G.paper_cells([1])
    assert sorted({c.team_size for c in t1}) == [2, 4, 8] and len(t1) == 18
    assert set(t1) <= set(G.paper_cells([3]))  # Table 1's cells are Table 3's: evaluated once


def test_reported_figures_are_the_spec_12_numbers():
    assert G.reported(1, "TeamHOI", "normal", 8) == {
        "success_rate": 97.5,
        "distance": 0.18,
        "coop_ratio": 90.1,
        "mean_abs_jerk": 34.2,
    }
    assert G.reported(1, "TeamHOI", "heavy", 4) == {"success_rate": 3.5, "distance": 4.78}
    assert G.reported(1, "CooHOI*-8", "normal", 2) == {"success_rate": 29.4, "distance": 3.60}
    assert G.reported(3, "TeamHOI", "normal", 7) == {"success_rate": 98.6}
    assert G.reported(4, "TeamHOI", "large", 16) == {"success_rate": 74.5, "coop_ratio": 15.1}
    assert G.reported(3, "TeamHOI", "heavy", 2) == {}  # not reported: absent, never guessed
    assert len(G.reported_figures()) == 36  # Table 1: 14, Table 3: 12, Table 4: 10
    assert "Table" in G.paper_source()


def test_cell_patterns_and_paper_table_numbers():
    cells = G.paper_cells([1, 3, 4])
    got = G.select_cells(cells, ["large_*:16", "square:2"])
    assert [c.key for c in got] == ["square:2", "large_square:16", "large_rectangle:16", "large_round:16"]
    assert G.parse_paper_tables("4,1") == [1, 4]
    with pytest.raises(ValueError, match=r"--paper-tables must be a comma list of \[1, 3, 4\]"):
        G.parse_paper_tables("2")


def test_shards_depend_only_on_seed_cell_and_index():
    cells = [G.Cell("square", 2), G.Cell("large_round", 16)]
    plan = plan_shards(2, cells, episodes=10, shard_episodes=4, seed=7, record={cells[0]: 5})
    assert [(s.policy, s.cell.key, s.first_episode, s.episodes) for s in plan[:3]] == [
        (0, "square:2", 0, 4),
        (0, "square:2", 4, 4),
        (0, "square:2", 8, 2),
    ]
    assert [s.record for s in plan if s.policy == 0 and s.cell == cells[0]] == [4, 1, 0]
    assert all(s.record == 0 for s in plan if s.policy == 1)  # only the evaluated policy is recorded
    # the same episodes for every policy (paired comparison), different ones across cells / shards
    seeds = {(s.cell, s.index): s.seed for s in plan if s.policy == 0}
    assert all(seeds[(s.cell, s.index)] == s.seed for s in plan if s.policy == 1)
    assert len(set(seeds.values())) == len(seeds)
    assert shard_seed(7, cells[0], 1) == plan[1].seed == shard_seed(7, G.Cell("square", 2), 1)
    assert shard_seed(8, cells[0], 1) != plan[1].seed


def _result(shard, k0=0):
    eps = [
        EpisodeResult(
            EpisodeMetrics(
                env_index=i,
                team_size=shard.cell.team_size,
                table=shard.cell.table,
                length=10 + k0 + i,
                success=bool(i % 2),
                distance=float(i),
                coop_ratio=0.5,
                mean_abs_jerk=1.0,
                return_mean=0.0,
            ),
            0,
        )
        for i in range(shard.episodes)
    ]
    return ShardResult(shard, eps, worker="w")


def test_merge_is_exact_and_rejects_missing_duplicate_or_unplanned_shards():
    cells = [G.Cell("square", 2), G.Cell("round", 3)]
    plan = plan_shards(1, cells, episodes=5, shard_episodes=2)
    results = [_result(s) for s in plan]
    a = merge(plan, results)
    b = merge(plan, list(reversed(results)))  # arrival order does not matter
    for key in a:
        assert [r.metrics for r in a[key].episodes] == [r.metrics for r in b[key].episodes]
        assert len(a[key].episodes) == 5
    with pytest.raises(ValueError, match="missing"):
        merge(plan, results[1:])
    with pytest.raises(ValueError, match="came back twice"):
        merge(plan, results + results[:1])
    stray = plan_shards(1, [G.Cell("square", 4)], episodes=2)[0]
    with pytest.raises(ValueError, match="not planned"):
        merge(plan, results + [_result(stray)])
    short = ShardResult(plan[0], _result(plan[0]).episodes[:1])
    with pytest.raises(ValueError, match="has 1 episodes, planned 2"):
        merge(plan, [short] + results[1:])
    # a cell the policy cannot run: recorded as such, no episodes
    err = [ShardResult(s, [], error="too many agents") if s.cell == cells[1] else _result(s) for s in plan]
    m = merge(plan, err)
    assert m[(0, cells[1])].error == "too many agents" and not m[(0, cells[1])].episodes
    assert len(m[(0, cells[0])].episodes) == 5


def test_mean_interval_is_a_percentile_bootstrap_inside_the_quantitys_range():
    """d, |J| >= 0 and t_coop in [0, 1]: the interval of a skewed small sample stays inside,
    where the Student-t interval went below zero (issue 37: `6.33 [-10.74, 23.40]`)."""
    x = [0.03, 0.03, 0.05, 25.0, float("nan")]
    v = np.array(x[:4])
    t_lo, _ = stats.t.interval(0.95, len(v) - 1, loc=v.mean(), scale=stats.sem(v))
    assert t_lo < 0  # the old interval of this sample
    lo, hi = mean_interval(x)
    assert v.min() <= lo < v.mean() < hi <= v.max()
    # the bootstrap percentiles, computed here the plain way
    rng = np.random.default_rng(0)
    means = np.sort(v)[rng.integers(0, 4, size=(2000, 4))].mean(axis=1)
    assert [lo, hi] == pytest.approx(list(np.percentile(means, [2.5, 97.5])))
    assert mean_interval(x[::-1]) == [lo, hi]  # order does not matter (Ray shards arrive in any order)
    ratios = np.random.default_rng(3).beta(0.3, 0.3, size=7)  # t_coop-like: piled at 0 and 1
    lo, hi = mean_interval(list(ratios))
    assert 0.0 <= ratios.min() <= lo <= hi <= ratios.max() <= 1.0
    big = np.random.default_rng(4).normal(5.0, 1.0, size=5000)  # large n: close to the normal interval
    lo, hi = mean_interval(list(big))
    half = 1.96 * big.std(ddof=1) / np.sqrt(big.size)
    assert lo == pytest.approx(big.mean() - half, abs=0.2 * half) and hi == pytest.approx(
        big.mean() + half, abs=0.2 * half
    )
    assert all(math.isnan(t) for t in mean_interval([3.0]))
    assert mean_interval([2.0, 2.0]) == [2.0, 2.0]
