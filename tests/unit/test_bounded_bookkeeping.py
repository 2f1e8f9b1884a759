"""Bookkeeping that must stay bounded over a run of any length and any number of actors
(issue 36): update statistics, the assembler's tables, an actor's sequence map, the
periodic plot's points, and the actor cap sized from the run."""

from __future__ import annotations

import pytest

from services.actor.worker import ChunkSequences
from services.update.assembler import ACCEPTED, DUPLICATE, BatchAssembler
from services.update.chunk_service import STATS_KEPT, StatsHistory
from services.wire.codec import ChunkKey
from services.wire.limits import InputLimits


def test_stats_history_keeps_the_newest_and_indexes_by_update():
    h = StatsHistory()
    for i in range(10 * STATS_KEPT):
        h.append({"service/update": float(i + 1)})
    assert len(h) == 10 * STATS_KEPT and h.first_kept == 9 * STATS_KEPT
    assert len(list(h)) == STATS_KEPT  # memory: the newest STATS_KEPT only
    assert h[-1]["service/update"] == 10 * STATS_KEPT and h[len(h) - 1] is h[-1]
    assert [x["service/update"] for x in h[len(h) - 3 :]] == [len(h) - 2, len(h) - 1, len(h)]
    with pytest.raises(IndexError):
        h[0]
    h.truncate(len(h) - 10)  # a service resumed 10 updates back redoes them
    assert len(h) == 10 * STATS_KEPT - 10 and h[-1]["service/update"] == len(h)
    with pytest.raises(ValueError):
        StatsHistory(0)


def test_assembler_tables_stay_bounded_over_many_rounds_of_many_actors():
    actors, rounds = 2048, 6
    a = BatchAssembler(expected_actors=actors, actor_timeout_s=1e6)
    for i in range(actors):
        a.register(f"a{i}", 0, ["g0", "g1"], now=0.0)
    for r in range(rounds):
        for i in range(actors):
            for g in ("g0", "g1"):
                assert a.offer(ChunkKey(f"a{i}", g, r, 0), None, now=float(r)) == ACCEPTED
                # ready exactly when the last owed (actor, group) delivered: the O(1) count
                assert a.ready(now=float(r)) == (i == actors - 1 and g == "g1")
        batch = a.take(now=float(r))
        assert len(batch.items) == 2 * actors and not batch.timed_out_actors
        assert a.buffered == 0 and len(a._seen) == 0 and len(a._per_group) == 0 and len(a._have) == 0
        assert a._owed == 2 * actors and a.counted_actors == actors
    assert len(a._delivered) == actors


def test_assembler_owed_count_follows_deregistration_and_re_registration():
    a = BatchAssembler(expected_actors=2, actor_timeout_s=10.0)
    a.register("x", 0, ["g"], now=0.0)
    a.register("y", 0, ["g", "h"], now=0.0)
    a.offer(ChunkKey("x", "g", 0, 0), None, now=0.0)
    a.offer(ChunkKey("y", "g", 0, 0), None, now=0.0)
    assert not a.ready(now=1.0) and a._owed == 1  # y/h owed
    a.register("y", 1, ["g"], now=1.0)  # y now has one group only, and it delivered it
    assert a._owed == 0 and a.ready(now=1.0)
    batch = a.take(now=1.0)
    assert len(batch.items) == 2
    a.offer(ChunkKey("x", "g", 1, 0), None, now=2.0)
    assert not a.ready(now=3.0) and a.ready(now=12.5)  # y owes round 1: the deadline
    assert a.take(now=12.5).timed_out_actors == ["y"] and a._owed == 1 and a.counted_actors == 1


def test_actor_sequence_map_is_pruned_to_the_current_versions():
    seqs = ChunkSequences()
    for version in range(10_000):
        for g in ("n2/square", "n8/round"):
            assert seqs.next(g, version) == 0  # the first chunk of each version
            seqs.sent(g, version)
        seqs.prune(version)
    assert len(seqs) == 2 and seqs.next("n2/square", 9999) == 1


def test_rewound_actor_is_not_a_duplicate_to_a_discriminator_that_kept_running():
    """A learner restarted from an older checkpoint takes the actor back to versions it sent
    before (their counts pruned); the discriminator service kept running, its dedup table
    holding what the actor sent then: the new timeline's chunks are ACCEPTED, while a
    restarted actor (a new incarnation) re-sending a version is still a DUPLICATE."""
    disc = BatchAssembler(expected_actors=1, actor_timeout_s=1e6, accept_future=True)
    disc.register("a", 0, ["g"], now=0.0)
    seqs = ChunkSequences()

    def send(version: int, sequences: ChunkSequences) -> str:
        out = disc.offer(ChunkKey("a", "g", version, sequences.next("g", version)), None, now=0.0)
        sequences.sent("g", version)
        sequences.prune(version)
        return out

    assert [send(v, seqs) for v in range(4)] == [ACCEPTED] * 4
    disc.take(now=0.0)  # the discriminator runs behind: round 0 done, versions 1..3 buffered
    assert disc.current == 1
    seqs.rewind()  # the learner went back to version 2 (its checkpoint)
    assert send(2, seqs) == ACCEPTED and send(3, seqs) == ACCEPTED
    seqs.rewind()  # and back again: a third timeline, past both earlier ones
    assert send(2, seqs) == ACCEPTED
    assert send(2, ChunkSequences()) == DUPLICATE  # a restarted actor's re-send


def test_actor_cap_sized_from_the_run_unless_set():
    assert InputLimits.from_env(environ={}).max_actors == InputLimits.max_actors
    assert InputLimits.from_env(environ={}, actors=4096).max_actors == 8192
    assert InputLimits.from_env(environ={}, actors=8).max_actors == InputLimits.max_actors
    assert InputLimits.from_env(environ={"TEAMHOI_MAX_ACTORS": "300"}, actors=4096).max_actors == 300


def test_periodic_plot_points_stay_bounded(tmp_path):
    from teamhoi.train.logging import PLOT_POINTS, TrainLogger

    logger = TrainLogger(tmp_path, total_iterations=3 * PLOT_POINTS, quiet=True, plot_every_s=1e9)
    try:
        for i in range(1, 3 * PLOT_POINTS + 1):
            logger.log_iteration({"iteration": i, "samples": 100 * i, "success_rate": 0.5, "other/x": 1.0})
        pts = logger._plot_points
        assert len(pts) <= 2 * PLOT_POINTS and pts[0]["iteration"] == 1 and pts[-1]["iteration"] == 3 * PLOT_POINTS
        assert "other/x" not in pts[-1] and pts[-1]["success_rate"] == 0.5
    finally:
        logger.close(plot=False)
