"""ndarray <-> proto codec with validation (proto/teamhoi/v1/tensor.proto, trajectory.proto).

Tensors travel as dtype + shape + raw little-endian bytes. Decoding validates everything a
learner would otherwise trip over much later, and raises `ChunkValidationError` naming the
field, so the gRPC servers can answer INVALID_ARGUMENT with a useful message:

- dtype: every column has one allowed dtype (float32, bool for `dones`);
- shape: each column's shape follows from (horizon T, num_envs E, team size n) and the
  configured widths (`ChunkSpec`);
- byte length matches prod(shape) * itemsize;
- values: float columns must be finite (a NaN reward would poison GAE and the advantage
  statistics of its whole team size, spec 8);
- team size: must be one the receiving service was configured for;
- value range: with `ChunkSpec.bounds`, every float column lies in the range its
  `Column.bound` symbol names (docs/reliability.md "Poisoning guard").

Lean forms (docs/services.md "wire format", teamhoi.rl.wire): a learner chunk carries the
object state instead of `obs_object` / `obs_teammates` (rebuilt here, exactly), an AMP
batch carries frames instead of windows (rebuilt here, exactly), and tensors may be
LZ4 blocks of the bytes, shuffled by significance or as they are (`Tensor.encoding`),
decoded into at most the checked size.

Memory: nothing is allocated from a declared size before it is checked. The rank is
compared before the shape list is read (a packed shape of millions of entries is refused
by its length alone), shapes before byte counts, byte counts before any array is built.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import lz4.block
import numpy as np

from services.wire.proto import tensor_pb2, trajectory_pb2
from teamhoi.rl.batch import RolloutChunk
from teamhoi.rl.columns import BY_NAME, COLUMNS, FIXED_SIZES, Column
from teamhoi.rl.wire import (
    OBJECT_STATE_COLUMNS,
    WindowFrames,
    frames_to_windows,
    perimeter_count,
    rebuild_object_columns,
    windows_to_frames,
)
from teamhoi.sim.tables import list_tables

# proto enum value <-> numpy dtype (always little-endian on the wire)
_DTYPES: dict[int, np.dtype] = {
    tensor_pb2.DTYPE_FLOAT32: np.dtype("<f4"),
    tensor_pb2.DTYPE_FLOAT64: np.dtype("<f8"),
    tensor_pb2.DTYPE_INT32: np.dtype("<i4"),
    tensor_pb2.DTYPE_INT64: np.dtype("<i8"),
    tensor_pb2.DTYPE_BOOL: np.dtype("bool"),
    tensor_pb2.DTYPE_UINT8: np.dtype("u1"),
    tensor_pb2.DTYPE_FLOAT16: np.dtype("<f2"),
}
_NATIVE: dict[np.dtype, np.dtype] = {dt: dt.newbyteorder("=") for dt in _DTYPES.values()}
_DTYPE_BY_KIND: dict[tuple[str, int], int] = {(dt.kind, dt.itemsize): code for code, dt in _DTYPES.items()}
_LZ4_ENCODINGS = (tensor_pb2.ENCODING_SHUFFLE_LZ4, tensor_pb2.ENCODING_LZ4)


class ChunkValidationError(ValueError):
    """A received message is malformed; `field` names the offending field."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f"{field_name}: {message}")
        self.field = field_name


def dtype_name(code: int) -> str:
    return tensor_pb2.DType.Name(code) if code in tensor_pb2.DType.values() else f"<unknown dtype {code}>"


# Both directions copy one byte plane at a time: numpy's strided 1-D byte copies are about
# 4x faster than its copy of the transposed (N, itemsize) byte matrix (measured, issue 36).


def shuffle_bytes(raw: np.ndarray) -> bytes:
    """(N,) array -> its bytes grouped by significance (byte 0 of every element, then byte 1...)."""
    size = raw.dtype.itemsize
    b = raw.view(np.uint8).reshape(-1, size)
    out = np.empty((size, b.shape[0]), dtype=np.uint8)
    for j in range(size):
        out[j] = b[:, j]
    return out.tobytes()


def unshuffle_bytes(data: bytes, itemsize: int) -> np.ndarray:
    """Inverse of `shuffle_bytes`: (itemsize x N) grouped bytes -> (N x itemsize) uint8."""
    b = np.frombuffer(data, dtype=np.uint8).reshape(itemsize, -1)
    out = np.empty((b.shape[1], itemsize), dtype=np.uint8)
    for j in range(itemsize):
        out[:, j] = b[j]
    return out


def ndarray_to_tensor(
    array: np.ndarray, out: tensor_pb2.Tensor | None = None, compress: bool = False
) -> tensor_pb2.Tensor:
    """Encode an ndarray (any supported dtype) as a Tensor message (C order, little-endian);
    `compress`: an LZ4 encoding (tensor.proto; `_smallest_cheap_encoding` picks which), lossless."""
    a = np.asarray(array)
    key = (a.dtype.kind, a.dtype.itemsize)
    if key not in _DTYPE_BY_KIND:
        raise TypeError(f"cannot encode dtype {a.dtype}; supported: {sorted(str(d) for d in _DTYPES.values())}")
    code = _DTYPE_BY_KIND[key]
    wire = _DTYPES[code]
    t = out if out is not None else tensor_pb2.Tensor()
    t.dtype = code
    del t.shape[:]
    t.shape.extend(int(s) for s in a.shape)
    flat = np.ascontiguousarray(a, dtype=wire).reshape(-1)
    t.encoding, t.data = _smallest_cheap_encoding(flat) if compress else (tensor_pb2.ENCODING_RAW, flat.tobytes())
    return t


# The shuffled block is sent only where it is at most this fraction of the better of the
# plain block and the raw bytes: its receiver pays one more pass over the tensor (the
# unshuffle, ~0.35 ms per MB here, about what receiving 0.35 MB more over gRPC costs), so a
# few per cent fewer bytes do not pay for it. On the bench's humanoid chunk (n = 8) the
# observations' shuffle saved 5 % (754 against 796 KB) for 0.34 us per agent-step of the
# learner's decode; the rewards' and values' 22 % are kept (issue 36).
SHUFFLE_WORTH = 0.9


def _smallest_cheap_encoding(flat: np.ndarray) -> tuple[int, bytes]:
    """(encoding, data) of a contiguous little-endian (N,) array for `ndarray_to_tensor(...,
    compress=True)`: the shuffled LZ4 block where it saves enough (SHUFFLE_WORTH), else the
    plain LZ4 block where it is smaller than the raw bytes, else the raw bytes. Lossless
    each way; the sender compresses twice (LZ4 compresses at several hundred MB/s: a few
    us per agent-step against the ~700 us an actor core spends sampling one)."""
    raw = flat.tobytes()
    plain = lz4.block.compress(raw, store_size=False)
    best_unshuffled = min(len(plain), len(raw))
    if flat.dtype.itemsize > 1:  # a one-byte tensor's shuffle is the identity
        shuffled = lz4.block.compress(shuffle_bytes(flat), store_size=False)
        if len(shuffled) <= SHUFFLE_WORTH * best_unshuffled:
            return tensor_pb2.ENCODING_SHUFFLE_LZ4, shuffled
    if len(plain) < len(raw):
        return tensor_pb2.ENCODING_LZ4, plain
    return tensor_pb2.ENCODING_RAW, raw


def _tensor_array(
    t: tensor_pb2.Tensor, field_name: str, nbytes: int, dt: np.dtype, shape: tuple[int, ...]
) -> np.ndarray:
    """The elements of a Tensor whose shape says `nbytes`, as a new native-order array of
    `shape` (RAW: length checked by the caller; LZ4: decoded into at most that many bytes,
    and exactly that many or refused). ENCODING_LZ4: the array is LZ4's output buffer (a
    bytearray, so writable), no copy; shuffled: one copy, the unshuffle's transpose writes
    the array itself (issue 36: the decode made three copies of every column)."""
    native = _NATIVE[dt]
    if t.encoding == tensor_pb2.ENCODING_RAW:
        return np.frombuffer(t.data, dtype=dt).reshape(shape).astype(native, copy=True)
    if t.encoding not in _LZ4_ENCODINGS:
        raise ChunkValidationError(
            field_name,
            f"unknown encoding {t.encoding}; expected ENCODING_RAW (0), ENCODING_SHUFFLE_LZ4 (1) or ENCODING_LZ4 (2)",
        )
    if nbytes == 0:
        return np.zeros(shape, dtype=native)
    try:  # LZ4's safe decoder: never writes beyond the nbytes the checked shape allows
        raw = lz4.block.decompress(t.data, uncompressed_size=nbytes, return_bytearray=True)
    except lz4.block.LZ4BlockError as e:
        raise ChunkValidationError(field_name, f"LZ4 block does not decode to {nbytes} bytes ({e})") from None
    if len(raw) != nbytes:
        raise ChunkValidationError(field_name, f"LZ4 block decodes to {len(raw)} bytes; expected exactly {nbytes}")
    if t.encoding == tensor_pb2.ENCODING_LZ4 or dt.itemsize == 1:
        return np.frombuffer(raw, dtype=dt).reshape(shape).astype(native, copy=False)
    return unshuffle_bytes(raw, dt.itemsize).view(dt).reshape(shape).astype(native, copy=False)


# Rows folded into this many blocks before the per-element min / max (`_column_min_max`).
_FOLD = 64


def _column_min_max(array: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum and maximum per element of the last axis of `array`. A reduction over the
    rows of a narrow (R, C) array runs R inner loops of length C; with the rows folded into
    g blocks (g divides R) it is one reduction over g long rows, then one over R / g rows of
    C: the same extrema (a min / max does not depend on the order it visits values in, and
    NaN propagates through both), 2-6x less CPU at C = 3..223 (issue 36)."""
    c = array.shape[-1]
    r = array.size // c
    g = math.gcd(r, _FOLD)
    blocks = array.reshape(g, -1)
    return blocks.min(axis=0).reshape(-1, c).min(axis=0), blocks.max(axis=0).reshape(-1, c).max(axis=0)


def _finite_and_in_range(array: np.ndarray, require_finite: bool, bounds) -> bool:
    """True when the float `array` is finite (if required) and within `bounds` (if given),
    judged from its minimum and maximum (per element of the last axis for per-element
    bounds): two read passes, no array-sized temporaries. NaN propagates through min / max
    and an infinity is a minimum or a maximum, so a non-finite min / max is exactly a
    non-finite array. False: the exact checks find and name the offending values.

    Ndarray methods and scalar comparisons (the same operands and promotions as before)
    instead of np.any / np.isfinite on 0-d results: a chunk has a dozen small columns, and
    numpy's per-call overhead was a measurable part of their decode (issue 36)."""
    if not array.size:
        return True
    if bounds is not None and (getattr(bounds[0], "ndim", 0) or getattr(bounds[1], "ndim", 0)):  # per element
        lo_seen, hi_seen = _column_min_max(array)
        if not (np.isfinite(lo_seen).all() and np.isfinite(hi_seen).all()):
            return False  # NaN compares False: the exact element-wise check judges
        return not ((lo_seen < bounds[0]).any() or (hi_seen > bounds[1]).any())
    lo_seen, hi_seen = array.min(), array.max()
    if not (math.isfinite(lo_seen) and math.isfinite(hi_seen)):
        return not require_finite and bounds is None
    return bounds is None or not (lo_seen < bounds[0] or hi_seen > bounds[1])


def tensor_to_ndarray(
    t: tensor_pb2.Tensor,
    field_name: str,
    expected_dtype: np.dtype | None = None,
    expected_shape: tuple[int, ...] | None = None,
    require_finite: bool = False,
    bounds: tuple[float, float] | None = None,
    max_rank: int = 8,
) -> np.ndarray:
    """Decode and validate one Tensor; raises ChunkValidationError naming `field_name`.

    `bounds` (low, high): every value must lie in [low, high] (float tensors); low / high are
    scalars or arrays over the last axis (one range per element)."""
    if t.dtype not in _DTYPES:
        raise ChunkValidationError(field_name, f"dtype {dtype_name(t.dtype)} is not a supported tensor dtype")
    dt = _DTYPES[t.dtype]
    if expected_dtype is not None and (dt.kind, dt.itemsize) != (
        (want := np.dtype(expected_dtype)).kind,
        want.itemsize,
    ):
        raise ChunkValidationError(field_name, f"dtype {dtype_name(t.dtype)} not allowed; expected {want.name}")
    rank = len(t.shape)  # before reading the list: a hostile shape may hold millions of entries
    want_rank = len(expected_shape) if expected_shape is not None else None
    if rank > max_rank or (want_rank is not None and rank != want_rank):
        raise ChunkValidationError(
            field_name, f"rank {rank}; expected {want_rank if want_rank is not None else f'<= {max_rank}'}"
        )
    shape = tuple(t.shape)  # Python ints (int64 on the wire)
    if expected_shape is not None:
        if shape != tuple(expected_shape):  # expected sizes are >= 0: a negative one differs
            raise ChunkValidationError(field_name, f"shape {shape} does not match expected {tuple(expected_shape)}")
    elif any(s < 0 for s in shape):
        raise ChunkValidationError(field_name, f"negative dimension in shape {shape}")
    nbytes = math.prod(shape) * dt.itemsize  # exact (Python ints): no int64 wrap-around
    if t.encoding == tensor_pb2.ENCODING_RAW and len(t.data) != nbytes:
        raise ChunkValidationError(
            field_name, f"{len(t.data)} data bytes for shape {shape} {dt.name}; expected {nbytes}"
        )
    array = _tensor_array(t, field_name, nbytes, dt, shape)
    if dt.kind == "b" and array.size and int(array.view(np.uint8).max()) > 1:
        raise ChunkValidationError(field_name, "bool tensor holds bytes other than 0 and 1")
    if array.dtype.kind != "f" or _finite_and_in_range(array, require_finite, bounds):
        return array
    # Something is off: the exact checks find it and name it.
    if require_finite and not np.isfinite(array).all():
        bad = int((~np.isfinite(array)).sum())
        raise ChunkValidationError(field_name, f"{bad} non-finite value(s) (NaN or inf)")
    if bounds is not None and array.dtype.kind == "f" and array.size:
        lo, hi = bounds
        if np.ndim(lo) == 0 and np.ndim(hi) == 0:
            amin, amax = float(array.min()), float(array.max())
            if amin < lo or amax > hi:
                raise ChunkValidationError(
                    field_name, f"values in [{amin:.6g}, {amax:.6g}] leave the allowed range [{lo:.6g}, {hi:.6g}]"
                )
        else:  # one range per element of the last axis (observation bounds of the body and task)
            bad = (array < lo) | (array > hi)
            if bad.any():
                flat = int(np.flatnonzero(bad)[0])
                j = flat % array.shape[-1]
                lo_j, hi_j = (
                    float(np.broadcast_to(lo, array.shape[-1:])[j]),
                    float(np.broadcast_to(hi, array.shape[-1:])[j]),
                )
                raise ChunkValidationError(
                    field_name,
                    f"{int(bad.sum())} value(s) leave their element's range, first element {j}: "
                    f"{float(array.reshape(-1)[flat]):.6g} not in [{lo_j:.6g}, {hi_j:.6g}]",
                )
    return array


@dataclass(frozen=True)
class ChunkSpec:
    """What a receiving service accepts: the team sizes it trains and the two config-dependent
    column widths (proprio P, action A); the fixed widths come from `teamhoi.rl.columns`."""

    team_sizes: tuple[int, ...]
    proprio_dim: int
    action_dim: int
    max_horizon: int = 4096
    max_num_envs: int = 65536
    # (low, high) per `Column.bound` symbol (services.wire.limits.value_bounds); None:
    # finiteness only (unit tests of the codec alone).
    bounds: dict[str, tuple[float, float]] | None = None
    max_id_chars: int = 128
    # The run's tables (envs.tables); empty: the tables of assets/tables (the codec's own tests).
    tables: tuple[str, ...] = ()

    def __post_init__(self):
        if not self.team_sizes or any(int(n) < 1 for n in self.team_sizes):
            raise ValueError(f"ChunkSpec.team_sizes must be non-empty positive ints, got {self.team_sizes}")
        for name in ("proprio_dim", "action_dim"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ChunkSpec.{name} must be >= 1, got {getattr(self, name)}")

    def sizes(self, T: int, E: int, n: int) -> dict[str, int]:
        """Values of the symbolic dimensions of `teamhoi.rl.columns` for one chunk."""
        return {**FIXED_SIZES, "T": T, "E": E, "n": n, "m": n - 1, "P": self.proprio_dim, "A": self.action_dim}

    def bound(self, column: Column) -> tuple[float, float] | None:
        if self.bounds is None or column.bound is None:
            return None
        return self.bounds[column.bound]


def expected_shape(column: Column, sizes: dict[str, int]) -> tuple[int, ...]:
    return tuple(sizes[s] for s in column.shape)


# The learner gets every required column; the AMP columns go to the discriminator service.
LEARNER_COLUMNS: tuple[Column, ...] = tuple(c for c in COLUMNS if not c.optional)
AMP_COLUMNS: tuple[Column, ...] = (BY_NAME["amp_windows"], BY_NAME["np_dist_windows"])
# A chunk that carries its object state travels with it instead of the two columns rebuilt
# from it (teamhoi.rl.wire); one without (not made by a sampler) sends the columns.
OBJECT_STATE: tuple[Column, ...] = tuple(BY_NAME[name] for name in OBJECT_STATE_COLUMNS)
REBUILT_FROM_STATE: tuple[Column, ...] = (BY_NAME["obs_object"], BY_NAME["obs_teammates"])
# The columns decoded as they are, in either form (fixed at import: comparing Column
# dataclasses per chunk was part of the decode's fixed cost, issue 36).
_DIRECT_COLUMNS: tuple[Column, ...] = tuple(c for c in COLUMNS if c not in REBUILT_FROM_STATE + OBJECT_STATE)


def learner_wire_columns(chunk: RolloutChunk) -> tuple[Column, ...]:
    """The columns `chunk_to_proto` sends for this chunk."""
    if any(getattr(chunk, c.name) is None for c in OBJECT_STATE):
        return LEARNER_COLUMNS
    return tuple(c for c in LEARNER_COLUMNS if c not in REBUILT_FROM_STATE) + OBJECT_STATE


def _assert_proto_matches_columns() -> None:
    """Every column must be a Tensor field of TrajectoryChunk (checked at import)."""
    proto_fields = set(trajectory_pb2.TrajectoryChunk.DESCRIPTOR.fields_by_name)
    missing = [c.name for c in COLUMNS if c.name not in proto_fields]
    if missing:
        raise RuntimeError(f"proto/teamhoi/v1/trajectory.proto lacks columns {missing} of teamhoi.rl.columns")


_assert_proto_matches_columns()


@dataclass(frozen=True)
class ChunkKey:
    """Dedup identity of a chunk (docs/services.md): (actor, env group, policy version, sequence)."""

    actor_id: str
    env_group: str
    policy_version: int
    sequence: int

    @classmethod
    def from_proto(cls, msg: trajectory_pb2.ChunkId) -> ChunkKey:
        return cls(msg.actor_id, msg.env_group, int(msg.policy_version), int(msg.sequence))


@dataclass
class ChunkMeta:
    """Sender-side identity fields that travel with a chunk."""

    actor_id: str
    env_group: str
    sequence: int = 0
    incarnation: int = 0


def _fill_id(msg_id: trajectory_pb2.ChunkId, meta: ChunkMeta, policy_version: int) -> None:
    msg_id.actor_id = meta.actor_id
    msg_id.env_group = meta.env_group
    msg_id.policy_version = int(policy_version)
    msg_id.sequence = int(meta.sequence)
    msg_id.incarnation = int(meta.incarnation)


def chunk_to_proto(
    chunk: RolloutChunk, meta: ChunkMeta, include_amp: bool = False, compress: bool = True
) -> trajectory_pb2.TrajectoryChunk:
    """Encode a RolloutChunk for the learner (AMP windows only when `include_amp`); every
    tensor LZ4-compressed when `compress` (ServiceSettings.wire_compression; `ndarray_to_tensor`)."""
    msg = trajectory_pb2.TrajectoryChunk()
    _fill_id(msg.id, meta, chunk.policy_version)
    msg.team_size = int(chunk.team_size)
    msg.table = str(chunk.table)
    msg.policy_version = int(chunk.policy_version)
    msg.discriminator_version = int(chunk.discriminator_version)
    msg.horizon = chunk.horizon
    msg.num_envs = chunk.num_envs
    for col in learner_wire_columns(chunk):
        ndarray_to_tensor(np.asarray(getattr(chunk, col.name), dtype=col.dtype), getattr(msg, col.name), compress)
    if include_amp:
        for col in AMP_COLUMNS:
            value = getattr(chunk, col.name)
            if value is not None:
                ndarray_to_tensor(np.asarray(value, dtype=col.dtype), getattr(msg, col.name), compress)
    return msg


def _check_header(field_prefix: str, team_size: int, horizon: int, num_envs: int, spec: ChunkSpec) -> None:
    if team_size not in spec.team_sizes:
        raise ChunkValidationError(
            f"{field_prefix}team_size", f"unknown team size {team_size}; this service trains {sorted(spec.team_sizes)}"
        )
    if not 1 <= horizon <= spec.max_horizon:
        raise ChunkValidationError(f"{field_prefix}horizon", f"{horizon} not in [1, {spec.max_horizon}]")
    if not 1 <= num_envs <= spec.max_num_envs:
        raise ChunkValidationError(f"{field_prefix}num_envs", f"{num_envs} not in [1, {spec.max_num_envs}]")


def _check_id(msg_id: trajectory_pb2.ChunkId, policy_version: int, max_chars: int = 128) -> None:
    for name in ("actor_id", "env_group"):
        value = getattr(msg_id, name)
        if not value:
            raise ChunkValidationError(f"id.{name}", "empty")
        if len(value) > max_chars:
            raise ChunkValidationError(f"id.{name}", f"{len(value)} characters; at most {max_chars}")
    if msg_id.policy_version != policy_version:
        raise ChunkValidationError(
            "id.policy_version", f"{msg_id.policy_version} differs from policy_version {policy_version}"
        )
    if policy_version < 0 or msg_id.sequence < 0:
        raise ChunkValidationError("id", f"negative policy_version {policy_version} or sequence {msg_id.sequence}")


def proto_to_chunk(msg: trajectory_pb2.TrajectoryChunk, spec: ChunkSpec) -> RolloutChunk:
    """Decode and fully validate a TrajectoryChunk (raises ChunkValidationError)."""
    if not msg.HasField("id"):
        raise ChunkValidationError("id", "missing")
    _check_id(msg.id, int(msg.policy_version), spec.max_id_chars)
    if len(msg.table) > spec.max_id_chars:
        raise ChunkValidationError("table", f"{len(msg.table)} characters; at most {spec.max_id_chars}")
    T, E, n = int(msg.horizon), int(msg.num_envs), int(msg.team_size)
    _check_header("", n, T, E, spec)
    if msg.discriminator_version < 0:
        raise ChunkValidationError("discriminator_version", f"negative ({msg.discriminator_version})")
    sizes = spec.sizes(T, E, n)
    arrays: dict[str, np.ndarray | None] = {}
    for col in _DIRECT_COLUMNS:
        if not msg.HasField(col.name):
            if col.optional:
                arrays[col.name] = None
                continue
            raise ChunkValidationError(col.name, "missing")
        arrays[col.name] = tensor_to_ndarray(
            getattr(msg, col.name),
            col.name,
            col.dtype,
            expected_shape(col, sizes),
            require_finite=True,
            bounds=spec.bound(col),
        )
    arrays.update(_decode_object_columns(msg, spec, sizes))
    return RolloutChunk(
        team_size=n,
        table=msg.table,
        policy_version=int(msg.policy_version),
        discriminator_version=int(msg.discriminator_version),
        **arrays,
    )


def _decode_object_columns(
    msg: trajectory_pb2.TrajectoryChunk, spec: ChunkSpec, sizes: dict[str, int]
) -> dict[str, np.ndarray | None]:
    """obs_object and obs_teammates: decoded, or rebuilt from the object state (then the
    state columns too); exactly one of the two forms must be present."""

    def decode(col: Column) -> np.ndarray:
        return tensor_to_ndarray(
            getattr(msg, col.name),
            col.name,
            col.dtype,
            expected_shape(col, sizes),
            require_finite=True,
            bounds=spec.bound(col),
        )

    sent = [c for c in OBJECT_STATE if msg.HasField(c.name)]
    if not sent:
        out: dict[str, np.ndarray | None] = {c.name: None for c in OBJECT_STATE}
        for col in REBUILT_FROM_STATE:
            if not msg.HasField(col.name):
                raise ChunkValidationError(col.name, f"missing (and no object state {list(OBJECT_STATE_COLUMNS)})")
            out[col.name] = decode(col)
        return out
    for col in OBJECT_STATE:
        if col not in sent:
            raise ChunkValidationError(
                col.name, f"missing (the object state needs all of {list(OBJECT_STATE_COLUMNS)})"
            )
    for col in REBUILT_FROM_STATE:
        if msg.HasField(col.name):
            raise ChunkValidationError(
                col.name, "sent together with the object state it is rebuilt from; send one of the two"
            )

    # The perimeter comes from the table's file: only the run's tables (which may be table
    # files by path, teamhoi.sim.tables) are read, never a path a chunk names.
    known = list(spec.tables) or list_tables()
    if msg.table not in known:
        raise ChunkValidationError("table", f"unknown table {msg.table[:40]!r}; known: {', '.join(known)}")
    out = {c.name: decode(c) for c in OBJECT_STATE}
    k = perimeter_count(msg.table)
    if out["rim_roll"].size and int(out["rim_roll"].max()) >= k:
        raise ChunkValidationError("rim_roll", f"perimeter index {int(out['rim_roll'].max())} not in [0, {k})")
    out["obs_object"], out["obs_teammates"] = rebuild_object_columns(
        msg.table, out["table_pose"], out["agent_roots"], out["hand_vectors"], out["rim_roll"]
    )
    return out


@dataclass
class AmpWindows:
    """Decoded AmpWindowBatch: agent windows of one chunk, rebuilt from their frames."""

    key: ChunkKey
    team_size: int
    discriminator_version: int
    amp_windows: np.ndarray  # (T, E, n, 625)
    np_dist_windows: np.ndarray  # (T, E, n, 5)

    @property
    def num_samples(self) -> int:
        return int(np.prod(self.amp_windows.shape[:3]))


# AmpWindowBatch fields of the frames form (teamhoi.rl.wire): (tensor field, symbolic shape)
# of the AMP frames and of the d_np frames; K = resets inside the chunk, H = 4 older frames.
_AMP_FRAME_FIELDS = {
    "amp": (
        ("amp_frames", ("T", "E", "n", "D")),
        ("amp_history", ("E", "n", "H", "D")),
        ("amp_reset_frames", ("K", "n", "D")),
    ),
    "np_dist": (
        ("np_dist_frames", ("T", "E", "n")),
        ("np_dist_history", ("E", "n", "H")),
        ("np_dist_reset", ("K", "n")),
    ),
}
_AMP_FRAME_DIM = FIXED_SIZES["W"] // FIXED_SIZES["F"]  # 125


def amp_to_proto(chunk: RolloutChunk, meta: ChunkMeta, compress: bool = True) -> trajectory_pb2.AmpWindowBatch:
    """The AMP part of a RolloutChunk, for the discriminator service, as frames (the windows
    are checked to rebuild exactly from them, `teamhoi.rl.wire.windows_to_frames`); `compress`
    as in `chunk_to_proto`."""
    if chunk.amp_windows is None or chunk.np_dist_windows is None:
        raise ValueError(
            f"chunk of env group {meta.env_group!r} has no AMP windows (amp_windows / np_dist_windows is None)"
        )
    msg = trajectory_pb2.AmpWindowBatch()
    _fill_id(msg.id, meta, chunk.policy_version)
    msg.team_size = int(chunk.team_size)
    msg.discriminator_version = int(chunk.discriminator_version)
    dones = np.asarray(chunk.dones, dtype=bool)
    ndarray_to_tensor(dones, msg.dones, compress)
    amp = windows_to_frames(np.asarray(chunk.amp_windows, dtype=np.float32), dones, _AMP_FRAME_DIM)
    dist = windows_to_frames(np.asarray(chunk.np_dist_windows, dtype=np.float32), dones, 1)
    for compact, squeeze, names in ((amp, False, _AMP_FRAME_FIELDS["amp"]), (dist, True, _AMP_FRAME_FIELDS["np_dist"])):
        for (name, _), value in zip(names, (compact.frames, compact.history, compact.reset_frames)):
            ndarray_to_tensor(value[..., 0] if squeeze else value, getattr(msg, name), compress)
    return msg


def proto_to_amp(msg: trajectory_pb2.AmpWindowBatch, spec: ChunkSpec) -> AmpWindows:
    """Decode and validate an AmpWindowBatch, rebuilding the windows (raises ChunkValidationError).

    T and E come from `dones`, whose rank is checked before its shape is read; every other
    tensor must then have the shape those and the team size imply (K from the dones), so
    nothing is allocated from a size the sender merely declared."""
    if not msg.HasField("id"):
        raise ChunkValidationError("id", "missing")
    _check_id(msg.id, int(msg.id.policy_version), spec.max_id_chars)
    n = int(msg.team_size)
    names = ["dones"] + [name for group in _AMP_FRAME_FIELDS.values() for name, _ in group]
    for name in names:
        if not msg.HasField(name):
            raise ChunkValidationError(name, "missing")
    rank = len(msg.dones.shape)  # before reading the (possibly enormous) shape list
    if rank != 2:
        raise ChunkValidationError("dones", f"rank {rank}; expected 2 (T, E)")
    T, E = int(msg.dones.shape[0]), int(msg.dones.shape[1])
    _check_header("", n, T, E, spec)
    dones = tensor_to_ndarray(msg.dones, "dones", np.dtype(np.bool_), (T, E))
    K = int(np.count_nonzero(dones[:-1]))
    sizes = {"T": T, "E": E, "n": n, "K": K, "D": _AMP_FRAME_DIM, "H": FIXED_SIZES["F"] - 1}
    rebuilt = []
    for group, column in (
        (_AMP_FRAME_FIELDS["amp"], BY_NAME["amp_windows"]),
        (_AMP_FRAME_FIELDS["np_dist"], BY_NAME["np_dist_windows"]),
    ):
        parts = [
            tensor_to_ndarray(
                getattr(msg, name),
                name,
                column.dtype,
                tuple(sizes[s] for s in shape),
                require_finite=True,
                bounds=spec.bound(column),
            )
            for name, shape in group
        ]
        if column.name == "np_dist_windows":
            parts = [p[..., None] for p in parts]
        rebuilt.append(frames_to_windows(WindowFrames(*parts), dones))
    return AmpWindows(ChunkKey.from_proto(msg.id), n, int(msg.discriminator_version), rebuilt[0], rebuilt[1])
