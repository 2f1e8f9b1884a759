"""Let no one in (docs/reliability.md "Authentication"): a live learner service with a token
refuses calls without it or with a wrong one (UNAUTHENTICATED) and serves the right one; health
checks stay open; the private redis-server refuses clients without its password; optional TLS
from certificate files (a plaintext client cannot talk to a TLS service)."""

from __future__ import annotations

import subprocess
from dataclasses import replace

import grpc
import pytest
import redis as redis_lib
import torch

from services.common.auth import TlsFiles, client_channel
from services.common.grpc_util import LEARNER_SERVICE, channel_options, check_health
from services.common.proto import service_pb2, service_pb2_grpc, trajectory_pb2
from services.common.redis_server import RedisServer
from services.common.settings import ServiceSettings

pytestmark = pytest.mark.integration

TOKEN = "s3cret-token"


@pytest.fixture(scope="module")
def redis_server():
    with RedisServer() as r:
        yield r


def make_learner(redis_url, **settings):
    from services.learner.server import LearnerService
    from teamhoi.config import TrainConfig
    from teamhoi.nn.actor_critic import NetworkConfig
    from teamhoi.rl.ppo import PPOConfig, PPOLearner

    torch.manual_seed(0)
    net = NetworkConfig(proprio_dim=10, action_dim=5, token_dim=8, tokenizer_hidden=(8,), num_layers=2, heads=2,
                        ffn_dim=8, head_hidden=(8,), max_team_size=4,
                        init="torch", tokenizer_final_relu=False, obs_norm_parts=["proprio"])
    cfg = TrainConfig()
    cfg.envs.body = "mover"  # the network's proprio width (observation bounds are the body's)
    cfg.envs.team_sizes = [1, 2]
    cfg.checkpoint_interval = 0
    s = replace(ServiceSettings(redis_url=redis_url), key_prefix="t-auth", **settings)
    return LearnerService(cfg, PPOLearner(net, PPOConfig(minibatch_size=64, epochs=1)), s, expected_actors=1).start()


def _status(address, token=None, tls=None):
    with client_channel(address, channel_options(16 << 20), token, tls) as ch:
        return service_pb2_grpc.LearnerStub(ch).Status(service_pb2.StatusRequest(), timeout=10)


def test_calls_need_the_token(redis_server):
    svc = make_learner(redis_server.url, auth_token=TOKEN)
    try:
        for token, why in ((None, "missing"), ("wrong", "wrong token")):
            with pytest.raises(grpc.RpcError) as e:
                _status(svc.address, token)
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED and why in e.value.details()
            with client_channel(svc.address, None, token) as ch:  # Register and Submit as well
                stub = service_pb2_grpc.LearnerStub(ch)
                for call, req in ((stub.Register, service_pb2.RegisterRequest(actor_id="intruder")),
                                  (stub.SubmitChunk, trajectory_pb2.TrajectoryChunk())):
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


def test_tls_from_certificate_files(redis_server, tmp_path):
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    r = subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out",
                        str(cert), "-days", "1", "-subj", "/CN=localhost", "-addext", "subjectAltName=IP:127.0.0.1"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"openssl cannot make a test certificate: {r.stderr[-300:]}")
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
    for var in ("TEAMHOI_ACTOR_TOKEN_FILE", "TEAMHOI_LAUNCHER_TOKEN_FILE", "TEAMHOI_OPERATOR_TOKEN_FILE",
                "TEAMHOI_REDIS_PASSWORD_FILE"):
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
