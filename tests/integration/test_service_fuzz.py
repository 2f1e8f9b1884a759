"""Hostile input against a live learner and a live discriminator (docs/reliability.md).

Both services run as their own processes (`python -m services.learner|discriminator`, the
compose entry points) on loopback against a real redis-server. Hypothesis generates at least
1,000 malformed or hostile messages per service: random bytes, truncated protos, enormous
declared shapes, wrong dtypes, huge team sizes, future versions, extreme finite values,
NaN, unknown fields, unregistered or overlong ids, oversized / reserved metric maps, register
floods, messages above the size limit, calls without the token or with a wrong one. Every one must be refused with INVALID_ARGUMENT,
FAILED_PRECONDITION, RESOURCE_EXHAUSTED or UNAUTHENTICATED; afterwards each service is alive,
SERVING, and its resident memory grew by less than MEMORY_BOUND_MIB.

To leave no message that could be valid, the fuzzing actor's group `n1` is filled to its
buffer cap first (a message that survives every check is then RESOURCE_EXHAUSTED), every
mutated chunk carries a new sequence number (never a DUPLICATE), and the actor cap is reached
with placeholder actors that each delivered a chunk (a registration that never delivered would
make room for a new one; with every slot held by a delivering actor any new registration is
RESOURCE_EXHAUSTED).
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
from pathlib import Path

import grpc
import lz4.block
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.weights.redis_server import RedisServer, free_port
from services.wire.codec import ChunkMeta, amp_to_proto, chunk_to_proto
from services.wire.grpc_util import DISCRIMINATOR_SERVICE, LEARNER_SERVICE, check_health, wait_healthy
from services.wire.proto import service_pb2, tensor_pb2

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
EXAMPLES = 1000  # hostile messages per service (hypothesis examples)
MEMORY_BOUND_MIB = 64
MAX_ACTORS = 4
TOKEN = "fuzz-token"
ALLOWED = {
    grpc.StatusCode.INVALID_ARGUMENT,
    grpc.StatusCode.FAILED_PRECONDITION,
    grpc.StatusCode.RESOURCE_EXHAUSTED,
    grpc.StatusCode.UNAUTHENTICATED,
}
FLOAT_COLUMNS = (
    "obs_proprio",
    "obs_object",
    "obs_goal",
    "obs_teammates",
    "actions",
    "log_probs",
    "values",
    "task_rewards",
    "style_rewards",
    "rewards",
    "bootstrap_values",
    "table_pose",
    "agent_roots",
    "hand_vectors",
)
AMP_FLOAT_COLUMNS = (
    "amp_frames",
    "amp_history",
    "amp_reset_frames",
    "np_dist_frames",
    "np_dist_history",
    "np_dist_reset",
)
_FLOAT_DTYPES = {tensor_pb2.DTYPE_FLOAT32: np.float32, tensor_pb2.DTYPE_FLOAT64: np.float64}


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


class Live:
    """One service process and a raw-bytes channel to it."""

    def __init__(self, kind: str, proc: subprocess.Popen, address: str):
        self.kind, self.proc, self.address = kind, proc, address
        from services.wire.auth import client_channel

        self.channel = client_channel(
            address, [("grpc.max_send_message_length", 64 << 20), ("grpc.max_receive_message_length", 64 << 20)], TOKEN
        )
        svc = "teamhoi.v1.Learner" if kind == "learner" else "teamhoi.v1.Discriminator"
        submit = "SubmitChunk" if kind == "learner" else "SubmitWindows"
        self.methods = {name: self.channel.unary_unary(f"/{svc}/{name}") for name in ("Register", "Submit", "Status")}
        self.methods["Submit"] = self.channel.unary_unary(f"/{svc}/{submit}")
        # intruders: no token, a wrong token
        self.intruders = [client_channel(address, None), client_channel(address, None, "not-the-token")]
        self.intruder_methods = [
            {
                name: ch.unary_unary(f"/{svc}/{m}")
                for name, m in (("Register", "Register"), ("Submit", submit), ("Status", "Status"))
            }
            for ch in self.intruders
        ]
        self.sent = 0
        self.codes: dict[str, int] = {}

    def call(self, method: str, payload: bytes, intruder: int | None = None):
        self.sent += 1
        fn = self.methods[method] if intruder is None else self.intruder_methods[intruder][method]
        return fn(payload, timeout=30)

    def refused(self, method: str, payload: bytes, intruder: int | None = None) -> None:
        with pytest.raises(grpc.RpcError) as e:
            self.call(method, payload, intruder)
        code = e.value.code()
        self.codes[code.name] = self.codes.get(code.name, 0) + 1
        assert code in ALLOWED, f"{self.kind} {method}: {code.name} {e.value.details()}"


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    from teamhoi.config import load_config
    from teamhoi.rl.rollout import Sampler

    run = tmp_path_factory.mktemp("fuzz")
    cfg = load_config("smoke", None, ["torch_threads=1"])
    sampler = Sampler(cfg, num_envs=2)
    result = sampler.collect()
    groups = [(f"n{g.team_size}/{g.table}", g.team_size, g.table) for g in sampler.groups]
    with RedisServer() as redis:
        procs = {}
        env = dict(
            os.environ,
            PYTHONUNBUFFERED="1",
            TEAMHOI_REDIS_URL=redis.url,
            TEAMHOI_METRICS_HOST="127.0.0.1",
            TEAMHOI_LEARNER_METRICS_PORT="0",
            TEAMHOI_DISCRIMINATOR_METRICS_PORT="0",
            TEAMHOI_MAX_ACTORS=str(MAX_ACTORS),
            TEAMHOI_ACTOR_TIMEOUT_S="3600",
            TEAMHOI_AUTH_TOKEN=TOKEN,
        )
        addresses = {}
        for kind in ("learner", "discriminator"):
            addresses[kind] = f"127.0.0.1:{free_port()}"
            env[f"TEAMHOI_{kind.upper()}_ADDRESS"] = addresses[kind]
        logs = {}
        for kind in ("learner", "discriminator"):
            logs[kind] = open(run / f"{kind}.log", "w")  # a file, not a pipe nobody drains
            procs[kind] = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    f"services.{kind}",
                    "--preset",
                    "smoke",
                    "--set",
                    "torch_threads=1",
                    "--output",
                    str(run),
                ],
                cwd=REPO,
                env=env,
                stdout=logs[kind],
                stderr=subprocess.STDOUT,
            )
        try:
            wait_healthy(addresses["learner"], LEARNER_SERVICE, timeout_s=120)
            wait_healthy(addresses["discriminator"], DISCRIMINATOR_SERVICE, timeout_s=120)
            lives = {k: Live(k, procs[k], addresses[k]) for k in procs}
            yield lives, result, groups
        finally:
            for p in procs.values():
                p.terminate()
            for p in procs.values():
                try:
                    p.communicate(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
            for f in logs.values():
                f.close()


def register_request(actor: str, groups) -> bytes:
    req = service_pb2.RegisterRequest(actor_id=actor, incarnation=0)
    for name, n, table in groups:
        req.groups.add(env_group=name, team_size=n, num_envs=2, table=table)
    return req.SerializeToString()


def prepare(lv: Live, result, groups) -> None:
    """Register the fuzzing actor (+ placeholders up to the actor cap) and fill group n1's buffer."""
    lv.call("Register", register_request("fuzz-0", groups))
    chunk = result.chunks[0]
    rounds = 1 if lv.kind == "learner" else 1 + 8  # max_policy_lag + 1 (+ InputLimits.max_future_rounds)
    for r in range(rounds):
        meta = ChunkMeta("fuzz-0", groups[0][0], sequence=0)
        c = dataclasses.replace(chunk, policy_version=r)
        msg = chunk_to_proto(c, meta) if lv.kind == "learner" else amp_to_proto(c, meta)
        reply = service_pb2.SubmitReply.FromString(lv.call("Submit", msg.SerializeToString()))
        assert reply.outcome == service_pb2.SUBMIT_ACCEPTED
    for i in range(1, MAX_ACTORS):
        lv.call("Register", register_request(f"placeholder-{i}", groups))
        meta = ChunkMeta(f"placeholder-{i}", groups[0][0], sequence=0)
        c = dataclasses.replace(chunk, policy_version=0)
        msg = chunk_to_proto(c, meta) if lv.kind == "learner" else amp_to_proto(c, meta)
        lv.call("Submit", msg.SerializeToString())  # delivered: its slot is never given to a newcomer
    lv.refused("Register", register_request("one-too-many", groups))  # the cap holds
    lv.sent = 0


def base_message(lv: Live, result, groups, sequence: int, compress: bool = False):
    """The first chunk as the actor sends it; uncompressed (compress=False) so that value
    mutations edit the elements themselves."""
    meta = ChunkMeta("fuzz-0", groups[0][0], sequence=sequence)
    chunk = result.chunks[0]
    return (
        chunk_to_proto(chunk, meta, compress=compress)
        if lv.kind == "learner"
        else amp_to_proto(chunk, meta, compress=compress)
    )


KINDS = (
    "random_bytes",
    "truncated",
    "huge_rank",
    "huge_dims",
    "wrong_dtype",
    "team_size",
    "future_version",
    "extreme_value",
    "nan",
    "unknown_field",
    "unregistered",
    "long_id",
    "metrics",
    "register_flood",
    "register_groups",
    "register_bad_team",
    "data_length",
    "oversized",
    "no_token",
    "wrong_token",
    "lz4_bomb",
    "lz4_garbage",
    "object_state",
)


def hostile(lv: Live, result, groups, kind: str, a: int, b: int, x: float, blob: bytes) -> tuple[str, bytes]:
    """One hostile (method, payload) from the drawn parameters."""
    msg = base_message(lv, result, groups, sequence=1 + a % 1000, compress=kind.startswith("lz4"))
    cols = [c for c in (FLOAT_COLUMNS if lv.kind == "learner" else AMP_FLOAT_COLUMNS) if getattr(msg, c).data]
    col = getattr(msg, cols[b % len(cols)])
    if kind == "random_bytes":
        return ("Submit", "Register")[a % 2], blob
    if kind == "truncated":
        data = msg.SerializeToString()
        return "Submit", data[: (a * 7919) % max(1, len(data) - 1)]
    if kind == "huge_rank":
        col.shape.extend([1] * (5 + (a * 131) % 200_000))
    elif kind == "huge_dims":
        col.shape[b % len(col.shape)] = (1 << (20 + a % 43)) + b
    elif kind == "wrong_dtype":
        col.dtype = [d for d in range(0, 12) if d != col.dtype][a % 11]
    elif kind == "team_size":
        msg.team_size = 3 + (a * 104729) % (2**31 - 4)
    elif kind == "future_version":
        v = 9 + (a * 7) % (2**62)
        msg.id.policy_version = v
        if lv.kind == "learner":
            msg.policy_version = v
    elif kind in ("extreme_value", "nan"):
        dt = _FLOAT_DTYPES[col.dtype]
        arr = np.frombuffer(col.data, dtype=dt).copy()
        arr[a % arr.size] = dt(np.nan) if kind == "nan" else dt(np.sign(x or 1.0) * 3e38 * (0.01 + abs(x) % 1))
        col.data = arr.tobytes()
    elif kind == "lz4_bomb":  # a compressed tensor decoding far beyond its declared shape
        col.data = lz4.block.compress(bytes((1 + a % 16) << 20), store_size=False)
    elif kind == "lz4_garbage":  # a corrupt, truncated or trailing-junk LZ4 block
        variant = a % 3
        col.data = (
            blob
            if variant == 0
            else col.data[: max(1, len(col.data) // 2)]
            if variant == 1
            else col.data + blob[:1] + b"x"
        )
    elif kind == "object_state":
        if lv.kind == "learner":
            variant = a % 3
            if variant == 0:  # a perimeter index beyond the table's 64 points
                roll = np.frombuffer(msg.rim_roll.data, dtype=np.uint8).copy()
                roll[a % roll.size] = 64 + b % 192
                msg.rim_roll.data = roll.tobytes()
            elif variant == 1:  # the object token sent beside the state it is rebuilt from
                msg.obs_object.CopyFrom(msg.obs_goal)
            else:
                msg.table = ["../../../etc/passwd", "nope", "square.yaml", ""][b % 4]
        else:  # reset frames that disagree with the dones
            msg.amp_reset_frames.shape[0] = msg.amp_reset_frames.shape[0] + 1 + b % 3
    elif kind == "unknown_field":
        return "Submit", msg.SerializeToString() + bytes([0xF8, 0x3E]) + bytes([a % 128]) + blob[:0]
    elif kind == "unregistered":
        msg.id.actor_id = f"intruder-{a}"
    elif kind == "long_id":
        msg.id.actor_id = "x" * (200 + a % 20_000)
    elif kind == "metrics":
        if lv.kind == "learner":
            variant = a % 5
            if variant == 0:
                for i in range(300 + b % 3000):
                    msg.rollout_metrics[f"m{i}"] = 1.0
            elif variant == 1:
                msg.rollout_metrics["ppo/kl"] = 0.0  # would overwrite the learner's statistic
            elif variant == 2:
                msg.rollout_metrics["reward/task"] = float("nan")
            elif variant == 3:  # episode ends that would steer the snapshot selection
                msg.episode_end_r_form.extend([0.5, (float("nan"), 1e9, -x - 1.0)[b % 3]])
            else:
                msg.episode_end_r_form.extend([1.0] * (129 + b % 10_000))
        else:
            msg.team_size = 1000 + a % 10**9
    elif kind == "register_flood":
        return "Register", register_request(f"flood-{a}", groups)
    elif kind == "register_groups":
        return "Register", register_request("fuzz-0", [(f"g{i}", 1, "square") for i in range(65 + b % 500)])
    elif kind == "register_bad_team":
        return "Register", register_request("fuzz-0", [(groups[0][0], 17 + a % (2**31 - 20), "square")])
    elif kind == "data_length":
        col.data = col.data[: max(0, len(col.data) - 1 - a % 64)]
    elif kind in ("no_token", "wrong_token"):
        return "Status", service_pb2.StatusRequest().SerializeToString()
    elif kind == "oversized":
        return "Submit", b"\x00" * (5 << 20)  # above the derived limit (4 MiB floor for smoke)
    return "Submit", msg.SerializeToString()


def _fuzz(lv: Live, result, groups):
    prepare(lv, result, groups)
    for _ in range(50):  # warm-up: gRPC buffers, allocator arenas
        lv.refused("Submit", os.urandom(64))
    lv.sent = 0
    rss0 = rss_mib(lv.proc.pid)
    half: list[float] = []

    @settings(
        max_examples=EXAMPLES, deadline=None, database=None, derandomize=True, suppress_health_check=list(HealthCheck)
    )
    @given(
        kind=st.sampled_from(KINDS),
        a=st.integers(0, 2**31),
        b=st.integers(0, 2**16),
        x=st.floats(-1e6, 1e6, allow_nan=False),
        blob=st.binary(max_size=512),
    )
    def one(kind, a, b, x, blob):
        method, payload = hostile(lv, result, groups, kind, a, b, x, blob)
        if kind in ("no_token", "wrong_token"):  # a valid message (Status) from someone without the token
            lv.refused(("Status", "Register", "Submit")[a % 3], payload, intruder=int(kind == "wrong_token"))
            assert lv.codes.get("UNAUTHENTICATED")
        else:
            lv.refused(method, payload)
        if lv.sent == EXAMPLES // 2:
            half.append(rss_mib(lv.proc.pid))
        assert lv.proc.poll() is None, f"{lv.kind} died (exit {lv.proc.returncode})"

    t0 = time.perf_counter()
    one()
    elapsed = time.perf_counter() - t0
    growth = rss_mib(lv.proc.pid) - rss0
    print(
        f"\n{lv.kind}: {lv.sent} hostile messages in {elapsed:.1f} s, refusals {lv.codes}, "
        f"RSS {rss0:.0f} MiB -> {half[0]:.0f} MiB after {EXAMPLES // 2} -> {rss0 + growth:.0f} MiB "
        f"(+{growth:.1f} MiB)"
    )
    assert lv.sent >= EXAMPLES
    assert lv.proc.poll() is None
    assert check_health(lv.address, "") == "SERVING"
    status = service_pb2.ServiceStatus.FromString(lv.call("Status", service_pb2.StatusRequest().SerializeToString()))
    assert status.healthy and status.updates == 0 and status.chunks_invalid > 0
    assert growth < MEMORY_BOUND_MIB, f"{lv.kind} RSS grew {growth:.1f} MiB"


def test_fuzz_learner(live):
    lives, result, groups = live
    _fuzz(lives["learner"], result, groups)


def test_fuzz_discriminator(live):
    lives, result, groups = live
    _fuzz(lives["discriminator"], result, groups)
