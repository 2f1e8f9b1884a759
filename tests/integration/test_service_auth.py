"""Let no one in (docs/reliability.md "Authentication"): a live learner service with a token
refuses calls without it or with a wrong one (UNAUTHENTICATED) and serves the right one; health
checks stay open; the private redis-server refuses clients without its password; optional TLS
from certificate files (a plaintext client cannot talk to a TLS service)."""

from __future__ import annotations

import threading
from dataclasses import replace

import grpc
import pytest
import redis as redis_lib

from services.wire.auth import TlsFiles, client_channel
from services.wire.grpc_util import LEARNER_SERVICE, channel_options, check_health
from services.wire.proto import service_pb2, service_pb2_grpc, trajectory_pb2
from services.wire.settings import ServiceSettings

pytestmark = pytest.mark.integration

TOKEN = "s3cret-token"


@pytest.fixture
def make_learner(tiny_learner):
    """A tiny learner service on `redis_url` with `settings` (token, TLS, workers) of its own."""

    def make(redis_url, limits=None, **settings):
        s = replace(ServiceSettings(redis_url=redis_url), key_prefix="t-auth", **settings)
        return tiny_learner(s, limits=limits)

    return make


def _status(address, token=None, tls=None):
    with client_channel(address, channel_options(16 << 20), token, tls) as ch:
        return service_pb2_grpc.LearnerStub(ch).Status(service_pb2.StatusRequest(), timeout=10)


def test_calls_need_the_token(make_learner, redis_server):
    svc = make_learner(redis_server.url, auth_token=TOKEN)
    try:
        for token, why in ((None, "missing"), ("wrong", "wrong token")):
            with pytest.raises(grpc.RpcError) as e:
                _status(svc.address, token)
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED and why in e.value.details()
            with client_channel(svc.address, None, token) as ch:  # Register and Submit as well
                stub = service_pb2_grpc.LearnerStub(ch)
                for call, req in (
                    (stub.Register, service_pb2.RegisterRequest(actor_id="intruder")),
                    (stub.SubmitChunk, trajectory_pb2.TrajectoryChunk()),
                ):
                    with pytest.raises(grpc.RpcError) as e:
                        call(req, timeout=10)
                    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert _status(svc.address, TOKEN).service == "learner"  # the right token is served
        assert check_health(svc.address, LEARNER_SERVICE) == "SERVING"  # probes need no token
        assert svc.counters.invalid == 0 and svc.assembler.registered_actors == 0  # nothing got in
    finally:
        svc.stop()


def test_redis_needs_the_password(redis_server):
    assert redis_server.password and f":{redis_server.password}@" in redis_server.url
    with pytest.raises((redis_lib.exceptions.AuthenticationError, redis_lib.exceptions.ResponseError)):
        redis_lib.Redis(host=redis_server.host, port=redis_server.port).get("teamhoi:policy:latest")
    with pytest.raises((redis_lib.exceptions.AuthenticationError, redis_lib.exceptions.ResponseError)):
        redis_lib.Redis(host=redis_server.host, port=redis_server.port, password="wrong").ping()
    assert redis_lib.Redis.from_url(redis_server.url).ping()


def test_tls_from_certificate_files(make_learner, redis_server, tmp_path, self_signed_cert):
    cert, key = self_signed_cert(tmp_path)
    svc = make_learner(redis_server.url, auth_token=TOKEN, tls_cert=str(cert), tls_key=str(key))
    try:
        assert _status(svc.address, TOKEN, TlsFiles(ca=str(cert))).service == "learner"
        with pytest.raises(grpc.RpcError) as e:  # plaintext to a TLS port
            _status(svc.address, TOKEN)
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE
    finally:
        svc.stop()


def test_compose_requires_the_secrets():
    """docker-compose.yml (not runnable here: no Docker engine): the callers' tokens, the Redis
    users' passwords, the Ray token and the Grafana password are files (compose `secrets:`);
    Grafana has no anonymous access; only Grafana and Prometheus are published, on loopback by
    default. The wiring of each secret: tests/unit/test_deploy_compose.py."""
    from pathlib import Path

    import yaml

    compose = yaml.safe_load((Path(__file__).resolve().parents[2] / "docker-compose.yml").read_text())
    svc = compose["services"]
    env = svc["learner"]["environment"]
    for var in (
        "TEAMHOI_ACTOR_TOKEN_FILE",
        "TEAMHOI_LAUNCHER_TOKEN_FILE",
        "TEAMHOI_OPERATOR_TOKEN_FILE",
        "TEAMHOI_REDIS_PASSWORD_FILE",
    ):
        assert env[var].startswith("/run/secrets/"), var
    assert "TEAMHOI_AUTH_TOKEN" not in env and "TEAMHOI_REDIS_PASSWORD" not in env
    assert svc["launcher"]["environment"]["RAY_AUTH_MODE"] == "token"
    assert svc["launcher"]["environment"]["RAY_AUTH_TOKEN_PATH"] == "/run/secrets/ray_token"
    assert "--aclfile" in svc["redis"]["command"] and "--requirepass" not in svc["redis"]["command"]
    assert svc["grafana"]["environment"]["GF_AUTH_ANONYMOUS_ENABLED"] == "false"
    assert svc["grafana"]["environment"]["GF_SECURITY_ADMIN_PASSWORD__FILE"] == "/run/secrets/grafana_admin_password"
    published = {name: s["ports"] for name, s in svc.items() if s.get("ports")}
    assert set(published) == {"grafana", "prometheus"}
    assert all(p.startswith("${TEAMHOI_PUBLISH_HOST:-127.0.0.1}:") for ports in published.values() for p in ports)


class _HeldStream:
    """A call's request held back: gRPC sends the call's metadata at once, the message (6 MiB)
    only once released. A verdict before release is one given before reading any request."""

    def __init__(self, message: bytes):
        self.message, self.release = message, threading.Event()

    def __iter__(self):
        self.release.wait(120)
        yield self.message


def test_the_verdict_on_a_call_without_the_token_comes_before_its_request_is_read(make_learner, redis_server):
    """UNAUTHENTICATED arrives while the caller is still sending: the refusal reads no request
    (issue 32 item 5: a 6 MiB call without a token was read before the verdict)."""
    svc = make_learner(redis_server.url, auth_token=TOKEN)
    try:
        for token, why in ((None, "missing"), ("wrong", "wrong token")):
            with grpc.insecure_channel(svc.address, channel_options(16 << 20)) as ch:
                held = _HeldStream(b"\0" * (6 << 20))
                metadata = () if token is None else (("authorization", f"Bearer {token}"),)
                call = ch.stream_unary("/teamhoi.v1.Learner/SubmitChunk").future(
                    iter(held), timeout=60, metadata=metadata
                )
                exc = call.exception(timeout=90)
                answered_while_held = not held.release.is_set()
                held.release.set()
                assert exc is not None and exc.code() == grpc.StatusCode.UNAUTHENTICATED, exc
                assert why in exc.details() and answered_while_held
    finally:
        svc.stop()


def test_calls_beyond_the_concurrency_bound_are_refused_at_once(make_learner, redis_server):
    """A server of make_server(max_concurrent_rpcs=3) with three calls in flight answers the
    next RESOURCE_EXHAUSTED without waiting, so the requests in memory stay bounded; the
    services bound theirs at 2 x max_actors + server_workers."""
    from services.wire.grpc_util import make_server
    from services.wire.limits import InputLimits

    svc = make_learner(redis_server.url, limits=InputLimits(max_actors=5), auth_token=TOKEN, server_workers=2)
    try:
        assert svc.max_concurrent_rpcs == 12 and svc.server._state.maximum_concurrent_rpcs == 12
    finally:
        svc.stop()
    release, entered = threading.Event(), threading.Semaphore(0)

    def hold(request, context):
        entered.release()
        release.wait(60)
        return b"done"

    server = make_server(1 << 20, workers=4, max_concurrent_rpcs=3)  # no interceptor: /test.Hold is no role's
    server.add_generic_rpc_handlers(
        [grpc.method_handlers_generic_handler("test.Hold", {"Hold": grpc.unary_unary_rpc_method_handler(hold)})]
    )
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        with client_channel(f"127.0.0.1:{port}", None, TOKEN) as ch:
            call = ch.unary_unary("/test.Hold/Hold")
            held = [call.future(b"x", timeout=90) for _ in range(3)]
            for _ in range(3):
                assert entered.acquire(timeout=60)  # all three are in the handler
            with pytest.raises(grpc.RpcError) as e:
                call(b"x", timeout=30)
            assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, e.value
            assert not any(h.done() for h in held)
            release.set()
            assert [h.result(timeout=60) for h in held] == [b"done"] * 3
            assert call(b"x", timeout=30) == b"done"  # served again below the bound
    finally:
        release.set()
        server.stop(0)
