"""The straggler cut-off (issue 36): a round closes once `round_quorum` of the counted
(actor, env group) chunks arrived or `straggler_deadline_s` passed; the stragglers stay
registered, their late chunks go into the next round under max_policy_lag 1, and one that
keeps owing for actor_timeout_s is deregistered as at the deadline."""

from __future__ import annotations

import pytest

from services.update.assembler import ACCEPTED, STALE, BatchAssembler
from services.wire.codec import ChunkKey
from teamhoi.config import ConfigError, load_config

ACTORS = ("a", "b", "c", "d")


def _assembler(**kw) -> BatchAssembler:
    a: BatchAssembler = BatchAssembler(expected_actors=len(ACTORS), actor_timeout_s=100.0, **kw)
    for x in ACTORS:
        a.register(x, 0, ["g"], now=0.0)
    for x in ACTORS:  # round 0: everyone
        assert a.offer(ChunkKey(x, "g", 0, 0), x, now=0.0) == ACCEPTED
    assert a.ready(now=0.0)
    assert a.take(now=0.0).stragglers == 0
    return a


def test_quorum_closes_the_round_and_the_late_chunk_joins_the_next():
    a = _assembler(max_policy_lag=1, round_quorum=0.75)
    for x in ACTORS[:2]:
        a.offer(ChunkKey(x, "g", 1, 0), x, now=1.0)
    assert not a.ready(now=1.0)  # 2 of 4 < 0.75
    a.offer(ChunkKey("c", "g", 1, 0), "c", now=1.0)
    assert a.ready(now=1.0)  # 3 of 4: at once, long before any deadline
    batch = a.take(now=1.0)
    assert sorted(batch.items) == ["a", "b", "c"] and batch.stragglers == 1 and not batch.timed_out_actors
    assert a.is_counted("d")  # slow, not gone
    # d's round-1 chunk arrives during round 2: within lag 1, it is d's share of round 2.
    assert a.offer(ChunkKey("d", "g", 1, 0), "d", now=2.0) == ACCEPTED
    for x in ACTORS[:3]:
        a.offer(ChunkKey(x, "g", 2, 0), x, now=2.0)
    assert a.ready(now=2.0)
    batch = a.take(now=2.0)
    assert sorted(batch.items) == ["a", "b", "c", "d"] and batch.stragglers == 0


def test_without_cut_off_a_round_waits_for_every_actor():
    a = _assembler(max_policy_lag=1)
    for x in ACTORS[:3]:
        a.offer(ChunkKey(x, "g", 1, 0), x, now=1.0)
    assert not a.ready(now=50.0) and a.ready(now=101.0)  # the actor deadline only
    batch = a.take(now=101.0)
    assert batch.timed_out_actors == ["d"] and batch.stragglers == 0 and not a.is_registered("d")


def test_straggler_deadline_closes_the_round_by_time():
    a = _assembler(max_policy_lag=1, straggler_deadline_s=5.0)
    for x in ACTORS[:2]:
        a.offer(ChunkKey(x, "g", 1, 0), x, now=1.0)
    assert not a.ready(now=5.9) and a.ready(now=6.0)
    batch = a.take(now=6.0)
    assert batch.stragglers == 2 and not batch.timed_out_actors and a.is_counted("c") and a.is_counted("d")


def test_a_straggler_owing_for_actor_timeout_is_deregistered():
    a = _assembler(max_policy_lag=1, round_quorum=0.75)
    r, t = 1, 1.0
    while a.is_registered("d"):
        for x in ACTORS[:3]:
            a.offer(ChunkKey(x, "g", r, 0), x, now=t)
        assert a.ready(now=t)
        batch = a.take(now=t)
        assert ("d" in batch.timed_out_actors) == (t - 1.0 >= 100.0)
        r, t = r + 1, t + 10.0
    assert t > 100.0 and a.counted_actors == 3


def test_a_late_chunk_is_stale_under_lag_0():
    a = _assembler(max_policy_lag=0, round_quorum=0.75)
    for x in ACTORS[:3]:
        a.offer(ChunkKey(x, "g", 1, 0), x, now=1.0)
    assert a.take(now=1.0).stragglers == 1
    assert a.offer(ChunkKey("d", "g", 1, 0), "d", now=2.0) == STALE


def test_cut_off_config_is_checked():
    cfg = load_config("mover_formation", overrides=["round_quorum=0.95", "straggler_deadline_s=30", "max_policy_lag=1"])
    assert (cfg.round_quorum, cfg.straggler_deadline_s) == (0.95, 30.0)
    with pytest.raises(ConfigError, match=r"round_quorum: 0.0 is out of range; allowed range \[0.01, 1.0\]"):
        load_config("mover_formation", overrides=["round_quorum=0"])
    with pytest.raises(ConfigError, match=r"straggler_deadline_s: -1.0 is out of range"):
        load_config("mover_formation", overrides=["straggler_deadline_s=-1"])
    with pytest.raises(ValueError, match="round_quorum: 1.5 is out of range"):
        BatchAssembler(round_quorum=1.5)
