"""Batch assembly of the services (services/update/assembler.py): dedup, staleness,
readiness over registered actors, and the dead-actor deadline. Pure logic, explicit clock."""

from __future__ import annotations

import pytest

from services.update.assembler import (
    ACCEPTED,
    AHEAD,
    DUPLICATE,
    FUTURE,
    OVERFLOW,
    STALE,
    UNKNOWN_ACTORS,
    BatchAssembler,
)
from services.wire.codec import ChunkKey


def key(actor, group, version, seq=0):
    return ChunkKey(actor, group, version, seq)


def two_actors(**kw) -> BatchAssembler[object]:
    a: BatchAssembler[object] = BatchAssembler(expected_actors=2, actor_timeout_s=10.0, **kw)
    a.register("a0", 0, ["n1", "n2"], now=0.0)
    a.register("a1", 0, ["n2", "n4"], now=0.0)
    return a


def test_ready_only_when_every_registered_group_arrived():
    a = two_actors()
    assert a.offer(key("a0", "n1", 0), "x", now=1.0) == ACCEPTED
    assert a.offer(key("a0", "n2", 0), "y", now=1.0) == ACCEPTED
    assert not a.ready(now=2.0)
    assert a.offer(key("a1", "n4", 0), "z", now=1.0) == ACCEPTED
    assert not a.ready(now=2.0)
    assert a.offer(key("a1", "n2", 0), "w", now=2.0) == ACCEPTED
    assert a.ready(now=2.0)
    b = a.take(now=3.0)
    assert b.round == 0 and b.items == ["x", "y", "w", "z"]  # sorted by actor, then registered group order
    assert b.timed_out_actors == [] and b.wait_s == pytest.approx(2.0)
    assert a.current == 1 and a.buffered == 0


def test_waits_for_expected_actors_before_first_update():
    a = BatchAssembler(expected_actors=2, actor_timeout_s=10.0)
    a.register("a0", 0, ["g"], now=0.0)
    a.offer(key("a0", "g", 0), 1, now=0.0)
    assert not a.ready(now=1.0)  # a1 has not registered yet


def test_duplicates_stale_and_future():
    a = two_actors(max_buffered_per_group=2)
    assert a.offer(key("a0", "n1", 0), 1, now=0.0) == ACCEPTED
    assert a.offer(key("a0", "n1", 0), 1, now=0.0) == DUPLICATE  # re-sent by a restarted actor
    assert a.offer(key("a0", "n1", 0, seq=1), 1, now=0.0) == ACCEPTED
    assert a.offer(key("a0", "n1", 1), 1, now=0.0) == FUTURE
    for k in [("a0", "n2"), ("a1", "n2"), ("a1", "n4")]:
        a.offer(key(*k, 0), 1, now=0.0)
    b = a.take(now=0.0)
    assert len(b.items) == 4  # one chunk per (actor, group) per update ...
    assert b.dropped_stale == 1 and a.buffered == 0  # ... the extra v0 chunk is too old for round 1
    assert a.offer(key("a1", "n4", 0), 1, now=0.0) == STALE  # lag 1 > max_policy_lag 0


def test_policy_lag_window():
    a = BatchAssembler(max_policy_lag=1, expected_actors=1, actor_timeout_s=10.0, start_round=5)
    a.register("a0", 0, ["g"], now=0.0)
    assert a.offer(key("a0", "g", 4), 1, now=0.0) == ACCEPTED
    assert a.offer(key("a0", "g", 3), 1, now=0.0) == STALE


def test_discriminator_buffers_future_rounds():
    a = BatchAssembler(expected_actors=1, actor_timeout_s=10.0, accept_future=True)
    a.register("a0", 0, ["g"], now=0.0)
    assert a.offer(key("a0", "g", 1), "r1", now=0.0) == ACCEPTED
    assert not a.ready(now=0.0)  # round 0 missing
    a.offer(key("a0", "g", 0), "r0", now=0.0)
    assert a.take(now=0.0).items == ["r0"]
    assert a.ready(now=0.0) and a.take(now=0.0).items == ["r1"]


def test_dead_actor_is_deregistered_after_timeout():
    a = two_actors()
    a.offer(key("a0", "n1", 0), 1, now=0.0)
    a.offer(key("a0", "n2", 0), 1, now=0.0)
    a.offer(key("a1", "n2", 0), 1, now=0.0)  # a1 dies before sending n4
    assert not a.ready(now=9.9)
    assert a.ready(now=10.0)
    b = a.take(now=10.0)
    assert b.timed_out_actors == ["a1"] and len(b.items) == 3
    assert a.registered_actors == 1 and a.timed_out_total == 1
    # The restarted a1 registers again and is expected in the next round.
    a.register("a1", 1, ["n2", "n4"], now=11.0)
    a.offer(key("a0", "n1", 1), 1, now=11.0)
    a.offer(key("a0", "n2", 1), 1, now=11.0)
    assert not a.ready(now=12.0)


def test_actor_lost_for_good_costs_one_deadline():
    a = two_actors()
    for g in ("n1", "n2"):
        a.offer(key("a0", g, 0), 1, now=0.0)
    a.offer(key("a1", "n2", 0), 1, now=0.0)
    assert a.take(now=10.0).timed_out_actors == ["a1"]
    for g in ("n1", "n2"):  # a1 never comes back: the next round needs only a0
        a.offer(key("a0", g, 1), 1, now=11.0)
    assert a.ready(now=11.0)


def test_validation_of_arguments():
    with pytest.raises(ValueError, match="max_policy_lag"):
        BatchAssembler(max_policy_lag=-1)
    with pytest.raises(ValueError, match="actor_timeout_s"):
        BatchAssembler(actor_timeout_s=0)
    with pytest.raises(ValueError, match="non-empty"):
        BatchAssembler().register("a", 0, [])


def test_actor_running_ahead_gives_one_chunk_per_group_per_update():
    a = BatchAssembler(max_policy_lag=1, expected_actors=2, actor_timeout_s=10.0)
    a.register("fast", 0, ["g"], now=0.0)
    a.register("slow", 0, ["g"], now=0.0)
    a.offer(key("fast", "g", 0, seq=0), "f0", now=0.0)
    a.offer(key("fast", "g", 0, seq=1), "f1", now=0.0)  # second rollout with v0 (lag 1 allows it)
    a.offer(key("slow", "g", 0), "s0", now=0.0)
    b = a.take(now=0.0)
    assert b.items == ["f0", "s0"] and a.buffered == 1  # f1 waits for the next update
    a.offer(key("slow", "g", 1), "s1", now=1.0)
    b = a.take(now=1.0)
    assert b.items == ["f1", "s1"] and b.dropped_stale == 0
    # Buffered chunks that fall out of the lag window are dropped at take time and reported.
    a.offer(key("fast", "g", 2, seq=0), "f2", now=2.0)
    a.offer(key("fast", "g", 1, seq=5), "old", now=2.0)
    a.offer(key("slow", "g", 2), "s2", now=2.0)
    b = a.take(now=2.0)
    assert b.items == ["old", "s2"] and b.dropped_stale == 0 and a.buffered == 1
    a.offer(key("fast", "g", 2, seq=1), "f2b", now=3.0)
    a.offer(key("slow", "g", 3), "s3", now=3.0)
    b = a.take(now=3.0)
    assert b.items == ["f2", "s3"]
    assert b.dropped_stale == 1 and a.buffered == 0  # f2b (v2) is 2 behind round 4


def test_buffer_per_group_is_capped():
    """max_policy_lag + 1 chunks per (actor, group) (+ max_future_rounds for the
    discriminator): new sequence numbers or rounds beyond are OVERFLOW, whatever arrives."""
    a = BatchAssembler(max_policy_lag=1, expected_actors=1, actor_timeout_s=10.0)
    a.register("a0", 0, ["g"], now=0.0)
    assert [a.offer(key("a0", "g", 0, seq=s), s, now=0.0) for s in range(5)] == [ACCEPTED] * 2 + [OVERFLOW] * 3
    assert a.buffered == 2
    a.take(now=0.0)  # one per group taken: room for one more
    assert a.offer(key("a0", "g", 1), 9, now=0.0) == ACCEPTED
    assert a.offer(key("a0", "g", 1, seq=1), 9, now=0.0) == OVERFLOW
    d = BatchAssembler(expected_actors=1, actor_timeout_s=10.0, accept_future=True, max_future_rounds=3)
    d.register("a0", 0, ["g"], now=0.0)
    assert d.offer(key("a0", "g", 4), 1, now=0.0) == AHEAD  # 4 rounds ahead > 3: back-pressure, not buffered
    assert [d.offer(key("a0", "g", r), r, now=0.0) for r in range(4)] == [ACCEPTED] * 4
    assert d.offer(key("a0", "g", 0, seq=1), 1, now=0.0) == OVERFLOW  # 1 + 3 buffered already


def test_registration_that_never_delivers_holds_no_round():
    """A caller that registers and sends nothing is awaited by no round (docs/reliability.md
    "No single caller stalls a run"), before and after the first update."""
    a = BatchAssembler(expected_actors=1, actor_timeout_s=1000.0)
    a.register("fake-before", 0, ["g"], now=0.0)
    a.register("a0", 0, ["g"], now=0.0)
    a.offer(key("a0", "g", 0), "x", now=1.0)
    assert a.ready(now=1.0)  # not after 1000 s: the fake is not counted
    b = a.take(now=1.0)
    assert b.items == ["x"] and b.timed_out_actors == []
    a.register("fake-after", 0, ["g", "h"], now=2.0)
    a.offer(key("a0", "g", 1), "y", now=2.0)
    assert a.ready(now=2.0) and a.take(now=2.0).timed_out_actors == []
    assert a.registered_actors == 3 and a.counted_actors == 1 and a.timed_out_total == 0


def test_first_update_waits_for_expected_actors_that_delivered():
    a = BatchAssembler(expected_actors=2, actor_timeout_s=10.0)
    for name in ("a0", "a1", "fake"):
        a.register(name, 0, ["g"], now=0.0)
    a.offer(key("a0", "g", 0), 1, now=0.0)
    assert not a.ready(now=1.0)  # two registered besides a0, but only a0 delivered
    a.offer(key("a1", "g", 0), 2, now=1.0)
    assert a.ready(now=1.0) and a.take(now=1.0).items == [1, 2]


def test_late_first_chunk_counts_even_when_stale():
    """An actor whose first chunk misses its round (STALE) is awaited from the next round on:
    it must not lose every race against the actors counted before it."""
    a = BatchAssembler(expected_actors=1, actor_timeout_s=10.0)
    a.register("a0", 0, ["g"], now=0.0)
    a.register("late", 0, ["g"], now=0.0)
    a.offer(key("a0", "g", 0), 1, now=0.0)
    a.take(now=0.0)
    assert a.offer(key("late", "g", 0), 1, now=1.0) == STALE
    a.offer(key("a0", "g", 1), 1, now=1.0)
    assert not a.ready(now=1.0)  # round 1 waits for `late` now
    a.offer(key("late", "g", 1), 2, now=2.0)
    assert a.ready(now=2.0)


def test_idle_registration_evicted_first():
    a = BatchAssembler(expected_actors=1, actor_timeout_s=10.0)
    a.register("a0", 0, ["g"], now=0.0)
    a.offer(key("a0", "g", 0), 1, now=0.0)
    a.register("idle-old", 0, ["g"], now=1.0)
    a.register("idle-new", 0, ["g"], now=2.0)
    assert a.evict_idle() == "idle-old" and a.evict_idle() == "idle-new"
    assert a.evict_idle() is None  # a0 delivered: never evicted
    assert a.registered_actors == 1 and a.evicted_total == 2


def test_discriminator_skips_a_round_nobody_sent_after_the_deadline():
    """Every round has a bound: a round no chunk arrived for cannot hold the discriminator (and
    with it the actors it holds back with AHEAD) for ever."""
    d = BatchAssembler(expected_actors=1, actor_timeout_s=10.0, accept_future=True, max_future_rounds=3)
    d.register("a0", 0, ["g"], now=0.0)
    assert d.offer(key("a0", "g", 2), "r2", now=0.0) == ACCEPTED  # rounds 0 and 1 never come
    assert not d.ready(now=9.0)
    assert d.ready(now=10.0) and d.skipped_rounds_total == 2
    b = d.take(now=10.0)
    assert b.round == 2 and b.items == ["r2"] and d.current == 3


def test_round_state_names_the_owed_groups_per_actor():
    """Issue 38: a stalled round tells whom it waits for (built on request only)."""
    a = two_actors()
    a.register("idle", 0, ["n9"], now=0.0)  # registered, never delivered: awaited by no round
    state = a.round_state(now=5.0)
    assert state.round == 0 and state.counted == 0 and state.expected_actors == 2 and state.oldest_wait_s == -1.0
    assert state.waits_for() == []  # nobody delivered: the first update waits for 2 actors
    assert "round 0 waits for 2 more actors to deliver (first update)" in state.describe()
    assert "no chunk of the round has arrived" in state.describe()
    # a cluster service before the launcher's count (restarted mid-run, too): no made-up number
    waiting = BatchAssembler(expected_actors=UNKNOWN_ACTORS, actor_timeout_s=10.0).round_state(now=0.0)
    assert "round 0 waits for the launcher's count of actors before its first update (0 counted so far)" in (
        waiting.describe()
    )
    a.offer(key("a0", "n1", 0), "x", now=1.0)
    a.offer(key("a0", "n2", 0), "y", now=1.0)
    a.offer(key("a1", "n4", 0), "z", now=2.0)
    state = a.round_state(now=7.0)
    assert [(o.actor_id, o.counted, o.owed_groups, o.buffered) for o in state.actors] == [
        ("a0", True, (), 2),
        ("a1", True, ("n2",), 1),
        ("idle", False, ("n9",), 0),
    ]
    assert [o.actor_id for o in state.waits_for()] == ["a1"]
    assert state.describe() == (
        "round 0 waits for 1 of 2 counted actors: a1 (owes n2; buffered 1); registered, not delivered "
        "(not awaited): idle; its oldest chunk waited 6 s of actor_timeout_s 10"
    )
    a.offer(key("a1", "n2", 0), "w", now=7.0)
    a.take(now=8.0)
    state = a.round_state(now=9.0)  # round 1: every counted group owes it a chunk again
    assert state.round == 1 and state.expected_actors == 0
    assert [o.owed_groups for o in state.waits_for()] == [("n1", "n2"), ("n2", "n4")]
