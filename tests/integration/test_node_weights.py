"""Weights once per node (services/weights/node_weights.py, issue 36) against a real
redis-server: one leader per node folder fetches each version once, the others read the
node's copy; Redis egress per version is folders x blob whatever the reader count; a dead
leader is replaced; rewinds and flushes are followed as an actor reading Redis would; one
subscription per store instead of one per wait; the folder is private and removed by its
last user."""

from __future__ import annotations

import os
import threading
import time

import pytest
import redis

from services.weights.node_weights import NodeWeightCache, cache_folder, remove_node_folder
from services.weights.redis_server import RedisServer
from services.weights.weight_store import WeightStore

pytestmark = pytest.mark.integration

BLOB = os.urandom(2_000_000)


@pytest.fixture(scope="module")
def server():
    with RedisServer() as r:
        yield r


def _egress(client) -> int:
    return int(client.info("stats")["total_net_output_bytes"])


def _info_reply_bytes(client) -> int:
    """What one INFO stats reply adds to the counter (it is counted in the next reading)."""
    _egress(client)
    a = _egress(client)
    return _egress(client) - a


def _readers(server, prefix, roots, count, **kw):
    return [
        NodeWeightCache(
            WeightStore(server.url, "policy", prefix=prefix), roots[i % len(roots)], poll_s=0.2, local_poll_s=0.01, **kw
        )
        for i in range(count)
    ]


def _close(readers):
    for r in readers:
        r.close()
        r.store.close()


def test_one_fetch_per_node_folder_whatever_the_reader_count(server, tmp_path):
    admin = redis.Redis.from_url(server.url)
    pub = WeightStore(server.url, "policy", prefix="nw1")
    pub.publish_bytes(0, BLOB)
    roots = [str(tmp_path / "nodeA"), str(tmp_path / "nodeB")]
    readers = _readers(server, "nw1", roots, 8)
    try:
        assert sum(r.is_leader for r in readers) == 2  # one per folder
        for r in readers:
            assert r.wait_for_version(0, timeout_s=20) == 0
        info = _info_reply_bytes(admin)
        for v in (1, 2, 3):
            before = _egress(admin)
            pub.publish_bytes(v, BLOB + bytes([v]), step=v)
            for r in readers:
                assert r.wait_for_version(v, timeout_s=20) == v
                header, blob = r.fetch_bytes()
                assert header.version == v and blob == BLOB + bytes([v])
            sent = _egress(admin) - before - info  # less the reply that read `before`
            # 2 folders x the blob (+ their announcement, header and `latest` polls), not 8 x
            assert 2 * len(BLOB) <= sent < 2 * len(BLOB) + 20_000, sent
        assert sum(r.fetches for r in readers) == 2 * 4  # v0..v3, once per folder
        folder = cache_folder(roots[0], server.url, "nw1")
        assert len(list(folder.glob("policy-v*.blob"))) <= 2  # keep=2: older copies pruned
        assert (os.stat(folder).st_mode & 0o777) == 0o700
    finally:
        _close(readers)
    assert not cache_folder(roots[0], server.url, "nw1").exists()  # the last user removed it
    pub.close()


def test_a_dead_leader_is_replaced_and_rewinds_and_flushes_are_followed(server, tmp_path):
    pub = WeightStore(server.url, "policy", prefix="nw2")
    pub.publish_bytes(0, b"v0")
    a, b = _readers(server, "nw2", [str(tmp_path)], 2)
    try:
        leader, follower = (a, b) if a.is_leader else (b, a)
        assert follower.wait_for_version(0, timeout_s=10) == 0
        leader.close()  # its process "dies": the lock is free
        pub.publish_bytes(1, b"v1")
        assert follower.wait_for_version(1, timeout_s=10) == 1  # took over within a poll period
        assert follower.is_leader and follower.fetch_bytes()[1] == b"v1"
        # a learner restarted from an older checkpoint publishes v0 again with rewind
        pub.publish_bytes(0, b"v0-again", rewind=True)
        deadline = time.monotonic() + 10
        while follower.latest_version() != 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert follower.fetch_bytes() == (follower.blob_path()[0], b"v0-again")
        # Redis flushed: the node keeps its copy until the publisher re-publishes
        redis.Redis.from_url(server.url).flushall()
        time.sleep(0.5)
        assert follower.latest_version() == 0 and follower.fetch_bytes()[1] == b"v0-again"
        pub.publish_bytes(1, b"v1-after-flush")
        assert follower.wait_for_version(1, timeout_s=10) == 1 and follower.fetch_bytes()[1] == b"v1-after-flush"
        with pytest.raises(TimeoutError):
            follower.wait_for_version(5, timeout_s=0.3, poll_s=0.1)
        with pytest.raises(InterruptedError):
            follower.wait_for_version(5, timeout_s=10, poll_s=0.1, should_stop=lambda: True)
    finally:
        _close([a, b])
        pub.close()


def test_a_folder_others_can_write_is_refused(server, tmp_path):
    store = WeightStore(server.url, "policy", prefix="nw3")
    folder = cache_folder(str(tmp_path), server.url, "nw3")
    folder.parent.mkdir(mode=0o700)
    folder.mkdir(mode=0o700)
    os.chmod(folder, 0o777)
    with pytest.raises(PermissionError, match="mode 0700"):
        NodeWeightCache(store, str(tmp_path))
    os.chmod(folder, 0o700)
    c = NodeWeightCache(store, str(tmp_path))
    # the launcher's clean-up waits while a process still uses the folder
    assert remove_node_folder(str(tmp_path), server.url, "nw3", wait_s=0.2) is False
    c.close()
    assert not folder.exists()
    assert remove_node_folder(str(tmp_path), server.url, "nw3", wait_s=0.2) is True  # nothing to remove
    store.close()


def _subscribers(client, channel: str) -> int:
    return int(dict(client.pubsub_numsub(channel))[channel.encode()])


def _subscribers_after_close(client, channel: str, timeout_s: float = 10.0) -> int:
    """Redis drops a closed connection's subscriptions when its event loop reads the close, which
    on a loaded machine can come after the test's next command on another connection."""
    deadline = time.monotonic() + timeout_s
    while (n := _subscribers(client, channel)) and time.monotonic() < deadline:
        time.sleep(0.05)
    return n


def test_one_subscription_per_store_not_one_per_wait(server):
    admin = redis.Redis.from_url(server.url)
    pub = WeightStore(server.url, "policy", prefix="nw4")
    pub.publish_bytes(0, b"v0")
    waiter = WeightStore(server.url, "policy", prefix="nw4")
    got = []

    def wait_all():
        for v in (1, 2, 3):
            got.append(waiter.wait_for_version(v, timeout_s=20, poll_s=10.0))

    th = threading.Thread(target=wait_all)
    th.start()
    clients = []
    for v in (1, 2, 3):
        time.sleep(0.3)
        clients.append(int(admin.info("clients")["connected_clients"]))
        pub.publish_bytes(v, b"v%d" % v)
    th.join(timeout=20)
    assert got == [1, 2, 3]
    assert _subscribers(admin, waiter.channel) == 1  # kept between waits
    assert len(set(clients)) == 1  # no connection opened per wait
    waiter.close()
    assert _subscribers_after_close(admin, waiter.channel) == 0
    before = WeightStore(server.url, "policy", prefix="nw4", subscribe_per_wait=True)  # the old behaviour
    assert before.wait_for_version(3, timeout_s=5) == 3
    assert _subscribers_after_close(admin, before.channel) == 0
    before.close()
    pub.close()


def test_a_copy_older_than_redis_is_not_served(server, tmp_path):
    """A node's copy left by a leader that stopped following (a process being killed) while
    Redis moved on (a new run on the same Redis and prefix rewound to v0): a process that
    joins serves nothing until the copy is replaced, then Redis' version."""
    pub = WeightStore(server.url, "policy", prefix="nw5")
    pub.publish_bytes(5, b"old run v5")
    (old,) = _readers(server, "nw5", [str(tmp_path)], 1)
    assert old.is_leader and old.wait_for_version(5, timeout_s=10) == 5
    old._stop.set()  # frozen: still holds the leader lock, follows Redis no more
    old._leader.join(timeout=10)
    pub.publish_bytes(0, b"new run v0", rewind=True)
    (new,) = _readers(server, "nw5", [str(tmp_path)], 1)
    try:
        assert not new.is_leader and new.latest_version() is None  # v5 is not served
        old.close()  # the killed process is gone: its lock with it
        assert new.wait_for_version(0, timeout_s=10, poll_s=0.1) == 0
        assert new.is_leader and new.fetch_bytes()[1] == b"new run v0"
    finally:
        _close([new])
        old.store.close()
        pub.close()
