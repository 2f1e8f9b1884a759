"""Sharded ingress (issue 36, docs/services.md "Sharded ingress"): a learner service whose
PPO learner is rank 0 of a group of 2 real local replica processes (gloo), a redis-server,
clients over real gRPC. The Register reply names each env group's owner; a client that
sends each chunk to it reaches the follower directly (rank 0 receives none of the follower's
chunk bytes) and the update equals one learner's on the same chunks; a client that ignores
the addresses (an actor of before) sends everything to rank 0 and trains the same; a client
that stops mid-round (killed) is deregistered at the deadline and the round goes ahead. With
TLS (a certificate made by openssl) the follower serves the learner's certificate and the actor
verifies it as the learner; a follower that cannot serve it publishes no address."""

from __future__ import annotations

import copy
import time
from dataclasses import replace

import grpc
import numpy as np
import pytest
import torch

from services.learner.server import LearnerService
from services.update.learner_group import lead_groups
from services.update.learners import build_run_learners
from services.wire.auth import client_channel
from services.wire.codec import ChunkMeta, chunk_to_proto
from services.wire.grpc_util import channel_options
from services.wire.proto import service_pb2, service_pb2_grpc
from services.wire.settings import ServiceSettings
from teamhoi.rl.batch import RolloutChunk

pytestmark = pytest.mark.integration

TEAM_SIZES = (1, 2)
ACTORS = ("actor-0", "actor-1")
GROUPS = tuple(f"n{n}/square" for n in TEAM_SIZES)


def _cfg(tiny_cfg, tmp_path, replicas: int):
    return tiny_cfg(
        tmp_path,
        list(TEAM_SIZES),
        iterations=4,
        seed=3,
        **{"learner.replicas": replicas, "amp.enabled": "false", "envs.envs_per_group": 3},
    )


def _chunk(cfg, proprio: int, action: int, n: int, seed: int, version: int) -> RolloutChunk:
    """A well-formed chunk of random data inside every observation bound."""
    rng = np.random.default_rng(seed)
    T, E = cfg.ppo.horizon, cfg.envs.envs_for_team_size(n)

    def f(*shape):
        return rng.standard_normal(shape).astype(np.float32)

    def obs(*shape):
        return rng.uniform(-0.9, 0.9, shape).astype(np.float32)

    return RolloutChunk(
        team_size=n,
        table="square",
        policy_version=version,
        discriminator_version=0,
        obs_proprio=obs(T, E, n, proprio),
        obs_object=obs(T, E, n, 201),
        obs_goal=obs(T, E, n, 3),
        obs_teammates=obs(T, E, n, n - 1, 9),
        actions=np.clip(f(T, E, n, action), -1, 1),
        log_probs=-np.abs(f(T, E, n)),
        values=f(T, E, n),
        task_rewards=f(T, E, n),
        style_rewards=np.zeros((T, E, n), np.float32),
        rewards=f(T, E, n),
        dones=rng.random((T, E)) < 0.3,
        bootstrap_values=f(E, n),
        amp_windows=None,
        np_dist_windows=None,
    )


class Group:
    """The learner service with its PPO group (replicas from the config) on loopback."""

    def __init__(
        self,
        cfg,
        redis_url: str,
        prefix: str,
        actor_timeout_s: float = 120.0,
        actors: int = len(ACTORS),
        follower: dict | None = None,
        **changes,
    ):
        """`changes`: of the service's settings (token, TLS); `follower`: of the settings its
        local followers get on top of those."""
        torch.set_num_threads(1)
        self.cfg = cfg
        built = build_run_learners(cfg)
        self.reference = copy.deepcopy(built.ppo)  # one learner from the same start
        self.dims = (built.proprio_dim, built.action_dim)
        settings = replace(
            ServiceSettings(redis_url=redis_url), key_prefix=prefix, actor_timeout_s=actor_timeout_s, **changes
        )
        self.settings = settings
        self.leaders = lead_groups(
            built, cfg, ("ppo",), join_timeout_s=900.0, ingress_settings=replace(settings, **(follower or {}))
        )
        self.svc = LearnerService(cfg, built.ppo, settings, expected_actors=actors).start()
        self.channels: dict[str, grpc.Channel] = {}
        self.closed = False

    def stub(self, address: str = ""):
        address = address or self.svc.address
        if address not in self.channels:
            self.channels[address] = client_channel(
                address, channel_options(1 << 28), self.settings.auth_token, self.settings.tls
            )
        return service_pb2_grpc.LearnerStub(self.channels[address])

    def register(self, actor: str, incarnation: int = 0) -> list[str]:
        req = service_pb2.RegisterRequest(actor_id=actor, incarnation=incarnation)
        for name, n in zip(GROUPS, TEAM_SIZES):
            req.groups.add(env_group=name, team_size=n, num_envs=self.cfg.envs.envs_for_team_size(n), table="square")
        return list(self.stub().Register(req, timeout=10).shard_addresses)

    def chunks(self, version: int, seed: int) -> dict[tuple[str, str], RolloutChunk]:
        return {
            (a, g): _chunk(self.cfg, *self.dims, n, seed + 10 * i + n, version)
            for i, a in enumerate(ACTORS)
            for g, n in zip(GROUPS, TEAM_SIZES)
        }

    def send(self, actor: str, group: str, chunk: RolloutChunk, address: str) -> int:
        reply = self.stub(address).SubmitChunk(chunk_to_proto(chunk, ChunkMeta(actor, group)), timeout=30)
        return int(reply.outcome)

    def wait_updates(self, updates: int, timeout_s: float = 120.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.svc.counters.updates < updates:
            assert self.svc.failed is None, self.svc.failed
            assert time.monotonic() < deadline, f"no update {updates} within {timeout_s} s"
            time.sleep(0.05)

    def rank0_bytes(self) -> float:
        return float(self.svc.metrics.registry.get_sample_value("teamhoi_learner_received_bytes_total") or 0.0)

    def close(self) -> None:
        if self.closed:  # a test that reads what the followers say at their end closes first
            return
        self.closed = True
        for ch in self.channels.values():
            ch.close()
        self.svc.stop()
        for leader in self.leaders:
            leader.close()


def _assert_equal_to_one_learner(group: Group, batches: list[list[RolloutChunk]]) -> None:
    """Rank 0's weights after the service's updates against one learner updated on the same
    batches in batch order (the learner group tolerances: tests/integration/test_learner_group.py)."""
    one = group.reference
    steps = 0
    for i, batch in enumerate(batches):
        one.set_progress(i / max(1, group.cfg.iterations))
        steps += one.update(batch).minibatches
    noise = 2 * one.optimizer.param_groups[0]["lr"] * steps
    got = group.svc.ppo.learner.model.state_dict()
    for k, v in one.model.state_dict().items():
        tol = max(1e-5, noise) if k.endswith("attn.k.bias") else 1e-5
        assert torch.allclose(got[k].double(), v.double(), atol=tol, rtol=0), (
            f"{k} differs by {float((got[k].double() - v.double()).abs().max())}"
        )


@pytest.fixture
def group(tiny_cfg, tmp_path, redis_url, request):
    made = []

    def make(replicas: int = 2, actor_timeout_s: float = 120.0, actors: int = len(ACTORS), **changes) -> Group:
        cfg = _cfg(tiny_cfg, tmp_path, replicas)
        made.append(Group(cfg, redis_url, f"t-{request.node.name}", actor_timeout_s, actors, **changes))
        return made[-1]

    yield make
    for g in made:
        g.close()


def test_each_chunk_goes_to_its_owner_and_the_update_equals_one_learner(group):
    g = group(2)
    follower = g.leaders[0].ingress.addresses[1]
    # Alone, actor-0's two groups are cut between the replicas (balanced by agent steps:
    # team size x envs, 3 | 6); with actor-1 registered the cut falls between the actors.
    assert g.register(ACTORS[0]) == ["", follower]
    assert g.register(ACTORS[1]) == [follower, follower]
    # actor-0 routes by the older map until a reply names the newer one (SubmitReply
    # .shard_map_version), then registers again between its rounds
    assert g.register(ACTORS[0]) == ["", ""]
    routes = {ACTORS[0]: {gr: "" for gr in GROUPS}, ACTORS[1]: {gr: follower for gr in GROUPS}}
    owned = [(ACTORS[1], gr) for gr in GROUPS]
    batches, sent = [], {"": 0, follower: 0}
    for version in range(2):
        chunks = g.chunks(version, seed=100 * version)
        for (a, gr), c in chunks.items():
            assert g.send(a, gr, c, routes[a][gr]) == service_pb2.SUBMIT_ACCEPTED
            sent[routes[a][gr]] += chunk_to_proto(c, ChunkMeta(a, gr)).ByteSize()
        g.wait_updates(version + 1)
        batches.append([chunks[(a, gr)] for a in ACTORS for gr in GROUPS])  # batch order
    # Rank 0 received only the chunks it owns; the follower's came to it directly.
    received = g.leaders[0].ingress.received[1]
    assert received == {"chunks": 2 * len(owned), "bytes": sent[follower]}
    assert g.rank0_bytes() == sent[""]
    assert g.svc.counters.accepted == 2 * len(ACTORS) * len(GROUPS)
    _assert_equal_to_one_learner(g, batches)
    print(
        f"sharded ingress, 2 replicas, {len(ACTORS)} actors x {len(GROUPS)} groups: rank 0 received "
        f"{g.rank0_bytes() / sum(sent.values()):.2f} of the bytes, the follower {received['bytes'] / sum(sent.values()):.2f}"
    )


def test_an_actor_that_ignores_the_addresses_sends_everything_to_rank_0(group):
    g = group(2)
    for a in ACTORS:
        g.register(a)
    chunks = g.chunks(0, seed=7)
    for (a, gr), c in chunks.items():
        assert g.send(a, gr, c, "") == service_pb2.SUBMIT_ACCEPTED  # rank 0, whoever owns it
    g.wait_updates(1)
    assert g.leaders[0].ingress.received[1] == {"chunks": 0, "bytes": 0}
    _assert_equal_to_one_learner(g, [[chunks[(a, gr)] for a in ACTORS for gr in GROUPS]])


def test_an_actor_killed_mid_round_is_deregistered_and_the_round_goes_ahead(group):
    g = group(2, actor_timeout_s=3.0)
    for a in ACTORS:
        g.register(a)
    routes = {a: dict(zip(GROUPS, g.register(a))) for a in ACTORS}
    chunks = g.chunks(0, seed=11)
    dead = ACTORS[1]
    for (a, gr), c in chunks.items():
        if a == dead and gr == GROUPS[1]:
            continue  # killed before its last chunk of the round
        g.send(a, gr, c, routes[a][gr])
    g.wait_updates(1, timeout_s=60)
    assert g.svc.assembler.timed_out_total == 1 and not g.svc.assembler.is_registered(dead)
    # its restart registers again and the next round takes both actors
    routes[dead] = dict(zip(GROUPS, g.register(dead, incarnation=1)))
    for (a, gr), c in g.chunks(1, seed=12).items():
        assert g.send(a, gr, c, routes[a][gr]) == service_pb2.SUBMIT_ACCEPTED
    g.wait_updates(2, timeout_s=60)
    assert g.svc.last_stats["service/chunks"] == len(ACTORS) * len(GROUPS)


def test_a_rollout_worker_routes_each_group_to_its_owner(group):
    """The actor itself (services.actor.worker.RolloutWorker, in this process: real MuJoCo
    environments, weights from Redis): its n2 group is the follower's, its n1 rank 0's."""
    import threading

    from services.actor.worker import RolloutWorker

    g = group(2, actors=1)
    settings = replace(g.settings, node_weight_cache=False)
    worker = RolloutWorker(g.cfg.to_dict(), 0, "actor-0", list(TEAM_SIZES), settings, g.svc.address, None)
    ended: dict = {}
    thread = threading.Thread(target=lambda: ended.update(status=worker.run(max_rounds=2)), daemon=True)
    try:
        assert [worker._routes[gr] is worker.learner for gr in GROUPS] == [True, False]
        thread.start()
        g.wait_updates(2, timeout_s=600)
    finally:
        worker.stop()
        thread.join(timeout=120)
        worker.close()
    assert g.leaders[0].ingress.received[1]["chunks"] == 2  # its n2 chunk of both rounds
    assert g.svc.counters.accepted == 4 and g.svc.last_stats["service/chunks"] == 2


def test_a_chunk_refused_by_a_replica_the_new_registration_no_longer_names_goes_to_rank_0(group, caplog):
    """The actor's route for its n1 group points at a replica address that the learner's reply
    does not name (an ownership that changed: the compose check's actor met it): that replica
    refuses the chunk (FAILED_PRECONDITION, not its group), the actor registers again, which
    closes that replica's channel, and sends the chunk to rank 0, not again on the closed
    channel (it raised "Cannot invoke RPC on closed channel!" and ended the run)."""
    import logging
    import threading

    from services.actor.worker import RolloutWorker

    caplog.set_level(logging.WARNING, logger="services.actor.worker")
    g = group(2, actors=1)
    settings = replace(g.settings, node_weight_cache=False)
    worker = RolloutWorker(g.cfg.to_dict(), 0, "actor-0", list(TEAM_SIZES), settings, g.svc.address, None)
    (follower,) = worker._replica_channels
    alias = "localhost:" + follower.rpartition(":")[2]  # the same replica under an address no reply names
    channel = client_channel(alias, channel_options(1 << 28), settings.auth_token, settings.tls)
    worker._replica_channels[alias] = (channel, service_pb2_grpc.LearnerStub(channel))
    worker._routes[GROUPS[0]] = worker._replica_channels[alias][1]
    ended: dict = {}

    def act():
        try:
            ended["status"] = worker.run(max_rounds=2)
        except BaseException as exc:  # reported below
            ended["error"] = exc

    thread = threading.Thread(target=act, daemon=True)
    try:
        thread.start()
        deadline = time.monotonic() + 600
        while g.svc.counters.updates < 2:
            assert "error" not in ended, ended  # the actor's run ended in an error
            assert g.svc.failed is None and time.monotonic() < deadline, (g.svc.failed, g.svc.counters)
            time.sleep(0.05)
    finally:
        worker.stop()
        thread.join(timeout=120)
        worker.close()
    assert "error" not in ended, ended
    assert alias not in worker._replica_channels and worker._routes[GROUPS[0]] is worker.learner
    said = [r.getMessage() for r in caplog.records]
    assert any("is not owned by learner replica 1" in m and m.endswith("registering again") for m in said), said
    assert g.leaders[0].ingress.received[1]["chunks"] == 2  # its own n2 chunk of both rounds
    assert g.svc.counters.accepted == 4


TOKEN = "t0ken"


def _tls(cert, key) -> dict:
    """The service's settings for TLS with `cert` (which the clients trust: it is its own CA)."""
    return {"auth_token": TOKEN, "tls_cert": str(cert), "tls_key": str(key), "tls_ca": str(cert)}


def test_with_tls_the_follower_serves_the_learners_certificate_and_the_actor_verifies_it_as_the_learner(
    group, self_signed_cert, tmp_path, capfd
):
    """The certificate names the learner only ("localhost", as a deployment's names `learner`);
    the follower serves it at 127.0.0.1:PORT, an address it does not name. The actor
    (RolloutWorker, dialing the learner as localhost) verifies the follower as the learner: its
    n2 chunk reaches the follower over TLS and rank 0 receives only its n1 chunk (a failed
    handshake would have sent n2 to rank 0 too). A plaintext client and a TLS client that
    verifies the follower by its own address are refused."""
    from services.actor.worker import RolloutWorker

    cert, key = self_signed_cert(tmp_path, "DNS:localhost")
    g = group(2, actors=1, **_tls(cert, key))
    follower = g.leaders[0].ingress.addresses[1]
    assert follower.startswith("127.0.0.1:")
    learner = g.svc.address.replace("127.0.0.1", "localhost")
    worker = RolloutWorker(
        g.cfg.to_dict(), 0, "actor-0", list(TEAM_SIZES), replace(g.settings, node_weight_cache=False), learner, None
    )
    msgs = {
        gr: chunk_to_proto(_chunk(g.cfg, *g.dims, n, seed=n, version=0), ChunkMeta("actor-0", gr))
        for gr, n in zip(GROUPS, TEAM_SIZES)
    }
    try:
        assert [worker._routes[gr] is worker.learner for gr in GROUPS] == [True, False]
        for msg in msgs.values():
            assert worker._submit_chunk(msg) == "accepted"
        g.wait_updates(1)
    finally:
        worker.close()
    assert g.leaders[0].ingress.received[1] == {"chunks": 1, "bytes": msgs[GROUPS[1]].ByteSize()}
    assert g.rank0_bytes() == msgs[GROUPS[0]].ByteSize()
    opts = channel_options(1 << 28)
    for why, channel in (
        ("plaintext", client_channel(follower, opts, TOKEN)),  # loopback: the token may, the port refuses
        ("verified as 127.0.0.1", client_channel(follower, opts, TOKEN, g.settings.tls)),
    ):
        with channel, pytest.raises(grpc.RpcError) as e:
            service_pb2_grpc.LearnerStub(channel).SubmitChunk(msgs[GROUPS[1]], timeout=30)
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE, (why, e.value)
    assert g.leaders[0].ingress.received[1]["chunks"] == 1
    # At its end the follower says what it took itself (deploy/compose_check.py reads it).
    g.close()
    err = capfd.readouterr().err
    assert "chunk ingress on 127.0.0.1:" in err and "(TLS, the learner's certificate)" in err, err[-2000:]
    took = f"chunk ingress took 1 chunks ({msgs[GROUPS[1]].ByteSize()} bytes) from actors directly"
    assert took in err, err[-2000:]


def test_a_follower_that_cannot_serve_tls_publishes_no_address(group, self_signed_cert, tmp_path, capfd):
    """The learner serves TLS; its follower's key is missing: the follower serves no port and
    publishes "" (rank 0 takes every chunk), saying why in one line; the service registers and
    trains as before sharded ingress."""
    cert, key = self_signed_cert(tmp_path)
    g = group(2, follower={"tls_key": str(tmp_path / "absent.key")}, **_tls(cert, key))
    assert g.leaders[0].ingress.addresses == ["", ""]
    err = capfd.readouterr().err
    lines = [line for line in err.splitlines() if "no chunk ingress" in line]
    assert len(lines) == 1 and "absent.key" in lines[0], err[-2000:]
    for a in ACTORS:
        assert g.register(a) == ["", ""]
    chunks = g.chunks(0, seed=5)
    for (a, gr), c in chunks.items():
        assert g.send(a, gr, c, "") == service_pb2.SUBMIT_ACCEPTED
    g.wait_updates(1)
    assert g.leaders[0].ingress.received[1] == {"chunks": 0, "bytes": 0}


def test_a_follower_serves_tls_with_the_learners_certificate_only(self_signed_cert, tmp_path):
    """`ingress_tls`, what a follower serves with (a `--follow` replica reads its own files):
    a plaintext learner's replica serves plaintext, even with a certificate of its own; a TLS
    learner's serves the very same certificate or nothing, and says why."""
    from services.update.learner_group import ingress_tls

    cert, key = self_signed_cert(tmp_path)
    (tmp_path / "other").mkdir()
    other_cert, other_key = self_signed_cert(tmp_path / "other", "DNS:localhost")
    base = ServiceSettings()
    learner = replace(base, tls_cert=str(cert), tls_key=str(key)).tls.certificate_sha256()
    assert len(learner) == 64 and learner != replace(base, tls_cert=str(other_cert)).tls.certificate_sha256()
    mine = replace(base, tls_cert=str(cert), tls_key=str(key))
    assert ingress_tls("", mine) == (None, "")
    assert ingress_tls(learner, mine) == (mine.tls, "")
    for settings, why in (
        (base, "this replica has no certificate ($TEAMHOI_TLS_CERT)"),
        (replace(mine, tls_key=str(tmp_path / "absent.key")), f"No such file or directory ({tmp_path / 'absent.key'})"),
        (replace(mine, tls_key=str(other_key)), "KEY_VALUES_MISMATCH"),  # the key of another certificate
        (replace(mine, tls_cert=str(other_cert), tls_key=str(other_key)), f"{other_cert} is not the learner's"),
        (replace(mine, tls_cert=str(key)), "holds no PEM certificate"),
    ):
        tls, refusal = ingress_tls(learner, settings)
        assert tls is None and why in refusal and "\n" not in refusal, (why, refusal)
