"""`teamhoi status --learner HOST:PORT [--discriminator HOST:PORT]` or `teamhoi status --run DIR`:
a run's state.

`--run DIR` first prints what the run folder's checkpoint index says (teamhoi.train.
checkpoint_index): `finished I/I` with the final checkpoint, `interrupted at I/N` with the
newest, or `running`; a finished or interrupted run (and a single-process run, which has no
services) is reported from it alone, exit 0.

`--run DIR` takes the addresses from the run folder's `services.json` (kept current by the
launcher: a restarted service's new pid and incarnation) and, for a local run, the token from
`DIR/.auth_token` (owner-only) when $TEAMHOI_AUTH_TOKEN is not set.

Asks each service's Status RPC twice, `--interval` seconds apart, and prints its health,
versions, update count, registered actors and their env groups, chunk counters, the
samples/s between the two answers and the statistics of the last update. Exit 1 when a
service cannot be reached or reports its update loop failed. The services live in
`services/`; this command imports them only when it runs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

from teamhoi.train.checkpoint_index import read_index


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--run",
        default=None,
        metavar="DIR",
        help="a run folder: addresses from its services.json (instead of --learner/--discriminator)",
    )
    parser.add_argument(
        "--learner",
        default=None,
        metavar="HOST:PORT",
        help="the learner's gRPC address (compose: learner:50051 from inside the compose network)",
    )
    parser.add_argument(
        "--discriminator",
        default=None,
        metavar="HOST:PORT",
        help="also the discriminator's (compose: discriminator:50052)",
    )
    parser.add_argument(
        "--interval",
        type=float,
        default=2.0,
        help="seconds between the two Status calls that give samples/s (default 2)",
    )
    parser.add_argument("--timeout", type=float, default=10.0, help="deadline of one Status call in seconds")
    parser.add_argument("--stats", type=int, default=12, help="statistics of the last update to print (0 = none)")


def _address(text: str, flag: str) -> str:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise SystemExit(f"teamhoi status: {flag} {text!r} is not HOST:PORT")
    return text


def _ask(name: str, address: str, timeout_s: float, token: str | None = None):

    # deferred: the services (grpc, redis, torch...): heavy, loaded only where this runs
    from services.wire.auth import TlsFiles, client_channel, token_from_env
    from services.wire.credentials import secret_from_env
    from services.wire.proto import service_pb2, service_pb2_grpc

    # The services refuse calls without a caller's token (docs/reliability.md): the operator's,
    # $TEAMHOI_OPERATOR_TOKEN[_FILE] (or $TEAMHOI_AUTH_TOKEN[_FILE]); TLS with $TEAMHOI_TLS_CA.
    token = token or token_from_env() or secret_from_env("TEAMHOI_OPERATOR_TOKEN")
    with client_channel(address, options=[], token=token, tls=TlsFiles.from_env()) as channel:
        stub = (service_pb2_grpc.LearnerStub if name == "learner" else service_pb2_grpc.DiscriminatorStub)(channel)
        return stub.Status(
            service_pb2.StatusRequest(history_from=-1, include_groups=True, include_round=True), timeout=timeout_s
        )


def describe(name: str, address: str, first, second, dt: float, max_stats: int) -> list[str]:
    """The printed lines of one service from two Status answers `dt` seconds apart."""
    rate = (second.samples - first.samples) / dt if dt > 0 else float("nan")
    upd_rate = (second.updates - first.updates) / dt * 60 if dt > 0 else float("nan")
    state = "healthy" if second.healthy else f"FAILED: {second.error}"
    lines = [
        f"{name} {address}: {state}, version {second.version}, updates {second.updates} "
        f"({upd_rate:.1f}/min), samples {second.samples} ({rate:.1f}/s over {dt:.1f} s), metrics :{second.metrics_port}",
        f"  actors registered {second.registered_actors} (timed out {second.actors_timed_out}), buffered chunks "
        f"{second.buffered_chunks}; chunks accepted {second.chunks_accepted}, duplicate {second.chunks_duplicate}, "
        f"stale {second.chunks_stale}, invalid {second.chunks_invalid}",
    ]
    groups: dict[str, list[str]] = {}
    for item in second.registered_groups:
        actor, _, group = item.partition("/")
        groups.setdefault(actor, []).append(group)
    if groups:
        lines.append("  groups: " + "; ".join(f"{a}: {', '.join(g)}" for a, g in groups.items()))
    if second.HasField("round_state"):
        from services.update.round_state import round_state_from_proto  # with the services (_ask)

        lines.append("  " + round_state_from_proto(second.round_state).describe())
    stats = json.loads(second.stats_json or "{}")
    if stats and max_stats:
        keys = sorted(stats)[:max_stats]
        shown = " | ".join(
            f"{k} {stats[k]:.4g}" if isinstance(stats[k], float) and math.isfinite(stats[k]) else f"{k} {stats[k]}"
            for k in keys
        )
        more = f" (+{len(stats) - len(keys)} more)" if len(stats) > len(keys) else ""
        lines.append(f"  last update: {shown}{more}")
    return lines


def from_run_folder(run_dir: str) -> tuple[list[tuple[str, str]], str | None]:
    """(service, address) of a run folder's services.json, and its local token (or None)."""

    path = Path(run_dir) / "services.json"
    if not path.is_file():
        raise SystemExit(
            f"teamhoi status: --run {run_dir}: no services.json (not a distributed run folder, or it "
            "has not started yet)"
        )
    where = json.loads(path.read_text())
    targets = []
    for name in ("learner", "discriminator"):
        entry = where.get(name)
        if entry:
            print(f"{name}: pid {entry.get('pid')}, incarnation {entry.get('incarnation')}, {entry['address']}")
            targets.append((name, entry["address"]))
    token_file = Path(run_dir) / ".auth_token"
    token = None
    if not os.environ.get("TEAMHOI_AUTH_TOKEN") and token_file.is_file():
        token = token_file.read_text().strip()
    return targets, token


def run_folder_state(run_dir: str) -> tuple[str | None, list[str]]:
    """(the run's state in its checkpoint index, the lines saying it): how far the run got,
    its newest checkpoint (teamhoi.train.checkpoint_index). (None, []) without an index."""
    from teamhoi.train.checkpoint_index import newest_checkpoint

    index = read_index(run_dir)
    if index is None:
        return None, []
    newest = newest_checkpoint(run_dir)
    done = newest.iteration if newest else 0
    total = index.iterations if index.iterations is not None else "?"
    where = f"{'final' if index.state == 'finished' else 'newest'} checkpoint {newest.path if newest else 'none'}"
    if index.state == "finished":
        line = f"run {run_dir} ({index.mode or '?'}): finished {done}/{total}, {where}"
    elif index.state == "interrupted":
        line = f"run {run_dir} ({index.mode or '?'}): interrupted at {done}/{total}, {where}; continue it with --resume"
    else:
        line = f"run {run_dir} ({index.mode or '?'}): running, {where} (iteration {done}/{total})"
    return index.state, [line]


def _why(exc: Exception) -> str:
    """A grpc.RpcError's status code (unreachable, deadline), else the exception's type."""
    code = getattr(exc, "code", None)
    return f"{code()}" if callable(code) else type(exc).__name__


def run(args: argparse.Namespace) -> int:
    token = None
    if args.run:
        state, lines = run_folder_state(args.run)
        for line in lines:
            print(line)
        # A run that is over has no services to ask; a single-process run never has any.
        if state in ("finished", "interrupted") or (
            state is not None and not (Path(args.run) / "services.json").is_file()
        ):
            return 0
        targets, token = from_run_folder(args.run)
    else:
        if not args.learner:
            raise SystemExit("teamhoi status: give --learner HOST:PORT or --run DIR")
        targets = [("learner", _address(args.learner, "--learner"))]
        if args.discriminator:
            targets.append(("discriminator", _address(args.discriminator, "--discriminator")))
    code = 0
    firsts = {}
    t0 = time.monotonic()
    for name, address in targets:
        try:
            firsts[name] = _ask(name, address, args.timeout, token)
        except Exception as exc:  # grpc.RpcError: unreachable, deadline
            print(f"{name} {address}: unreachable ({_why(exc)})")
            code = 1
    time.sleep(max(0.0, args.interval))
    dt = time.monotonic() - t0
    for name, address in targets:
        if name not in firsts:
            continue
        try:
            second = _ask(name, address, args.timeout, token)
        except Exception as exc:
            print(f"{name} {address}: unreachable ({_why(exc)})")
            code = 1
            continue
        for line in describe(name, address, firsts[name], second, dt, args.stats):
            print(line)
        if not second.healthy:
            code = 1
    return code
