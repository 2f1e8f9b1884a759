"""gRPC plumbing shared by the services: options, health checking, clients, error mapping."""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent import futures

import grpc
from google.protobuf import message_factory
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from services.wire.auth import TokenAuthInterceptor, client_channel
from services.wire.codec import ChunkValidationError

LEARNER_SERVICE = "teamhoi.v1.Learner"
DISCRIMINATOR_SERVICE = "teamhoi.v1.Discriminator"


def channel_options(max_message_bytes: int) -> list[tuple[str, int]]:
    """Explicit limits both ways (the defaults, 4 MB receive, are smaller than a chunk)."""
    return [
        ("grpc.max_send_message_length", int(max_message_bytes)),
        ("grpc.max_receive_message_length", int(max_message_bytes)),
        ("grpc.keepalive_time_ms", 30_000),
        ("grpc.keepalive_timeout_ms", 10_000),
        # A restarted service (supervisor, compose) is back within seconds: reconnect at most
        # 1 s apart, not gRPC's default back-off of up to 120 s (docs/reliability.md).
        ("grpc.initial_reconnect_backoff_ms", 200),
        ("grpc.min_reconnect_backoff_ms", 200),
        ("grpc.max_reconnect_backoff_ms", 1000),
    ]


def make_server(
    max_message_bytes: int, workers: int, caller_tokens=None, max_concurrent_rpcs: int | None = None
) -> grpc.Server:
    """A gRPC server; with `caller_tokens` (role -> token, ServiceSettings.caller_tokens) every
    call but health checks must carry a role's token and call a method of that role (auth.py).
    `max_concurrent_rpcs`: calls beyond it are answered RESOURCE_EXHAUSTED at once, which
    bounds the requests held in memory to it x `max_message_bytes`."""
    return grpc.server(
        futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="grpc"),
        # No SO_REUSEPORT (gRPC's default on Linux): no other process can bind the port beside
        # the service and take a share of its calls (and their tokens).
        options=channel_options(max_message_bytes) + [("grpc.so_reuseport", 0)],
        interceptors=[TokenAuthInterceptor(caller_tokens)] if caller_tokens else None,
        maximum_concurrent_rpcs=max_concurrent_rpcs,
    )


def bind(server: grpc.Server, address: str, tls=None) -> tuple[str, int]:
    """Bind a port ("host:0" picks a free one), TLS when `tls` (auth.TlsFiles) has a
    certificate; returns (host, bound port)."""
    host = address.rpartition(":")[0]
    creds = tls.server_credentials() if tls is not None else None
    port = server.add_secure_port(address, creds) if creds is not None else server.add_insecure_port(address)
    if port == 0:
        raise RuntimeError(f"gRPC could not bind {address}")
    return host, port


def add_health(server: grpc.Server, service_name: str) -> health.HealthServicer:
    """grpc.health.v1 with the overall status and the named service, both SERVING."""
    servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(servicer, server)
    for name in ("", service_name):
        servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    return servicer


def set_not_serving(servicer: health.HealthServicer, service_name: str) -> None:
    for name in ("", service_name):
        servicer.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)


def check_health(address: str, service_name: str = "", timeout_s: float = 5.0, tls=None) -> str:
    """Health status name (SERVING, NOT_SERVING, ...) of a service at `address` (no token
    needed: health checks are exempt, auth.EXEMPT_METHODS)."""
    with client_channel(address, None, tls=tls) as ch:
        stub = health_pb2_grpc.HealthStub(ch)
        reply = stub.Check(health_pb2.HealthCheckRequest(service=service_name), timeout=timeout_s)
        return health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)


def wait_healthy(address: str, service_name: str, timeout_s: float = 30.0, tls=None) -> None:
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        try:
            if check_health(address, service_name, timeout_s=2.0, tls=tls) == "SERVING":
                return
        except grpc.RpcError as exc:
            last = exc
        time.sleep(0.1)
    raise TimeoutError(f"{service_name} at {address} not SERVING after {timeout_s:.0f} s ({last})")


def abort_invalid(context: grpc.ServicerContext, err: ChunkValidationError):
    """INVALID_ARGUMENT with the field in the message (and in trailing metadata)."""
    context.set_trailing_metadata((("teamhoi-invalid-field", err.field),))
    context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(err))


RETRY_AFTER_KEY = "teamhoi-retry-after-ms"


def abort_retry_after(context: grpc.ServicerContext, message: str, retry_after_s: float):
    """RESOURCE_EXHAUSTED that is back-pressure, not a refusal: the trailing metadata says
    after how long the same message may be sent again (`retry_after_s`)."""
    context.set_trailing_metadata(((RETRY_AFTER_KEY, str(max(1, int(retry_after_s * 1000)))),))
    context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, message)


def retry_after_s(exc: grpc.RpcError) -> float | None:
    """The back-off a RESOURCE_EXHAUSTED answer asks for (`abort_retry_after`), or None for
    any other error (a cap refusal is not retried: sending it again cannot succeed)."""
    if not isinstance(exc, grpc.Call) or exc.code() != grpc.StatusCode.RESOURCE_EXHAUSTED:
        return None
    for k, v in exc.trailing_metadata() or ():
        if k == RETRY_AFTER_KEY:
            try:
                return max(0.001, int(v) / 1000.0)
            except ValueError:
                return None
    return None


class _Undecodable:
    """Stands in for a request whose bytes are not a valid protobuf of the method's type."""

    def __init__(self, type_name: str, error: Exception):
        self.type_name = type_name
        self.error = error


def _tolerant_parser(cls):
    def parse(data: bytes):
        try:
            return cls.FromString(data)
        except (DecodeError, ValueError, RuntimeError) as exc:  # truncated, random bytes, bad UTF-8
            return _Undecodable(cls.DESCRIPTOR.full_name, exc)

    return parse


def _refusing_undecodable(fn: Callable):
    def handler(request, context):
        if isinstance(request, _Undecodable):
            context.set_trailing_metadata((("teamhoi-invalid-field", "message"),))
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT, f"message: not a valid {request.type_name} protobuf ({request.error})"
            )
        return fn(request, context)

    return handler


def add_unary_service(server: grpc.Server, file_descriptor, service: str, bodies: dict[str, Callable]) -> None:
    """Register the unary methods of `service` (a service of the proto file `file_descriptor`)
    with bodies `fn(request, context)`.

    Unlike the generated add_*Servicer_to_server, bytes that do not parse as the request type
    (random, truncated) are answered INVALID_ARGUMENT naming the field "message", not
    INTERNAL: a malformed message is the sender's fault (docs/services.md "gRPC contract")."""
    desc = file_descriptor.services_by_name[service]
    missing = set(desc.methods_by_name) ^ set(bodies)
    if missing:
        raise ValueError(f"add_unary_service({service}): methods {sorted(missing)} differ from the proto")
    handlers = {}
    for name, method in desc.methods_by_name.items():
        req_cls = message_factory.GetMessageClass(method.input_type)
        resp_cls = message_factory.GetMessageClass(method.output_type)
        handlers[name] = grpc.unary_unary_rpc_method_handler(
            _refusing_undecodable(bodies[name]),
            request_deserializer=_tolerant_parser(req_cls),
            response_serializer=resp_cls.SerializeToString,
        )
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(desc.full_name, handlers),))
