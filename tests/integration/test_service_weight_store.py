"""Redis weight store against a real redis-server: versioned keys, JSON header with
sha256, pub/sub announcement, pruning to the newest K, corruption detection."""

from __future__ import annotations

import json
import threading
import time

import pytest
import redis
import torch

from services.weights.redis_server import RedisServer
from services.weights.weight_store import WeightCorrupt, WeightNotFound, WeightStore

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def server():
    with RedisServer() as r:
        yield r


def test_redis_server_is_private_and_not_persistent(server):
    c = redis.Redis.from_url(server.url)
    assert server.port != 6379
    assert c.config_get("save")["save"] == "" and c.config_get("appendonly")["appendonly"] == "no"


def test_publish_fetch_prune(server):
    s = WeightStore(server.url, "policy", prefix="ws1", keep=2)
    with pytest.raises(WeightNotFound):
        s.fetch_bytes()
    for v in range(4):
        s.publish_state_dict(v, {"w": torch.full((3,), float(v)), "norm": {"count": torch.tensor(v)}}, step=10 + v)
    assert s.versions() == [2, 3] and s.latest_version() == 3
    header, state = s.fetch_state_dict()
    assert (header.version, header.step, header.format) == (3, 13, "safetensors")
    assert torch.equal(state["w"], torch.full((3,), 3.0)) and int(state["norm"]["count"]) == 3
    with pytest.raises(WeightNotFound, match="kept: \\[2, 3\\]"):
        s.fetch_bytes(0)  # pruned
    raw = redis.Redis.from_url(server.url)
    assert raw.get("ws1:policy:blob:1") is None and raw.get("ws1:policy:header:1") is None
    assert json.loads(raw.get("ws1:policy:header:3"))["sha256"] == header.sha256


def test_corrupt_blob_detected(server):
    s = WeightStore(server.url, "discriminator", prefix="ws2")
    s.publish_bytes(0, b"abcdef")
    redis.Redis.from_url(server.url).set("ws2:discriminator:blob:0", b"abcdeX")
    with pytest.raises(WeightCorrupt, match="sha256"):
        s.fetch_bytes(0)


def test_announcement_wakes_waiter_and_poll_fallback(server):
    s = WeightStore(server.url, "policy", prefix="ws3")
    s.publish_bytes(0, b"v0")
    got = {}

    def waiter():
        t0 = time.perf_counter()
        got["v"] = WeightStore(server.url, "policy", prefix="ws3").wait_for_version(1, timeout_s=20, poll_s=10.0)
        got["dt"] = time.perf_counter() - t0

    th = threading.Thread(target=waiter)
    th.start()
    time.sleep(0.5)
    s.publish_bytes(1, b"v1")
    th.join(timeout=20)
    assert got["v"] == 1 and got["dt"] < 5.0  # woken by pub/sub, well before the 10 s poll
    # Published before anyone listened: found at once, without an announcement.
    assert s.wait_for_version(1, timeout_s=1) == 1
    with pytest.raises(TimeoutError):
        s.wait_for_version(2, timeout_s=0.5, poll_s=0.1)


def test_a_wait_is_not_ended_by_announcements_of_versions_a_rewind_removed(server):
    """A reader's kept subscription queues the announcements made while it does not wait
    (an actor within its policy lag); the publisher, restarted from its checkpoint of v1,
    publishes v1 again (rewind): a wait for v2 goes on until the new v2 is made, instead of
    ending on the queued announcement of the removed one (the actor would collect the round
    with v1, older than its lag allows)."""
    pub = WeightStore(server.url, "policy", prefix="ws-rewind")
    reader = WeightStore(server.url, "policy", prefix="ws-rewind")
    pub.publish_bytes(0, b"v0")
    threading.Timer(0.3, lambda: pub.publish_bytes(1, b"v1")).start()
    assert reader.wait_for_version(1, timeout_s=20, poll_s=10.0) == 1  # the subscription is live
    for v in (2, 3):
        pub.publish_bytes(v, f"v{v}".encode())
    pub.publish_bytes(1, b"v1-again", rewind=True, start=True)
    with pytest.raises(TimeoutError):
        reader.wait_for_version(2, timeout_s=1.0, poll_s=10.0)
    threading.Timer(0.3, lambda: pub.publish_bytes(2, b"v2-again")).start()
    assert reader.wait_for_version(2, timeout_s=20, poll_s=10.0) == 2
    assert reader.fetch_bytes()[1] == b"v2-again"
    reader.close()
    pub.close()


class _Exploit:
    """Pickles into a call of os.system: what a hostile writer to Redis could store."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        import os

        return os.system, (f"touch {self.path}",)


def test_weight_store_never_unpickles_code(server, tmp_path):
    """Weights from Redis are data (docs/reliability.md): a pickle that runs code is refused,
    as is any format other than safetensors / weights-only torch."""
    import pickle

    store = WeightStore(server.url, "policy", prefix="t-pickle")
    marker = tmp_path / "pwned"
    store.publish_bytes(0, pickle.dumps({"w": _Exploit(marker)}), fmt="torch")
    with pytest.raises(pickle.UnpicklingError):
        store.fetch_state_dict(0)
    assert not marker.exists()
    store.publish_bytes(1, pickle.dumps({"w": 1}), fmt="pickle")
    with pytest.raises(ValueError, match="unknown weight format"):
        store.fetch_state_dict(1)
    store.close()


def test_the_redis_password_is_in_no_exception_text_or_repr(server):
    """WeightNotFound names the Redis it asked without its password; repr(ServiceSettings)
    masks the password and the token (issue 32 item 5)."""
    from services.weights.weight_store import WeightNotFound
    from services.wire.credentials import redis_url_without_secret
    from services.wire.settings import ServiceSettings

    assert server.password and server.password in server.url
    store = WeightStore(server.url, "policy", prefix="t-secret-text")
    with pytest.raises(WeightNotFound) as e:
        store.fetch_state_dict()
    assert server.password not in str(e.value) and f":***@127.0.0.1:{server.port}" in str(e.value), str(e.value)
    settings = ServiceSettings(redis_url=server.url, auth_token="the-grpc-token")
    text = repr(settings) + str(settings)
    assert server.password not in text and "the-grpc-token" not in text
    assert "auth_token='<secret>'" in text and f"redis_url='redis://:***@127.0.0.1:{server.port}/0'" in text, text
    assert "redis_url=None" in repr(ServiceSettings()) and "auth_token=None" in repr(ServiceSettings())
    for url, shown in (
        ("redis://u:pw@h:1/0", "redis://u:***@h:1/0"),
        ("redis://h:1/0?password=pw&db=2", "redis://h:1/0?password=***&db=2"),
        ("redis://h:1/0", "redis://h:1/0"),
        (None, ""),
    ):
        assert redis_url_without_secret(url) == shown
