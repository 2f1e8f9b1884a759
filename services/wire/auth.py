"""Let no one in (docs/reliability.md "Authentication", "Least privilege"): a bearer token on
every gRPC call, each token a role's with the methods that role may call, TLS, and the
secrets' sources.

- Server: `TokenAuthInterceptor` answers UNAUTHENTICATED to every call that lacks the metadata
  `authorization: Bearer <token>` or carries a token of no role it knows (compared in
  constant time), and PERMISSION_DENIED to a known token calling a method its role may not
  (services.wire.credentials.GRPC_RIGHTS). `grpc.health.v1.Health/Check` is exempt: it
  reveals only SERVING / NOT_SERVING and orchestrators' probes cannot send metadata.
- Client: `client_channel` sends the token as gRPC call credentials on a TLS channel when a CA
  is given; without TLS only to a loopback address (this host), and refuses before it
  connects to send a token in plaintext anywhere else (`PlaintextTokenRefused`).
- Tokens: `$TEAMHOI_AUTH_TOKEN[_FILE]` is a process's own; a service reads the tokens it
  accepts by role from `$TEAMHOI_<ROLE>_TOKEN[_FILE]` (credentials.RunCredentials); local mode
  draws every role's per run, so it needs no set-up.
- TLS: server certificate and key files (`$TEAMHOI_TLS_CERT`, `$TEAMHOI_TLS_KEY`), clients
  verify with `$TEAMHOI_TLS_CA` (deploy/make-certs.sh makes them for docker-compose.yml).
  A learner group's replicas serve the learner's certificate (its identity: `certificate_sha256`)
  and a client verifies one against the learner's name (`client_channel(tls_name=...)`,
  docs/services.md "Sharded ingress").
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import os
import ssl
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import grpc

from services.wire.credentials import GRPC_CALLERS, GRPC_RIGHTS, Role, secret_from_env

HEADER = "authorization"
EXEMPT_METHODS = frozenset({"/grpc.health.v1.Health/Check"})


class PlaintextTokenRefused(ValueError):
    """A bearer token would have been sent unencrypted to another host."""


class TlsUnavailable(ValueError):
    """A server's TLS certificate or key cannot be served (unreadable, not PEM, not a pair)."""


def token_from_env(environ=os.environ) -> str | None:
    """$TEAMHOI_AUTH_TOKEN, else the stripped content of $TEAMHOI_AUTH_TOKEN_FILE, else None."""
    return secret_from_env("TEAMHOI_AUTH_TOKEN", environ)


def target_host(address: str) -> str:
    """The host of a gRPC target HOST:PORT (dns:///, ipv4:, ipv6: and IPv6 brackets removed):
    the name a TLS client verifies the server's certificate against."""
    host = address.rpartition(":")[0] if ":" in address else address
    for scheme in ("dns:///", "ipv4:", "ipv6:"):
        if host.startswith(scheme):
            host = host[len(scheme) :]
    return host.strip("[]")


def is_loopback(address: str) -> bool:
    """Whether a gRPC target HOST:PORT (or unix:...) names this host: 127.0.0.0/8, ::1,
    localhost. Other names are not resolved: what they resolve to can change."""
    if address.startswith(("unix:", "unix-abstract:")):
        return True
    host = target_host(address)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class TlsFiles:
    cert: str | None = None  # server certificate chain (PEM)
    key: str | None = None  # server private key (PEM)
    ca: str | None = None  # what clients trust (PEM)

    @classmethod
    def from_env(cls, environ=os.environ) -> TlsFiles:
        t = cls(environ.get("TEAMHOI_TLS_CERT"), environ.get("TEAMHOI_TLS_KEY"), environ.get("TEAMHOI_TLS_CA"))
        if bool(t.cert) != bool(t.key):
            raise ValueError("$TEAMHOI_TLS_CERT and $TEAMHOI_TLS_KEY must be set together")
        return t

    def server_credentials(self) -> grpc.ServerCredentials | None:
        """None without a certificate; TlsUnavailable (one line: the files and why) when the
        files cannot be read, are not PEM, or the key is not the certificate's: gRPC itself
        would only fail at the first handshake."""
        if not self.cert:
            return None
        if not self.key:
            raise TlsUnavailable(f"TLS: certificate {self.cert} without a key ($TEAMHOI_TLS_KEY)")
        try:
            cert, key = Path(self.cert).read_bytes(), Path(self.key).read_bytes()
            # the pair checked by OpenSSL (a password callback: never a prompt for an encrypted key)
            ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER).load_cert_chain(self.cert, self.key, password=lambda: b"")
        except OSError as exc:  # ssl.SSLError is one
            why = f"{exc.strerror} ({exc.filename})" if exc.filename else (exc.strerror or str(exc))
            raise TlsUnavailable(f"TLS: cannot serve with certificate {self.cert} and key {self.key}: {why}") from None
        return grpc.ssl_server_credentials([(key, cert)])

    def certificate_sha256(self) -> str:
        """SHA-256 (hex) of the server certificate (the chain's first, DER), "" without one: the
        identity a learner group's replicas share (docs/services.md "Sharded ingress")."""
        if not self.cert:
            return ""
        begin, end = "-----BEGIN CERTIFICATE-----", "-----END CERTIFICATE-----"
        try:
            pem = Path(self.cert).read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise TlsUnavailable(f"TLS: cannot read certificate {self.cert}: {exc}") from None
        start, stop = pem.find(begin), pem.find(end)
        if start < 0 or stop < start:
            raise TlsUnavailable(f"TLS: {self.cert} holds no PEM certificate")
        try:
            der = ssl.PEM_cert_to_DER_cert(pem[start : stop + len(end)])
        except ValueError as exc:
            raise TlsUnavailable(f"TLS: {self.cert}: {exc}") from None
        return hashlib.sha256(der).hexdigest()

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
    """Serves a call whose token is a role's in `tokens` and whose method that role may call.

    `tokens` maps caller roles to their tokens; a token shared by several roles has the rights
    of all of them (`shared`: one token for every caller, in-process tests)."""

    def __init__(self, tokens: Mapping[Role, str]):
        if not tokens or not all(tokens.values()):
            raise ValueError("TokenAuthInterceptor: no tokens, or an empty one")
        unknown = set(tokens) - set(GRPC_CALLERS)
        if unknown:
            raise ValueError(f"TokenAuthInterceptor: {sorted(r.value for r in unknown)} call no gRPC method")
        self._expected = [(role, f"Bearer {token}".encode()) for role, token in tokens.items()]
        self._no_token = _deny("authorization: missing; send the metadata 'authorization: Bearer <token>'")
        self._bad_token = _deny("authorization: wrong token")

    @staticmethod
    def shared(token: str) -> TokenAuthInterceptor:
        return TokenAuthInterceptor({role: token for role in GRPC_CALLERS})

    def roles_of(self, sent: bytes) -> list[Role]:
        # every comparison runs (constant time per token), whichever matches
        return [role for role, expected in self._expected if hmac.compare_digest(sent, expected)]

    def intercept_service(self, continuation, handler_call_details):
        method = handler_call_details.method
        if method in EXEMPT_METHODS:
            return continuation(handler_call_details)
        sent = None
        for key, value in handler_call_details.invocation_metadata or ():
            if key == HEADER:
                sent = value
                break
        if sent is None:
            return self._no_token
        roles = self.roles_of(sent.encode() if isinstance(sent, str) else sent)
        if not roles:
            return self._bad_token
        if not any(method in GRPC_RIGHTS[role] for role in roles):
            allowed = sorted(set().union(*(GRPC_RIGHTS[r] for r in roles)))
            return _forbid(
                f"authorization: the {'/'.join(r.value for r in roles)} token may not call {method} "
                f"(it may call {', '.join(allowed)})"
            )
        return continuation(handler_call_details)


def _forbid(message: str):
    def handler(request, context):
        context.abort(grpc.StatusCode.PERMISSION_DENIED, message)

    return grpc.unary_unary_rpc_method_handler(handler)


class _TokenClientInterceptor(grpc.UnaryUnaryClientInterceptor):
    def __init__(self, token: str):
        self._metadata = ((HEADER, f"Bearer {token}"),)

    def intercept_unary_unary(self, continuation, client_call_details, request):
        metadata = tuple(client_call_details.metadata or ()) + self._metadata
        details = (
            client_call_details._replace(metadata=metadata)
            if hasattr(client_call_details, "_replace")
            else _CallDetails(
                client_call_details.method,
                client_call_details.timeout,
                metadata,
                client_call_details.credentials,
                client_call_details.wait_for_ready,
                client_call_details.compression,
            )
        )
        return continuation(details, request)


@dataclass(frozen=True)
class _CallDetails(grpc.ClientCallDetails):
    method: str
    timeout: float | None
    metadata: tuple | None
    credentials: object
    wait_for_ready: bool | None
    compression: object


def client_channel(
    address: str, options, token: str | None = None, tls: TlsFiles | None = None, tls_name: str | None = None
) -> grpc.Channel:
    """A channel to a service: TLS when `tls.ca` is set, the token on every call when given.

    With TLS the token travels as gRPC call credentials (which gRPC itself sends only over a
    secure channel); without, only to a loopback address: a token for another host over
    plaintext is refused here, before any connection (PlaintextTokenRefused).
    `tls_name`: the name the server's certificate must carry, when not `address`'s host: a
    learner replica at an address it was handed presents the learner's certificate and is
    verified as the learner (the chain against the CA as always; never unverified)."""
    creds = tls.channel_credentials() if tls is not None else None
    if creds is not None:
        if token:
            creds = grpc.composite_channel_credentials(creds, grpc.access_token_call_credentials(token))
        if tls_name:
            options = list(options or []) + [("grpc.ssl_target_name_override", tls_name)]
        return grpc.secure_channel(address, creds, options=options)
    if token and not is_loopback(address):
        raise PlaintextTokenRefused(
            f"refusing to send the bearer token in plaintext to {address}: set $TEAMHOI_TLS_CA (the CA of the "
            "service's certificate, deploy/make-certs.sh) or dial a loopback address"
        )
    channel = grpc.insecure_channel(address, options=options)
    if token:
        channel = grpc.intercept_channel(channel, _TokenClientInterceptor(token))
    return channel
