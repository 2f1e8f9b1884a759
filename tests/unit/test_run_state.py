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
