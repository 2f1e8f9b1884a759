"""Let no one in (docs/reliability.md "Authentication"): a shared token on every gRPC call,
optional TLS, and the secrets' sources.

- Server: `TokenAuthInterceptor` answers UNAUTHENTICATED to every call that lacks the metadata
  `authorization: Bearer <token>` (compared in constant time). `grpc.health.v1.Health/Check`
  is exempt: it reveals only SERVING / NOT_SERVING and orchestrators' probes cannot send
  metadata.
- Client: `client_channel` adds the header to every call (and uses TLS when a CA is given).
- Token: `$TEAMHOI_AUTH_TOKEN`, or the file named by `$TEAMHOI_AUTH_TOKEN_FILE` (a mounted
  secret); local mode draws a random one per run (`new_secret`), so it needs no set-up.
- TLS: server certificate and key files (`$TEAMHOI_TLS_CERT`, `$TEAMHOI_TLS_KEY`), clients
  verify with `$TEAMHOI_TLS_CA`.
"""

from __future__ import annotations

import hmac
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

import grpc

HEADER = "authorization"
EXEMPT_METHODS = frozenset({"/grpc.health.v1.Health/Check"})


def new_secret() -> str:
    """A random token / password (256 bits, URL-safe: usable inside a redis:// URL)."""
    return secrets.token_urlsafe(32)


def token_from_env(environ=os.environ) -> str | None:
    """$TEAMHOI_AUTH_TOKEN, else the stripped content of $TEAMHOI_AUTH_TOKEN_FILE, else None."""
    token = environ.get("TEAMHOI_AUTH_TOKEN")
    if token:
        return token
    path = environ.get("TEAMHOI_AUTH_TOKEN_FILE")
    if path:
        text = Path(path).read_text().strip()
        if not text:
            raise ValueError(f"$TEAMHOI_AUTH_TOKEN_FILE: {path} is empty")
        return text
    return None


@dataclass(frozen=True)
class TlsFiles:
    cert: str | None = None  # server certificate chain (PEM)
    key: str | None = None  # server private key (PEM)
    ca: str | None = None  # what clients trust (PEM)

    @classmethod
    def from_env(cls, environ=os.environ) -> "TlsFiles":
        t = cls(environ.get("TEAMHOI_TLS_CERT"), environ.get("TEAMHOI_TLS_KEY"), environ.get("TEAMHOI_TLS_CA"))
        if bool(t.cert) != bool(t.key):
            raise ValueError("$TEAMHOI_TLS_CERT and $TEAMHOI_TLS_KEY must be set together")
        return t

    def server_credentials(self) -> grpc.ServerCredentials | None:
        if not self.cert:
            return None
        return grpc.ssl_server_credentials([(Path(self.key).read_bytes(), Path(self.cert).read_bytes())])

    def channel_credentials(self) -> grpc.ChannelCredentials | None:
        if not self.ca:
            return None
        return grpc.ssl_channel_credentials(root_certificates=Path(self.ca).read_bytes())


def _deny(message: str):
    # A client-streaming handler: gRPC runs it as soon as the call's metadata has arrived,
    # before any request message is read; a unary one would first receive the whole request
    # (up to the message limit) just to refuse it (issue 32 item 5).
    def handler(request_iterator, context):
        context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

    return grpc.stream_unary_rpc_method_handler(handler)


class TokenAuthInterceptor(grpc.ServerInterceptor):
    def __init__(self, token: str):
        if not token:
            raise ValueError("TokenAuthInterceptor: empty token")
        self._expected = f"Bearer {token}".encode()
        self._no_token = _deny("authorization: missing; send the metadata 'authorization: Bearer <token>'")
        self._bad_token = _deny("authorization: wrong token")

    def intercept_service(self, continuation, handler_call_details):
        if handler_call_details.method in EXEMPT_METHODS:
            return continuation(handler_call_details)
        sent = None
        for key, value in handler_call_details.invocation_metadata or ():
            if key == HEADER:
                sent = value
                break
        if sent is None:
            return self._no_token
        if not hmac.compare_digest(sent.encode() if isinstance(sent, str) else sent, self._expected):
            return self._bad_token
        return continuation(handler_call_details)


class _TokenClientInterceptor(grpc.UnaryUnaryClientInterceptor):
    def __init__(self, token: str):
        self._metadata = ((HEADER, f"Bearer {token}"),)

    def intercept_unary_unary(self, continuation, client_call_details, request):
        metadata = tuple(client_call_details.metadata or ()) + self._metadata
        details = client_call_details._replace(metadata=metadata) if hasattr(client_call_details, "_replace") \
            else _CallDetails(client_call_details.method, client_call_details.timeout, metadata,
                              client_call_details.credentials, client_call_details.wait_for_ready,
                              client_call_details.compression)
        return continuation(details, request)


@dataclass(frozen=True)
class _CallDetails(grpc.ClientCallDetails):
    method: str
    timeout: float | None
    metadata: tuple | None
    credentials: object
    wait_for_ready: bool | None
    compression: object


def client_channel(address: str, options, token: str | None = None, tls: TlsFiles | None = None) -> grpc.Channel:
    """A channel to a service: TLS when `tls.ca` is set, the token on every call when given."""
    creds = tls.channel_credentials() if tls is not None else None
    channel = grpc.secure_channel(address, creds, options=options) if creds is not None \
        else grpc.insecure_channel(address, options=options)
    if token:
        channel = grpc.intercept_channel(channel, _TokenClientInterceptor(token))
    return channel
