"""services.run.run_state: the services' polled reads survive a Redis outage (issue 38 chaos:
a SIGKILLed Redis ended the learner through `num_actors` in its serve loop)."""

from __future__ import annotations

import pytest

from services.run.run_state import RunState
from services.weights.redis_server import RedisServer


@pytest.mark.integration
def test_polled_reads_answer_unknown_while_redis_is_down_and_the_values_after():
    server = RedisServer().start()
    try:
        url, port = server.url, server.port
        writer, reader = RunState(url, "rs"), RunState(url, "rs")
        writer.reset()
        assert reader.num_actors() is None and reader.done() is False
        server.stop()
        assert reader.num_actors() is None  # unreachable: not known yet, no exception
        assert reader.done() is False
        server.port = port
        server.start()  # same port and password: the same URL
        writer.publish_num_actors(7)
        writer.mark_done()
        assert reader.num_actors() == 7 and reader.done() is True
    finally:
        server.stop()


@pytest.mark.integration
def test_the_launcher_writes_the_count_again_after_redis_lost_it():
    """A compose Redis keeps nothing on disk: after its restart the count is gone, and a
    service restarted later would hold its first update for good (compose-check --chaos)."""
    from services.run.run_state import ActorCountKeeper

    server = RedisServer().start()
    try:
        url, port = server.url, server.port
        launcher, service = RunState(url, "rk"), RunState(url, "rk")
        launcher.publish_num_actors(3)
        keeper = ActorCountKeeper(launcher, 3, period_s=2.0)
        keeper.tick(now=0.0)
        assert keeper.rewrites == 0 and service.num_actors() == 3  # present: left alone
        server.stop()
        keeper.tick(now=2.0)  # unreachable: nothing written, no exception
        server.port = port
        server.start()  # an empty Redis on the same URL
        assert service.num_actors() is None
        keeper.tick(now=3.0)  # within its period: not asked yet
        assert service.num_actors() is None
        keeper.tick(now=4.0)
        assert keeper.rewrites == 1 and service.num_actors() == 3
        keeper.tick(now=6.0)
        assert keeper.rewrites == 1
    finally:
        server.stop()
