"""Least privilege (docs/reliability.md "Least privilege"): the roles of a run, what each may
do, and every secret of a run by role, in one place.

Roles: `actor` (rollout actors), `learner`, `discriminator` (the two services), `launcher`
(`teamhoi train`, which watches the services and hands the actors their credentials),
`operator` (`teamhoi status`, a person's redis-cli).

- gRPC (`GRPC_RIGHTS`): every call carries its role's bearer token; a service maps the token
  to the role(s) it belongs to and serves only the methods those roles may call (actors
  Register/Submit, the launcher and operators Status). Health checks need no token.
- Redis (`redis_acl_rules`): one ACL user per role. Actors read and subscribe to the weights
  and count their own incarnations; the learner writes only the policy and the run keys, the
  discriminator only its weights; the launcher writes the run keys; operators read.
  `default` is the admin of a private local server, or answers only PING (compose health check).
- Secrets: `RunCredentials` holds the tokens and Redis passwords a process knows (its repr
  names roles, never a value); `from_env` reads `$TEAMHOI_<ROLE>_TOKEN[_FILE]` and
  `$TEAMHOI_<ROLE>_REDIS_PASSWORD[_FILE]` (a `_FILE` variable names a mounted secret).
  `python -m services.wire.credentials write DIR` draws a set for docker-compose.yml
  (deploy/make-certs.sh calls it): one file per secret and the Redis ACL file with SHA-256
  hashes only, so the Redis container never holds a password.

Standard library only: deploy/make-certs.sh runs it on a host without the project's
dependencies.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import secrets
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from urllib.parse import parse_qsl, quote, urlencode, urlsplit, urlunsplit


class Role(str, Enum):  # noqa: UP042 (StrEnum's str() and format() differ from this one's)
    ACTOR = "actor"
    LEARNER = "learner"
    DISCRIMINATOR = "discriminator"
    LAUNCHER = "launcher"
    OPERATOR = "operator"


_LEARNER = "/teamhoi.v1.Learner/"
_DISCRIMINATOR = "/teamhoi.v1.Discriminator/"
# The gRPC methods each caller role may call (full method names, proto/teamhoi/v1/service.proto).
# The services themselves call no gRPC method (they talk through Redis), so they hold no token.
GRPC_RIGHTS: dict[Role, frozenset[str]] = {
    Role.ACTOR: frozenset(
        {_LEARNER + "Register", _LEARNER + "SubmitChunk", _DISCRIMINATOR + "Register", _DISCRIMINATOR + "SubmitWindows"}
    ),
    Role.LAUNCHER: frozenset({_LEARNER + "Status", _DISCRIMINATOR + "Status"}),
    Role.OPERATOR: frozenset({_LEARNER + "Status", _DISCRIMINATOR + "Status"}),
}
GRPC_CALLERS = tuple(GRPC_RIGHTS)

# Commands of the Redis users (services/weights/weight_store.py, run_state.py, actor/worker.py
# use no others; redis-py's connection set-up is AUTH, and its CLIENT SETINFO may fail).
_READ = ("+get", "+exists", "+zrange", "+zrangebyscore", "+ping")
_TRANSACTION = ("+multi", "+exec", "+discard")
_WRITE = ("+set", "+del", "+zadd", "+zrem", "+publish")


def redis_acl_rules(role: Role, prefix: str) -> tuple[str, ...]:
    """The ACL rules of `role`'s Redis user for the key prefix `prefix` (Redis >= 7:
    `%R~` read-only key patterns, `(...)` selectors)."""
    p = prefix
    base = ("resetkeys", "resetchannels", "-@all")
    if role is Role.ACTOR:
        # read + subscribe to both weight sets; its own incarnation counter (actor/worker.py)
        return (
            base
            + (f"%R~{p}:policy:*", f"%R~{p}:discriminator:*", f"&{p}:policy:announce", f"&{p}:discriminator:announce")
            + _READ
            + _TRANSACTION
            + ("+subscribe", "+unsubscribe")
            + (f"(~{p}:actor:* +incr +incrby)",)
        )
    if role is Role.LEARNER:
        # writes the policy; clears the run keys of an earlier run at a fresh start (serve.py)
        return base + (f"~{p}:policy:*", f"~{p}:run:*", f"&{p}:policy:announce") + _READ + _TRANSACTION + _WRITE
    if role is Role.DISCRIMINATOR:
        # writes its weights; reads the policy's round (a resumed discriminator) and the run keys
        return (
            base
            + (f"~{p}:discriminator:*", f"%R~{p}:policy:*", f"%R~{p}:run:*", f"&{p}:discriminator:announce")
            + _READ
            + _TRANSACTION
            + _WRITE
        )
    if role is Role.LAUNCHER:
        # publishes the actor count and "done" (run_state.py); reads the rest
        return base + (f"~{p}:run:*", f"%R~{p}:*") + _READ + _TRANSACTION + ("+set", "+del")
    if role is Role.OPERATOR:
        return (
            base
            + (f"%R~{p}:*", f"&{p}:*")
            + _READ
            + ("+subscribe", "+unsubscribe", "+type", "+strlen", "+zcard", "+ttl")
        )
    raise ValueError(f"no Redis rules for role {role!r}")


def new_secret() -> str:
    """A random token / password (256 bits, URL-safe: usable inside a redis:// URL)."""
    return secrets.token_urlsafe(32)


GROUP_SECRET_VAR = "TEAMHOI_GROUP_SECRET"


def _token_var(role: Role) -> str:
    return f"TEAMHOI_{role.name}_TOKEN"


def _redis_var(role: Role) -> str:
    return f"TEAMHOI_{role.name}_REDIS_PASSWORD"


def secret_from_env(var: str, environ: Mapping[str, str] = os.environ) -> str | None:
    """$VAR, else the stripped content of the file named by $VAR_FILE (a mounted secret), else None."""
    value = environ.get(var)
    if value:
        return value
    path = environ.get(var + "_FILE")
    if not path:
        return None
    try:
        text = Path(path).read_text().strip()
    except OSError as exc:
        raise ValueError(f"${var}_FILE: cannot read {path}: {exc.strerror}") from None
    if not text:
        raise ValueError(f"${var}_FILE: {path} is empty")
    return text


@dataclass(frozen=True)
class RunCredentials:
    """The secrets of a run this process knows, by role. Its repr names the roles only."""

    tokens: Mapping[Role, str] = field(default_factory=dict)  # gRPC bearer tokens of caller roles
    redis_passwords: Mapping[Role, str] = field(default_factory=dict)  # Redis ACL users' passwords
    # The learner groups' secret (services/update/learner_group.py signs every rendezvous value
    # and message with a key derived from it): the two services and their followers only.
    group_secret: str | None = None

    def __repr__(self) -> str:
        return (
            f"RunCredentials(tokens={sorted(r.value for r in self.tokens)}, "
            f"redis_passwords={sorted(r.value for r in self.redis_passwords)}, "
            f"group_secret={'set' if self.group_secret else None})"
        )

    __str__ = __repr__

    @classmethod
    def generate(cls) -> RunCredentials:
        """Fresh secrets for every role (local mode: per run, known to this process only)."""
        return cls({r: new_secret() for r in GRPC_CALLERS}, {r: new_secret() for r in Role}, new_secret())

    @classmethod
    def from_env(cls, environ: Mapping[str, str] = os.environ) -> RunCredentials:
        tokens = {r: v for r in GRPC_CALLERS if (v := secret_from_env(_token_var(r), environ))}
        passwords = {r: v for r in Role if (v := secret_from_env(_redis_var(r), environ))}
        return cls(tokens, passwords, secret_from_env(GROUP_SECRET_VAR, environ))

    def only(self, tokens=(), redis_passwords=(), group_secret: bool = False) -> RunCredentials:
        """The subset another process needs (what it does not use it does not get)."""
        return RunCredentials(
            {r: self.tokens[r] for r in tokens if r in self.tokens},
            {r: self.redis_passwords[r] for r in redis_passwords if r in self.redis_passwords},
            self.group_secret if group_secret else None,
        )

    def environment(self) -> dict[str, str]:
        """The variables that give a child process these credentials (from_env reads them)."""
        env = {_token_var(r): v for r, v in self.tokens.items()}
        env.update({_redis_var(r): v for r, v in self.redis_passwords.items()})
        if self.group_secret:
            env[GROUP_SECRET_VAR] = self.group_secret
        return env

    def __bool__(self) -> bool:
        return bool(self.tokens or self.redis_passwords or self.group_secret)


def credential_variables() -> tuple[str, ...]:
    """Every variable RunCredentials.from_env reads (for the compose checks)."""
    names = [_token_var(r) for r in GRPC_CALLERS] + [_redis_var(r) for r in Role] + [GROUP_SECRET_VAR]
    return tuple(names + [n + "_FILE" for n in names])


def redis_url_as(url: str, user: str, password: str) -> str:
    """`url` with its user and password replaced (redis[s]://user:password@host:port/db?query)."""
    parts = urlsplit(url)
    host = parts.hostname or ""
    if ":" in host:
        host = f"[{host}]"
    netloc = f"{quote(user, safe='')}:{quote(password, safe='')}@{host}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit((parts.scheme, netloc, parts.path, parts.query, parts.fragment))


def redis_url_without_secret(url: str | None) -> str:
    """A Redis URL fit for logs, files, reprs and exception texts: its password (in the
    authority or a `password=` query field) replaced by ***, the user name kept ("" for None)."""
    if not url:
        return ""
    u = urlsplit(url)
    pairs = parse_qsl(u.query, keep_blank_values=True)
    query = (
        urlencode([(k, "***" if k == "password" else v) for k, v in pairs], safe="*")
        if any(k == "password" for k, _ in pairs)
        else u.query
    )  # e.g. ssl_ca_certs=/path kept as written
    netloc = u.netloc
    if u.password is not None:
        host = f"{u.hostname}:{u.port}" if u.port else (u.hostname or "")
        netloc = f"{u.username or ''}:***@{host}"
    return urlunsplit((u.scheme, netloc, u.path, query, u.fragment))


def sha256_hex(password: str) -> str:
    return hashlib.sha256(password.encode()).hexdigest()


def acl_file_text(credentials: RunCredentials, prefix: str, admin_password: str | None = None) -> str:
    """A Redis ACL file: one user per role with a password in `credentials` (SHA-256 hashes
    only), and `default`: the admin (every right) with `admin_password`, else a user that can
    only PING, which a health check may send unauthenticated."""
    lines = []
    if admin_password:
        lines.append(f"user default on #{sha256_hex(admin_password)} ~* &* +@all")
    else:
        lines.append("user default on nopass resetkeys resetchannels -@all +ping")
    for role in Role:
        password = credentials.redis_passwords.get(role)
        if password:
            lines.append(
                " ".join(["user", role.value, "on", f"#{sha256_hex(password)}", *redis_acl_rules(role, prefix)])
            )
    return "\n".join(lines) + "\n"


def _write_private(path: Path, text: str) -> None:
    """A new file only its owner can read; an existing one is never replaced."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(text)


# File names of `write` (docker-compose.yml's `secrets:` name them).
def token_file(role: Role) -> str:
    return f"{role.value}_token"


def redis_password_file(role: Role) -> str:
    return f"redis_{role.value}_password"


ACL_FILE = "redis_users.acl"
# The learner groups' secret, the Ray token, Grafana's admin password (no role of this module's).
OTHER_SECRETS = ("group_secret", "ray_token", "grafana_admin_password")


def write_secrets(directory: Path, prefix: str = "teamhoi") -> list[Path]:
    """Draw the secrets of a compose deployment into `directory` (created, owner-only):
    a token per caller role, a Redis password per role, the Redis ACL file (hashes), the Ray
    token and Grafana's admin password. Refuses to overwrite an existing file."""
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    taken = [
        p.name
        for p in directory.iterdir()
        if p.name
        in {ACL_FILE, *OTHER_SECRETS} | {token_file(r) for r in GRPC_CALLERS} | {redis_password_file(r) for r in Role}
    ]
    if taken:
        raise FileExistsError(
            f"{directory} already holds secrets ({', '.join(sorted(taken))}); remove them to draw new ones"
        )
    creds = RunCredentials.generate()
    written = []
    for role, token in creds.tokens.items():
        _write_private(directory / token_file(role), token)
        written.append(directory / token_file(role))
    for role, password in creds.redis_passwords.items():
        _write_private(directory / redis_password_file(role), password)
        written.append(directory / redis_password_file(role))
    _write_private(directory / ACL_FILE, acl_file_text(creds, prefix))
    written.append(directory / ACL_FILE)
    for name in OTHER_SECRETS:
        _write_private(directory / name, new_secret())  # no newline: Ray and Grafana read the file as is
        written.append(directory / name)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m services.wire.credentials", description="draw the secrets of a docker-compose.yml deployment"
    )
    sub = parser.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("write", help="tokens, Redis passwords, the Redis ACL file, the Ray token, Grafana's password")
    w.add_argument("directory")
    w.add_argument(
        "--prefix",
        default=os.environ.get("TEAMHOI_KEY_PREFIX", "teamhoi"),
        help="the Redis key prefix the ACL rules name ($TEAMHOI_KEY_PREFIX, default teamhoi)",
    )
    args = parser.parse_args(argv)
    try:
        written = write_secrets(Path(args.directory), args.prefix)
    except (FileExistsError, OSError) as exc:
        print(f"credentials: {exc}", file=sys.stderr)
        return 1
    print(f"credentials: wrote {len(written)} secrets to {args.directory} (owner-only)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
