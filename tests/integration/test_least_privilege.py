"""Least privilege (docs/reliability.md "Least privilege"): each role's Redis user can do what
the role does and nothing else (a real redis-server with the run's ACL file), each caller
role's token calls only its gRPC methods (a real learner service), a bearer token never goes
in plaintext to another host, TLS for gRPC and Redis with deploy/make-certs.sh's
certificates, secrets from files and never in reprs, and a local run whose processes get
only their own secrets trains to its end."""

from __future__ import annotations

import shutil
import stat
import subprocess
from dataclasses import replace
from pathlib import Path

import grpc
import pytest
import redis as redis_lib

from services.weights.redis_server import RedisServer, RedisTls
from services.weights.weight_store import WeightStore
from services.wire.auth import PlaintextTokenRefused, TlsFiles, client_channel
from services.wire.credentials import (
    GRPC_CALLERS,
    GRPC_RIGHTS,
    Role,
    RunCredentials,
    redis_url_without_secret,
    secret_from_env,
)
from services.wire.grpc_util import LEARNER_SERVICE, channel_options, check_health
from services.wire.proto import service_pb2, service_pb2_grpc, trajectory_pb2
from services.wire.settings import ServiceSettings

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
PREFIX = "t-lp"
NOPERM = redis_lib.exceptions.NoPermissionError


@pytest.fixture(scope="module")
def creds():
    return RunCredentials.generate()


@pytest.fixture(scope="module")
def acl_redis(creds):
    with RedisServer(credentials=creds, prefix=PREFIX) as r:
        yield r


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    """deploy/make-certs.sh's CA, server certificates and secrets."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl missing")
    out = tmp_path_factory.mktemp("secrets") / "s"
    r = subprocess.run(
        ["bash", "deploy/make-certs.sh", str(out)], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stdout + r.stderr
    return out


def _client(server: RedisServer, role: Role) -> redis_lib.Redis:
    return redis_lib.Redis.from_url(server.url_for(role))


def _denied(fn) -> str:
    from services.weights.weight_store import WeightPermissionDenied

    with pytest.raises((NOPERM, WeightPermissionDenied)) as e:
        fn()
    return str(e.value)


def test_redis_users_per_role_can_do_only_their_part(acl_redis):
    """Publish as the learner and the discriminator, then every role tries what it must not."""
    policy = WeightStore(acl_redis.url_for(Role.LEARNER), "policy", prefix=PREFIX)
    disc = WeightStore(acl_redis.url_for(Role.DISCRIMINATOR), "discriminator", prefix=PREFIX)
    policy.publish_bytes(1, b"policy-v1")
    disc.publish_bytes(1, b"disc-v1")
    p = f"{PREFIX}:policy"

    # actor: reads both weight sets, subscribes to their announcements, counts its incarnation
    actor_policy = WeightStore(acl_redis.url_for(Role.ACTOR), "policy", prefix=PREFIX)
    actor_disc = WeightStore(acl_redis.url_for(Role.ACTOR), "discriminator", prefix=PREFIX)
    assert actor_policy.fetch_bytes()[1] == b"policy-v1" and actor_disc.fetch_bytes()[1] == b"disc-v1"
    assert actor_policy.wait_for_version(1, timeout_s=5) == 1
    a = _client(acl_redis, Role.ACTOR)
    assert a.incr(f"{PREFIX}:actor:actor-0:incarnation") == 1
    for attempt in (
        lambda: a.set(f"{p}:latest", "99"),
        lambda: a.delete(f"{p}:latest", f"{p}:blob:1"),
        lambda: a.publish(f"{p}:announce", "{}"),
        lambda: actor_policy.publish_bytes(2, b"evil"),
        lambda: a.set(f"{PREFIX}:discriminator:latest", "9"),
        lambda: a.flushall(),
        lambda: a.set(f"{PREFIX}:actor:actor-0:incarnation", "0"),
        lambda: a.keys("*"),
        lambda: a.get(f"{PREFIX}:run:num_actors"),
    ):
        _denied(attempt)

    # learner: its own keys only
    lrn = _client(acl_redis, Role.LEARNER)
    assert "no permissions to access one of the keys" in _denied(
        lambda: disc.__class__(acl_redis.url_for(Role.LEARNER), "discriminator", prefix=PREFIX).publish_bytes(2, b"x")
    )
    _denied(lambda: lrn.delete(f"{PREFIX}:discriminator:latest"))
    _denied(lambda: lrn.publish(f"{PREFIX}:discriminator:announce", "{}"))
    _denied(lambda: lrn.config_get("*"))
    lrn.set(f"{PREFIX}:run:num_actors", 2)  # clears/sets the run keys (serve.py) ...
    # discriminator: its weights; reads the policy and the run keys, writes neither
    dsc = _client(acl_redis, Role.DISCRIMINATOR)
    assert int(dsc.get(f"{p}:latest")) == 1 and int(dsc.get(f"{PREFIX}:run:num_actors")) == 2
    _denied(lambda: WeightStore(acl_redis.url_for(Role.DISCRIMINATOR), "policy", prefix=PREFIX).publish_bytes(3, b"x"))
    _denied(lambda: dsc.set(f"{PREFIX}:run:done", 1))
    # launcher: the run keys; reads the rest
    lau = _client(acl_redis, Role.LAUNCHER)
    lau.set(f"{PREFIX}:run:done", 1)
    assert lau.get(f"{p}:latest") == b"1"
    _denied(lambda: lau.set(f"{p}:latest", "5"))
    _denied(lambda: lau.delete(f"{PREFIX}:discriminator:latest"))
    # operator: reads, writes nothing
    op = _client(acl_redis, Role.OPERATOR)
    assert op.get(f"{p}:latest") == b"1" and op.zrange(f"{p}:versions", 0, -1) == [b"1"]
    for attempt in (
        lambda: op.set(f"{p}:latest", "5"),
        lambda: op.delete(f"{PREFIX}:run:done"),
        lambda: op.incr(f"{PREFIX}:actor:x:incarnation"),
    ):
        _denied(attempt)
    # nothing any of them tried changed the weights
    assert policy.latest_version() == 1 and policy.fetch_bytes()[1] == b"policy-v1"
    assert disc.latest_version() == 1 and disc.fetch_bytes()[1] == b"disc-v1"
    # no password, a wrong one, or another key prefix: nothing
    with pytest.raises((redis_lib.exceptions.AuthenticationError, redis_lib.exceptions.ResponseError)):
        redis_lib.Redis(host=acl_redis.host, port=acl_redis.port).get(f"{p}:latest")
    with pytest.raises((redis_lib.exceptions.AuthenticationError, redis_lib.exceptions.ResponseError)):
        redis_lib.Redis(host=acl_redis.host, port=acl_redis.port, username="actor", password="wrong").ping()
    _denied(lambda: a.get("teamhoi:policy:latest"))


def test_redis_passwords_never_on_the_command_line(acl_redis, creds):
    """Every local user can read a process's arguments (ps): the users are in an owner-only
    ACL file of hashes."""
    argv = acl_redis.proc.args
    for secret in [acl_redis.password, *creds.redis_passwords.values()]:
        assert secret not in " ".join(argv) and secret not in Path(f"/proc/{acl_redis.proc.pid}/cmdline").read_text()
    acl = Path(argv[argv.index("--aclfile") + 1])
    admin = redis_lib.Redis.from_url(acl_redis.url)
    assert admin.config_get("aclfile")["aclfile"] == str(acl)
    assert stat.S_IMODE(acl.stat().st_mode) == 0o600 and stat.S_IMODE(acl.parent.stat().st_mode) == 0o700
    text = acl.read_text()
    assert not [s for s in creds.redis_passwords.values() if s in text] and text.count(" #") == 6
    assert acl_redis.password not in repr(acl_redis) and "actor" in repr(acl_redis)


@pytest.fixture
def learner(tiny_learner):
    """A tiny learner service with `settings` (a role's credentials) under `prefix`."""

    def make(settings: ServiceSettings, prefix: str = PREFIX):
        return tiny_learner(replace(settings, key_prefix=prefix))

    return make


def _register_request() -> service_pb2.RegisterRequest:
    req = service_pb2.RegisterRequest(actor_id="a-0", incarnation=0)
    req.groups.add(env_group="n1/square", team_size=1, num_envs=3, table="square")
    return req


def _calls(address: str, token: str | None, tls: TlsFiles | None = None) -> dict[str, grpc.StatusCode]:
    """The status code of each Learner method called with `token` (OK when served)."""
    out = {}
    with client_channel(address, channel_options(16 << 20), token, tls) as ch:
        stub = service_pb2_grpc.LearnerStub(ch)
        for name, call, req in (
            ("Register", stub.Register, _register_request()),
            ("SubmitChunk", stub.SubmitChunk, trajectory_pb2.TrajectoryChunk()),
            ("Status", stub.Status, service_pb2.StatusRequest()),
        ):
            try:
                call(req, timeout=20)
                out[name] = grpc.StatusCode.OK
            except grpc.RpcError as exc:
                out[name] = exc.code()
    return out


def test_each_caller_role_calls_only_its_methods(learner, acl_redis, creds):
    """A learner that holds the three callers' tokens (as the supervised child does): the
    actor's token registers and submits (an empty chunk is refused on its content, not its
    rights) but cannot ask Status; the launcher's and the operator's ask Status and nothing else."""
    launcher = ServiceSettings(redis_url=acl_redis.url, credentials=creds, auth_token=creds.tokens[Role.LAUNCHER])
    learner_settings = launcher.for_role(Role.LEARNER)
    svc = learner(learner_settings)
    denied = grpc.StatusCode.PERMISSION_DENIED
    try:
        actor = _calls(svc.address, creds.tokens[Role.ACTOR])
        assert actor["Register"] == grpc.StatusCode.OK and actor["Status"] == denied
        assert actor["SubmitChunk"] not in (denied, grpc.StatusCode.UNAUTHENTICATED), actor
        for role in (Role.LAUNCHER, Role.OPERATOR):
            assert _calls(svc.address, creds.tokens[role]) == {
                "Register": denied,
                "SubmitChunk": denied,
                "Status": grpc.StatusCode.OK,
            }, role
        for token in (None, "not-a-token", acl_redis.password):
            assert set(_calls(svc.address, token).values()) == {grpc.StatusCode.UNAUTHENTICATED}
        with client_channel(svc.address, None, creds.tokens[Role.OPERATOR]) as ch:
            with pytest.raises(grpc.RpcError) as e:
                service_pb2_grpc.LearnerStub(ch).Register(service_pb2.RegisterRequest(actor_id="x"), timeout=20)
        assert (
            e.value.code() == denied
            and "the operator token may not call /teamhoi.v1.Learner/Register" in e.value.details()
        )
        assert check_health(svc.address, LEARNER_SERVICE) == "SERVING"  # probes need no token
        assert svc.assembler.registered_actors == 1  # only the actor's Register got in
    finally:
        svc.stop()


def test_discriminator_methods_per_caller_role(creds):
    """The same interceptor on a real gRPC server of the Discriminator service (answering
    bodies: the rights are what is under test): the actor's token calls Register and
    SubmitWindows, not Status; the operator's and the launcher's only Status."""
    from services.wire.grpc_util import add_unary_service, bind, make_server

    served = []

    def body(reply):
        def fn(request, context):
            served.append(type(request).__name__)
            return reply

        return fn

    server = make_server(16 << 20, 2, ServiceSettings(credentials=creds.only(tokens=GRPC_CALLERS)).caller_tokens())
    add_unary_service(
        server,
        service_pb2.DESCRIPTOR,
        "Discriminator",
        {
            "Register": body(service_pb2.RegisterReply()),
            "SubmitWindows": body(service_pb2.SubmitReply()),
            "Status": body(service_pb2.ServiceStatus()),
        },
    )
    host, port = bind(server, "127.0.0.1:0")
    server.start()
    ok, denied = grpc.StatusCode.OK, grpc.StatusCode.PERMISSION_DENIED
    try:
        results = {}
        for role in GRPC_CALLERS:
            with client_channel(f"{host}:{port}", None, creds.tokens[role]) as ch:
                stub = service_pb2_grpc.DiscriminatorStub(ch)
                out = {}
                for name, call, req in (
                    ("Register", stub.Register, service_pb2.RegisterRequest()),
                    ("SubmitWindows", stub.SubmitWindows, trajectory_pb2.AmpWindowBatch()),
                    ("Status", stub.Status, service_pb2.StatusRequest()),
                ):
                    try:
                        call(req, timeout=20)
                        out[name] = ok
                    except grpc.RpcError as exc:
                        out[name] = exc.code()
                results[role] = out
    finally:
        server.stop(None)
    assert results[Role.ACTOR] == {"Register": ok, "SubmitWindows": ok, "Status": denied}
    for role in (Role.LAUNCHER, Role.OPERATOR):
        assert results[role] == {"Register": denied, "SubmitWindows": denied, "Status": ok}, role
    assert sorted(served) == ["AmpWindowBatch", "RegisterRequest", "StatusRequest", "StatusRequest"]


def test_a_service_whose_redis_user_may_not_publish_fails_at_once_naming_it(learner, acl_redis, creds):
    """A learner under another key prefix than its ACL rules (or with another role's user) is
    a configuration error: its first publication raises at start, naming the user, the keys
    and the setting, instead of retrying as it does while Redis is down."""
    from services.weights.weight_store import WeightPermissionDenied

    launcher = ServiceSettings(redis_url=acl_redis.url, credentials=creds, auth_token=creds.tokens[Role.LAUNCHER])
    s = launcher.for_role(Role.LEARNER)
    with pytest.raises(WeightPermissionDenied) as e:  # the learner service's start
        learner(s, prefix="another-prefix")
    errors = [(Role.LEARNER, "another-prefix", e)]
    with pytest.raises(WeightPermissionDenied) as e:  # the discriminator's user writing the policy
        WeightStore(launcher.for_role(Role.DISCRIMINATOR).redis_url, "policy", prefix=PREFIX).publish_bytes(0, b"x")
    errors.append((Role.DISCRIMINATOR, PREFIX, e))
    for role, prefix, e in errors:
        assert str(e.value).startswith(f"Redis user {role.value!r} may not publish {prefix}:policy:* (")
        assert f"$TEAMHOI_KEY_PREFIX={prefix}" in str(e.value)
        assert creds.redis_passwords[role] not in str(e.value)


def test_grpc_rights_name_every_method_of_the_proto_and_no_other():
    from services.wire.proto import service_pb2 as pb

    methods = {f"/{s.full_name}/{m.name}" for s in pb.DESCRIPTOR.services_by_name.values() for m in s.methods}
    granted = set().union(*GRPC_RIGHTS.values())
    assert granted == methods, granted ^ methods
    assert not GRPC_RIGHTS[Role.ACTOR] & GRPC_RIGHTS[Role.OPERATOR]  # an actor's token asks no Status
    assert set(GRPC_CALLERS) == {Role.ACTOR, Role.LAUNCHER, Role.OPERATOR}


def test_no_token_in_plaintext_to_another_host():
    """Refused in client_channel, before a channel exists (so before any connection): the
    address and what to set are named. Loopback is allowed, and so is a call without a token
    (a health check)."""
    for address in ("192.0.2.7:50051", "learner:50051", "[2001:db8::1]:50051", "dns:///learner:50051"):
        with pytest.raises(PlaintextTokenRefused) as e:
            client_channel(address, None, "tok")
        assert str(e.value) == (
            f"refusing to send the bearer token in plaintext to {address}: set $TEAMHOI_TLS_CA "
            "(the CA of the service's certificate, deploy/make-certs.sh) or dial a loopback "
            "address"
        )
        client_channel(address, None, None).close()
    for address in ("127.0.0.1:1", "127.8.9.10:1", "localhost:1", "[::1]:1", "unix:/tmp/x.sock"):
        client_channel(address, None, "tok").close()


def test_grpc_tls_with_the_scripts_certificates(learner, acl_redis, creds, certs):
    """The learner serves TLS with deploy/make-certs.sh's learner certificate; a client that
    trusts the script's CA calls it with its token as call credentials; a plaintext client
    gets nothing; a certificate for another name is refused."""
    launcher = ServiceSettings(redis_url=acl_redis.url, credentials=creds, auth_token=creds.tokens[Role.LAUNCHER])
    s = replace(
        launcher.for_role(Role.LEARNER), tls_cert=str(certs / "learner.crt"), tls_key=str(certs / "learner.key")
    )
    svc = learner(s)
    ca = TlsFiles(ca=str(certs / "ca.crt"))
    try:
        host_port = svc.address.replace("0.0.0.0", "127.0.0.1")
        assert _calls(host_port, creds.tokens[Role.OPERATOR], ca)["Status"] == grpc.StatusCode.OK
        assert _calls(host_port, creds.tokens[Role.ACTOR], ca)["Status"] == grpc.StatusCode.PERMISSION_DENIED
        assert set(_calls(host_port, None, ca).values()) == {grpc.StatusCode.UNAUTHENTICATED}
        assert _calls(host_port, creds.tokens[Role.OPERATOR])["Status"] == grpc.StatusCode.UNAVAILABLE  # plaintext
        # the learner's certificate does not pass for the discriminator
        opts = channel_options(16 << 20) + [("grpc.ssl_target_name_override", "discriminator")]
        with client_channel(host_port, opts, creds.tokens[Role.OPERATOR], ca) as ch:
            with pytest.raises(grpc.RpcError) as e:
                service_pb2_grpc.LearnerStub(ch).Status(service_pb2.StatusRequest(), timeout=20)
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE
        assert check_health(host_port, LEARNER_SERVICE, tls=ca) == "SERVING"
    finally:
        svc.stop()


def test_redis_tls_with_the_scripts_certificates(creds, certs):
    tls = RedisTls(cert=str(certs / "redis.crt"), key=str(certs / "redis.key"), ca=str(certs / "ca.crt"))
    server = RedisServer(credentials=creds, prefix=PREFIX, tls=tls)
    try:
        server.start()
    except RuntimeError as exc:
        if "Bad directive" in str(exc):  # Debian's redis-server has TLS; a build without says so
            pytest.skip(f"this redis-server is built without TLS: {exc}")
        raise
    with server:
        url = server.url_for(Role.LEARNER)
        assert url.startswith("rediss://learner:") and "ssl_ca_certs=" in url
        WeightStore(url, "policy", prefix=PREFIX).publish_bytes(1, b"over-tls")
        assert WeightStore(server.url_for(Role.ACTOR), "policy", prefix=PREFIX).fetch_bytes()[1] == b"over-tls"
        _denied(lambda: redis_lib.Redis.from_url(server.url_for(Role.ACTOR)).set(f"{PREFIX}:policy:latest", 7))
        plain = server.url_for(Role.ACTOR).replace("rediss://", "redis://").split("?")[0]
        with pytest.raises(redis_lib.exceptions.ConnectionError):
            redis_lib.Redis.from_url(plain, socket_timeout=5).ping()
        untrusted = url.split("?")[0] + f"?ssl_ca_certs={certs / 'learner.crt'}"  # not the CA
        with pytest.raises(redis_lib.exceptions.ConnectionError):
            redis_lib.Redis.from_url(untrusted, socket_timeout=5).ping()


def test_secrets_from_files_and_never_in_reprs(tmp_path, certs):
    token = (certs / "actor_token").read_text().strip()
    env = {
        "TEAMHOI_REDIS_URL": "rediss://redis:6379/0?ssl_ca_certs=/run/secrets/ca.crt",
        "TEAMHOI_REDIS_USER": "learner",
        "TEAMHOI_REDIS_PASSWORD_FILE": str(certs / "redis_learner_password"),
        "TEAMHOI_ACTOR_TOKEN_FILE": str(certs / "actor_token"),
        "TEAMHOI_LAUNCHER_TOKEN_FILE": str(certs / "launcher_token"),
        "TEAMHOI_OPERATOR_TOKEN_FILE": str(certs / "operator_token"),
        "TEAMHOI_GROUP_SECRET_FILE": str(certs / "group_secret"),
    }
    s = ServiceSettings.from_env(environ=env)
    group = (certs / "group_secret").read_text().strip()
    assert s.credentials.group_secret == group
    password = (certs / "redis_learner_password").read_text().strip()
    assert redis_url_without_secret(s.redis_url) == "rediss://learner:***@redis:6379/0?ssl_ca_certs=/run/secrets/ca.crt"
    assert s.caller_tokens()[Role.ACTOR] == token and s.auth_token is None
    for text in (repr(s), str(s), repr(s.credentials)):
        assert token not in text and password not in text and group not in text, text
    assert (
        repr(s.credentials)
        == "RunCredentials(tokens=['actor', 'launcher', 'operator'], redis_passwords=[], group_secret=set)"
    )
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(ValueError, match=r"^\$TEAMHOI_ACTOR_TOKEN_FILE: .*empty$"):
        secret_from_env("TEAMHOI_ACTOR_TOKEN", {"TEAMHOI_ACTOR_TOKEN_FILE": str(tmp_path / "empty")})
    with pytest.raises(ValueError, match=r"^\$TEAMHOI_ACTOR_TOKEN_FILE: cannot read .*/missing: No such file"):
        secret_from_env("TEAMHOI_ACTOR_TOKEN", {"TEAMHOI_ACTOR_TOKEN_FILE": str(tmp_path / "missing")})
    # an actor started by the launcher gets its own token and Redis user and nothing else
    creds = RunCredentials.generate()
    launcher = ServiceSettings(
        redis_url="redis://:admin@127.0.0.1:1/0", credentials=creds, auth_token=creds.tokens[Role.LAUNCHER]
    )
    actor = launcher.for_role(Role.ACTOR)
    assert actor.auth_token == creds.tokens[Role.ACTOR] and not actor.credentials
    assert actor.redis_url.startswith("redis://actor:") and "admin" not in actor.redis_url
    learner = launcher.for_role(Role.LEARNER)
    assert learner.auth_token is None and set(learner.credentials.tokens) == set(GRPC_CALLERS)
    assert not learner.credentials.redis_passwords and learner.redis_url.startswith("redis://learner:")


def test_credentials_leave_the_environment_once_read(certs):
    """A service reads its secrets, then removes them from its environment (serve.py), so the
    learner-group followers it spawns inherit none."""
    from services.wire.settings import scrub_credentials

    env = {
        "TEAMHOI_REDIS_URL": "redis://redis:6379/0",
        "TEAMHOI_REDIS_USER": "learner",
        "TEAMHOI_REDIS_PASSWORD": "pw-1",
        "TEAMHOI_ACTOR_TOKEN_FILE": str(certs / "actor_token"),
        "TEAMHOI_AUTH_TOKEN": "tok-2",
        "TEAMHOI_ITERATIONS": "5",
        "PATH": "/bin",
    }
    s = ServiceSettings.from_env(environ=env)
    assert sorted(scrub_credentials(env)) == [
        "TEAMHOI_ACTOR_TOKEN_FILE",
        "TEAMHOI_AUTH_TOKEN",
        "TEAMHOI_REDIS_PASSWORD",
        "TEAMHOI_REDIS_URL",
        "TEAMHOI_REDIS_USER",
    ]
    assert env == {"TEAMHOI_ITERATIONS": "5", "PATH": "/bin"}
    assert s.auth_token == "tok-2" and s.redis_url == "redis://learner:pw-1@redis:6379/0"
    assert s.caller_tokens()[Role.ACTOR] == (certs / "actor_token").read_text()


def test_make_certs_refuses_to_overwrite(certs):
    before = (certs / "actor_token").read_text()
    r = subprocess.run(["bash", "deploy/make-certs.sh", str(certs)], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 1 and "already holds certificates" in r.stderr
    assert (certs / "actor_token").read_text() == before
    assert {stat.S_IMODE(p.stat().st_mode) for p in certs.iterdir()} == {0o600}
    assert not (certs / "ca.key").exists()  # no one can sign another certificate
    text = (certs / "redis_users.acl").read_text()
    assert "user default on nopass resetkeys resetchannels -@all +ping" in text  # compose's health check only
    assert not [p for p in certs.glob("*password") if p.read_text().strip() in text]


def test_local_run_processes_get_only_their_secrets(ray_session, tiny_cfg, tmp_path):
    """A supervised local run with its own ACL'd redis-server trains to its end; the learner
    and discriminator children's environments hold their own Redis user and the callers'
    tokens, none of the other roles' passwords, and the actors' settings only theirs."""
    from services.run.launcher import ServiceRun

    iterations = 3
    cfg = tiny_cfg(tmp_path / "run", iterations=iterations)
    run = ServiceRun(
        cfg, ServiceSettings(key_prefix="lp-run"), [[1, 2]], run_dir=tmp_path / "run", manage_ray=False, supervised=True
    )
    try:
        run.start()
        run.run_until(iterations, timeout_s=400)
        creds = run.settings.credentials
        envs = {k: svc.env for k, svc in run.supervisor.services.items()}
        actor_settings = run.settings.for_role(Role.ACTOR)
        admin_password = run.redis.password
        r = redis_lib.Redis.from_url(run.redis.url_for(Role.ACTOR))
        assert int(r.get("lp-run:policy:latest")) == iterations
        _denied(lambda: r.set("lp-run:policy:latest", 0))
    finally:
        run.stop()
    assert run.learner.counters.updates == iterations
    assert set(envs) == {"learner", "discriminator"}
    for kind, env in envs.items():
        assert env["TEAMHOI_REDIS_URL"].startswith(f"redis://{kind}:"), redis_url_without_secret(
            env["TEAMHOI_REDIS_URL"]
        )
        values = "\n".join(env.values())
        others = [r for r, pw in creds.redis_passwords.items() if pw in values and r.value != kind]
        assert not others, others
        assert admin_password not in values  # not the admin's
        assert {v for k, v in env.items() if k.endswith("_TOKEN")} == set(creds.tokens.values())
        assert "TEAMHOI_AUTH_TOKEN" not in env  # services call nothing
    assert actor_settings.auth_token == creds.tokens[Role.ACTOR] and not actor_settings.credentials
    assert actor_settings.redis_url.startswith("redis://actor:")
    assert (tmp_path / "run" / ".auth_token").read_text() == creds.tokens[Role.OPERATOR]


def _compose_settings(service: str, certs: Path) -> ServiceSettings:
    """A compose service's settings as its `python -m services.*` reads them: the environment
    docker-compose.yml gives it, each /run/secrets/<name> at the file make-certs.sh wrote."""
    import sys

    from services.run.serve import CLUSTER_DEFAULTS

    sys.path.insert(0, str(REPO / "deploy"))
    try:
        from compose_file import load_compose
    finally:
        sys.path.pop(0)
    compose = load_compose(REPO / "docker-compose.yml", {"TEAMHOI_SECRETS": str(certs)})
    mounted = {name: compose["secrets"][name]["file"] for name in compose["services"][service]["secrets"]}
    env = {
        var: mounted[value.removeprefix("/run/secrets/")] if value.startswith("/run/secrets/") else value
        for var, value in compose["services"][service]["environment"].items()
    }
    return ServiceSettings.from_env(CLUSTER_DEFAULTS, environ=env)


def test_a_compose_learner_replica_holds_what_its_chunk_ingress_serves_with_and_nothing_more(certs):
    """A learner-group follower of the compose file serves the actors' SubmitChunk for its env
    groups (docs/services.md "Sharded ingress"): the actors' token is the only caller token it
    accepts (it answers no Register or Status, so no launcher or operator token), it serves the
    learner's very certificate (learner_group.ingress_tls), binds every interface of its
    container, and holds no Redis password and no CA. A discriminator follower serves nothing:
    the group secret is all it holds."""
    from services.update.learner_group import ingress_tls

    replica = _compose_settings("learner-replica", certs)
    learner = _compose_settings("learner", certs)
    assert replica.caller_tokens() == {Role.ACTOR: (certs / "actor_token").read_text().strip()}
    assert replica.credentials.group_secret == (certs / "group_secret").read_text().strip()
    assert repr(replica.credentials) == "RunCredentials(tokens=['actor'], redis_passwords=[], group_secret=set)"
    assert replica.redis_url is None and replica.tls.ca is None
    assert ingress_tls(learner.tls.certificate_sha256(), replica) == (replica.tls, "")
    assert replica.learner_address.rpartition(":")[0] == "0.0.0.0"
    disc = _compose_settings("discriminator-replica", certs)
    assert repr(disc.credentials) == "RunCredentials(tokens=[], redis_passwords=[], group_secret=set)"
    assert disc.caller_tokens() is None and not disc.tls.cert
