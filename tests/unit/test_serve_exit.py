"""services.run.serve: a service leaves its serve loop once it has trained the run's last round
and the launcher says the run is done, also when a restart made it skip a round (issue 38: a
chaos run's resumed discriminator ended at 299 of 300 updates and never exited)."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import pytest

from services.run import serve
from services.run.run_state import RunState
from services.update.chunk_service import trained_to_the_end
from services.weights.redis_server import RedisServer


def test_the_last_round_counts_as_the_end_whatever_the_update_count():
    assert trained_to_the_end(300, {"service/round": 299.0}, 300)
    assert trained_to_the_end(299, {"service/round": 299.0}, 300)  # one round skipped after a restart
    assert trained_to_the_end(300, {}, 300)
    assert not trained_to_the_end(299, {"service/round": 298.0}, 300)
    assert not trained_to_the_end(0, {}, 300)


def _serve_in_thread(svc, state) -> tuple[threading.Thread, list[int], threading.Event]:
    stop, out = threading.Event(), []
    cfg = SimpleNamespace(iterations=300, output_dir="runs/x")
    t = threading.Thread(
        target=lambda: out.append(serve._serve_until_done("discriminator", svc, cfg, state, stop, False)),
        daemon=True,
    )
    t.start()
    return t, out, stop


@pytest.mark.integration
def test_a_service_one_update_short_after_a_skipped_round_exits_when_the_run_is_done(monkeypatch):
    monkeypatch.setattr(serve, "DONE_GRACE_S", 0.0)
    server = RedisServer().start()
    try:
        launcher = RunState(server.url, "se")
        launcher.reset()

        def service(updates: int, last_round: float):
            return SimpleNamespace(
                counters=SimpleNamespace(updates=updates),
                last_stats={"service/round": last_round},
                failed=None,
                assembler=SimpleNamespace(expected_actors=2),
            )

        short = _serve_in_thread(service(299, 299.0), RunState(server.url, "se"))
        behind = _serve_in_thread(service(299, 298.0), RunState(server.url, "se"))
        launcher.mark_done()
        short[0].join(timeout=15)
        assert short[1] == [0], "trained the last round, run done: the serve loop must end"
        time.sleep(1.5)
        assert behind[0].is_alive(), "a round short of the end: it keeps serving (the round may still come)"
        behind[2].set()
        behind[0].join(timeout=15)
        assert behind[1] == [0]
    finally:
        server.stop()
