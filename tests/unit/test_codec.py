"""ndarray <-> proto codec: exact round trips and refusal of malformed chunks naming the field."""

from __future__ import annotations

import lz4.block
import numpy as np
import pytest

from services.wire.codec import (
    SHUFFLE_WORTH,
    ChunkMeta,
    ChunkSpec,
    ChunkValidationError,
    _finite_and_in_range,
    amp_to_proto,
    chunk_to_proto,
    ndarray_to_tensor,
    proto_to_amp,
    proto_to_chunk,
    shuffle_bytes,
    tensor_to_ndarray,
)
from services.wire.proto import tensor_pb2, trajectory_pb2
from teamhoi.rl.batch import RolloutChunk
from teamhoi.rl.columns import check_chunk
from teamhoi.rl.wire import WindowFrames, frames_to_windows, rebuild_object_columns

P, A = 11, 5
SPEC = ChunkSpec(team_sizes=(1, 2, 3), proprio_dim=P, action_dim=A)


def rule_windows(rng, T, E, n, D, dones) -> np.ndarray:
    """Random (T, E, n, 5 D) windows that follow the environment's shift-and-reset rule."""
    frames = WindowFrames(
        rng.standard_normal((T, E, n, D)).astype(np.float32),
        rng.standard_normal((E, n, 4, D)).astype(np.float32),
        rng.standard_normal((int(dones[:-1].sum()), n, D)).astype(np.float32),
    )
    return frames_to_windows(frames, dones)


def make_chunk(T=4, E=3, n=2, seed=0, amp=True, policy_version=7, object_state=False) -> RolloutChunk:
    """A random chunk; with object_state, obs_object / obs_teammates are those of a random
    object state (as a sampler's chunk)."""
    rng = np.random.default_rng(seed)

    def f(*shape):
        return rng.standard_normal(shape).astype(np.float32)

    dones = rng.random((T, E)) < 0.3
    state = {}
    obs_object, obs_teammates = f(T, E, n, 201), f(T, E, n, n - 1, 9)
    if object_state:
        quat = rng.standard_normal((T, E, 4))
        quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
        state = dict(
            table_pose=np.concatenate([rng.standard_normal((T, E, 3)), quat], axis=-1),
            agent_roots=rng.standard_normal((T, E, n, 4)),
            hand_vectors=f(T, E, n, 6),
            rim_roll=rng.integers(0, 64, (T, E, n)).astype(np.uint8),
        )
        obs_object, obs_teammates = rebuild_object_columns("square", **state)
    return RolloutChunk(
        team_size=n,
        table="square",
        policy_version=policy_version,
        discriminator_version=3,
        obs_proprio=f(T, E, n, P),
        obs_object=obs_object,
        obs_goal=f(T, E, n, 3),
        obs_teammates=obs_teammates,
        actions=f(T, E, n, A),
        log_probs=f(T, E, n),
        values=f(T, E, n),
        task_rewards=f(T, E, n),
        style_rewards=f(T, E, n),
        rewards=f(T, E, n),
        dones=dones,
        bootstrap_values=f(E, n),
        amp_windows=rule_windows(rng, T, E, n, 125, dones) if amp else None,
        np_dist_windows=np.abs(rule_windows(rng, T, E, n, 1, dones)) if amp else None,
        **state,
    )


META = ChunkMeta(actor_id="actor-0", env_group="n2/square", sequence=1, incarnation=2)


def roundtrip(msg):
    """Through the wire format, as gRPC does."""
    out = type(msg)()
    out.ParseFromString(msg.SerializeToString())
    return out


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int32, np.int64, np.bool_, np.uint8, np.float16])
def test_tensor_roundtrip_every_dtype(dtype):
    a = (np.arange(24).reshape(2, 3, 4) % 3).astype(dtype)
    t = roundtrip(ndarray_to_tensor(a))
    b = tensor_to_ndarray(t, "x", expected_dtype=np.dtype(dtype), expected_shape=(2, 3, 4))
    assert b.dtype == a.dtype and b.shape == a.shape and np.array_equal(a, b)
    assert b.flags.writeable  # learners may modify decoded arrays in place


def test_tensor_rejects_wrong_length_and_unknown_dtype():
    t = ndarray_to_tensor(np.zeros((2, 3), np.float32))
    t.data = t.data[:-4]
    with pytest.raises(ChunkValidationError, match="data bytes") as e:
        tensor_to_ndarray(t, "values")
    assert e.value.field == "values"
    t2 = tensor_pb2.Tensor(dtype=tensor_pb2.DTYPE_UNSPECIFIED, shape=[1], data=b"\0\0\0\0")
    with pytest.raises(ChunkValidationError, match="not a supported"):
        tensor_to_ndarray(t2, "x")


def test_chunk_roundtrip_is_exact():
    c = make_chunk()
    msg = roundtrip(chunk_to_proto(c, META))
    assert msg.id.actor_id == "actor-0" and msg.id.sequence == 1 and msg.id.policy_version == 7
    d = proto_to_chunk(msg, SPEC)
    check_chunk(d)
    assert (d.team_size, d.table, d.policy_version, d.discriminator_version) == (2, "square", 7, 3)
    for name, arr in c.array_fields().items():
        if name in ("amp_windows", "np_dist_windows"):
            continue  # not sent to the learner unless include_amp
        got = getattr(d, name)
        assert got.dtype == arr.dtype and np.array_equal(got, arr), name
    assert d.amp_windows is None
    full = proto_to_chunk(roundtrip(chunk_to_proto(c, META, include_amp=True)), SPEC)
    assert np.array_equal(full.amp_windows, c.amp_windows)


def test_single_agent_chunk_has_empty_teammates():
    c = make_chunk(n=1)
    d = proto_to_chunk(roundtrip(chunk_to_proto(c, ChunkMeta("a", "n1/square"))), SPEC)
    assert d.obs_teammates.shape == (4, 3, 1, 0, 9)


def _malformed(mutate) -> ChunkValidationError:
    msg = chunk_to_proto(make_chunk(), META)
    mutate(msg)
    with pytest.raises(ChunkValidationError) as e:
        proto_to_chunk(roundtrip(msg), SPEC)
    return e.value


def test_wrong_dtype_names_field():
    def mutate(m):
        ndarray_to_tensor(np.zeros((4, 3, 2), np.float64), m.rewards)

    err = _malformed(mutate)
    assert err.field == "rewards" and "DTYPE_FLOAT64" in str(err)


def test_wrong_shape_names_field():
    err = _malformed(lambda m: ndarray_to_tensor(np.zeros((4, 3, 2, A + 1), np.float32), m.actions))
    assert err.field == "actions" and "shape" in str(err)


def test_nan_reward_names_field():
    def mutate(m):
        r = np.zeros((4, 3, 2), np.float32)
        r[1, 2, 0] = np.nan
        ndarray_to_tensor(r, m.rewards)

    err = _malformed(mutate)
    assert err.field == "rewards" and "non-finite" in str(err)


def test_unknown_team_size_names_field():
    c = make_chunk(n=4)  # consistent arrays, but this service trains 1..3
    with pytest.raises(ChunkValidationError) as e:
        proto_to_chunk(chunk_to_proto(c, META), SPEC)
    assert e.value.field == "team_size" and "[1, 2, 3]" in str(e.value)


def test_bool_bytes_must_be_zero_or_one():
    for compress in (False, True):
        bad = np.zeros((4, 3), np.uint8)
        bad[0, 0] = 2
        msg = chunk_to_proto(make_chunk(), META)
        ndarray_to_tensor(bad, msg.dones, compress=compress)
        msg.dones.dtype = tensor_pb2.DTYPE_BOOL
        with pytest.raises(ChunkValidationError, match="other than 0 and 1") as e:
            proto_to_chunk(roundtrip(msg), SPEC)
        assert e.value.field == "dones"


LZ4_ENCODINGS = (tensor_pb2.ENCODING_SHUFFLE_LZ4, tensor_pb2.ENCODING_LZ4)


def lz4_tensor(a: np.ndarray, encoding: int) -> tensor_pb2.Tensor:
    """`a` in the given LZ4 encoding, whichever the encoder would choose."""
    flat = np.ascontiguousarray(a).reshape(-1)
    raw = shuffle_bytes(flat) if encoding == tensor_pb2.ENCODING_SHUFFLE_LZ4 else flat.tobytes()
    t = ndarray_to_tensor(a)
    t.encoding, t.data = encoding, lz4.block.compress(raw, store_size=False)
    return t


@pytest.mark.parametrize("encoding", LZ4_ENCODINGS)
@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.uint8, np.bool_, np.int64])
def test_compressed_tensor_roundtrip_is_exact(dtype, encoding):
    a = (np.random.default_rng(0).standard_normal((3, 5, 7)) * 10).astype(dtype)
    for t in (roundtrip(ndarray_to_tensor(a, compress=True)), roundtrip(lz4_tensor(a, encoding))):
        b = tensor_to_ndarray(t, "x", expected_dtype=np.dtype(dtype), expected_shape=(3, 5, 7))
        assert b.dtype == a.dtype and np.array_equal(a.view(np.uint8), b.view(np.uint8))
        assert b.flags.writeable  # the learner may normalise in place
    empty = tensor_to_ndarray(roundtrip(lz4_tensor(np.zeros((0, 4), dtype), encoding)), "x")
    assert empty.shape == (0, 4)


def test_encoder_shuffles_only_where_it_saves_enough():
    """The shuffled block where it is <= SHUFFLE_WORTH of the better unshuffled form, plain
    LZ4 where that is smaller than the raw bytes, else raw; each decodes to the same bits."""
    rng = np.random.default_rng(1)
    cases = {
        "smooth": np.linspace(1, 2, 4096, dtype=np.float32),  # the exponent bytes repeat
        "constant": np.zeros(4096, np.float32),  # LZ4 alone takes it to almost nothing
        "noise": rng.integers(0, 256, 4096).astype(np.uint8),  # nothing compresses it
    }
    chosen = {}
    for name, a in cases.items():
        t = roundtrip(ndarray_to_tensor(a, compress=True))
        raw = a.tobytes()
        plain = len(lz4.block.compress(raw, store_size=False))
        shuffled = len(lz4.block.compress(shuffle_bytes(a), store_size=False))
        if a.dtype.itemsize > 1 and shuffled <= SHUFFLE_WORTH * min(plain, len(raw)):
            want = tensor_pb2.ENCODING_SHUFFLE_LZ4
        else:
            want = tensor_pb2.ENCODING_LZ4 if plain < len(raw) else tensor_pb2.ENCODING_RAW
        assert t.encoding == want, name
        chosen[name] = t.encoding
        assert np.array_equal(tensor_to_ndarray(t, name).view(np.uint8), a.view(np.uint8))
    assert chosen == {
        "smooth": tensor_pb2.ENCODING_SHUFFLE_LZ4,
        "constant": tensor_pb2.ENCODING_LZ4,
        "noise": tensor_pb2.ENCODING_RAW,
    }


@pytest.mark.parametrize("encoding", LZ4_ENCODINGS)
def test_compressed_tensor_must_decode_to_exactly_its_shape(encoding):
    def tensor(payload: bytes, shape) -> tensor_pb2.Tensor:
        return tensor_pb2.Tensor(dtype=tensor_pb2.DTYPE_FLOAT32, shape=list(shape), data=payload, encoding=encoding)

    def block(raw: bytes) -> bytes:
        return lz4.block.compress(raw, store_size=False)

    bomb = block(bytes(64 << 20))  # 64 MiB of zeros in ~256 KiB
    with pytest.raises(ChunkValidationError, match="does not decode to 16 bytes") as e:
        tensor_to_ndarray(tensor(bomb, (4,)), "values")  # decoded into 16 bytes at most
    assert e.value.field == "values"
    with pytest.raises(ChunkValidationError, match="expected exactly 16"):
        tensor_to_ndarray(tensor(block(bytes(12)), (4,)), "values")  # short
    with pytest.raises(ChunkValidationError, match="does not decode"):
        tensor_to_ndarray(tensor(block(bytes(16)) + b"junk", (4,)), "values")  # trailing bytes
    with pytest.raises(ChunkValidationError, match="does not decode"):
        tensor_to_ndarray(tensor(b"not lz4 at all", (4,)), "values")
    with pytest.raises(ChunkValidationError, match="unknown encoding"):
        t = tensor(block(bytes(16)), (4,))
        t.encoding = 7
        tensor_to_ndarray(t, "values")


# Shapes of the min / max judgement: unfolded rows, rows folded by 64 (128 = 2 x 64) and a
# row count sharing only a factor with 64 (96: folded by 32).
@pytest.mark.parametrize("shape", [(5, 3), (128, 3), (96, 2)])
@pytest.mark.parametrize("check", ["finite", "scalar bounds", "per-element bounds"])
def test_finiteness_from_min_max_refuses_nan_and_infinities_in_any_position(shape, check):
    """`tensor_to_ndarray` judges finiteness from the min / max it needs for the bounds
    anyway: NaN propagates through np.min / np.max and an infinity is a minimum or a
    maximum, so min and max are finite exactly when every value is. A NaN, +inf or -inf in
    every position (alone, and beside a value of the other kinds) is refused with the exact
    check's message; the finite array is accepted."""
    rng = np.random.default_rng(2)
    base = rng.uniform(-1, 1, shape).astype(np.float32)
    bounds = {
        "finite": None,
        "scalar bounds": (-2.0, 2.0),
        "per-element bounds": (np.full(shape[-1], -2.0), np.full(shape[-1], 2.0)),
    }[check]

    def decode(a):
        return tensor_to_ndarray(ndarray_to_tensor(a), "values", np.float32, shape, True, bounds)

    assert np.array_equal(decode(base), base) and _finite_and_in_range(base, True, bounds)
    others = (np.nan, np.inf, -np.inf)
    for bad in others:
        for pos in range(base.size):
            for other in (None,) + others:
                a = base.copy()
                if other is not None:  # a second non-finite value elsewhere
                    a.reshape(-1)[(pos + 1 + base.size // 2) % base.size] = other
                a.reshape(-1)[pos] = bad
                assert not _finite_and_in_range(a, True, bounds), (bad, pos, other)
                if pos in (0, base.size // 2, base.size - 1) and other is None:  # the refusal itself
                    with pytest.raises(ChunkValidationError, match="non-finite") as e:
                        decode(a)
                    assert e.value.field == "values"


def test_uncompressed_chunks_are_accepted_too():
    c = make_chunk(n=2, object_state=True)
    raw, packed = chunk_to_proto(c, META, compress=False), chunk_to_proto(c, META)
    assert raw.obs_proprio.encoding == tensor_pb2.ENCODING_RAW and packed.ByteSize() <= raw.ByteSize()
    for msg in (raw, packed):
        assert np.array_equal(proto_to_chunk(roundtrip(msg), SPEC).obs_object, c.obs_object)
    w = proto_to_amp(roundtrip(amp_to_proto(c, META, compress=False)), SPEC)
    assert np.array_equal(w.amp_windows, c.amp_windows)


def test_missing_column_and_id_checks():
    assert _malformed(lambda m: m.ClearField("dones")).field == "dones"
    assert _malformed(lambda m: setattr(m.id, "actor_id", "")).field == "id.actor_id"
    assert _malformed(lambda m: setattr(m.id, "policy_version", 8)).field == "id.policy_version"
    assert _malformed(lambda m: setattr(m, "horizon", 5)).field == "obs_proprio"  # T disagrees with arrays


def test_amp_roundtrip_and_validation():
    c = make_chunk(n=3)
    msg = amp_to_proto(c, META, compress=False)
    assert msg.amp_frames.shape == [4, 3, 3, 125] and msg.amp_history.shape == [3, 3, 4, 125]
    assert msg.amp_reset_frames.shape == [int(c.dones[:-1].sum()), 3, 125]
    w = proto_to_amp(roundtrip(msg), SPEC)
    assert w.num_samples == 4 * 3 * 3 and np.array_equal(w.amp_windows, c.amp_windows)
    assert np.array_equal(w.np_dist_windows, c.np_dist_windows)
    assert w.key.actor_id == "actor-0" and w.key.policy_version == 7
    # frames, not windows: T E + 4 E + K frames of 125 + 1 floats (instead of 5 T E), + dones
    K = int(c.dones[:-1].sum())
    assert msg.ByteSize() <= 4 * 3 * 126 * (4 * 3 + 4 * 3 + K) + 4 * 3 + 512
    ndarray_to_tensor(np.zeros((4, 3, 3, 6), np.float32), msg.np_dist_frames)
    with pytest.raises(ChunkValidationError) as e:
        proto_to_amp(msg, SPEC)
    assert e.value.field == "np_dist_frames"
    with pytest.raises(ValueError, match="no AMP windows"):
        amp_to_proto(make_chunk(amp=False), META)


@pytest.mark.parametrize(
    "field,value,match",
    [
        ("amp_reset_frames", np.zeros((99, 3, 125), np.float32), "shape"),  # K must match the dones
        ("amp_history", np.zeros((3, 3, 5, 125), np.float32), "shape"),
        ("dones", np.zeros((4, 3, 1), bool), "rank"),
        ("amp_frames", np.full((4, 3, 3, 125), np.nan, np.float32), "non-finite"),
    ],
)
def test_amp_frames_are_checked_before_use(field, value, match):
    msg = amp_to_proto(make_chunk(n=3), META)
    ndarray_to_tensor(value, getattr(msg, field))
    with pytest.raises(ChunkValidationError, match=match) as e:
        proto_to_amp(roundtrip(msg), SPEC)
    assert e.value.field == field


def test_amp_missing_field_named():
    msg = amp_to_proto(make_chunk(n=2), META)
    msg.ClearField("np_dist_reset")
    with pytest.raises(ChunkValidationError) as e:
        proto_to_amp(msg, SPEC)
    assert e.value.field == "np_dist_reset"


def test_chunk_with_object_state_travels_without_the_rebuilt_columns():
    c = make_chunk(n=3, object_state=True)
    msg = roundtrip(chunk_to_proto(c, META))
    assert not msg.HasField("obs_object") and not msg.HasField("obs_teammates")
    assert msg.rim_roll.dtype == tensor_pb2.DTYPE_UINT8
    d = proto_to_chunk(msg, SPEC)
    check_chunk(d)
    for name, arr in c.array_fields().items():
        if name not in ("amp_windows", "np_dist_windows"):
            assert getattr(d, name).dtype == arr.dtype and np.array_equal(getattr(d, name), arr), name
    full = chunk_to_proto(make_chunk(n=3), META, compress=False)
    assert chunk_to_proto(c, META, compress=False).ByteSize() < 0.7 * full.ByteSize()


def _lean_malformed(mutate) -> ChunkValidationError:
    msg = chunk_to_proto(make_chunk(n=3, object_state=True), META)
    mutate(msg)
    with pytest.raises(ChunkValidationError) as e:
        proto_to_chunk(roundtrip(msg), SPEC)
    return e.value


def test_object_state_is_validated():
    def roll_out_of_range(m):
        r = np.zeros((4, 3, 3), np.uint8)
        r[2, 1, 0] = 64
        ndarray_to_tensor(r, m.rim_roll)

    assert _lean_malformed(roll_out_of_range).field == "rim_roll"
    assert _lean_malformed(lambda m: setattr(m, "table", "../../etc/passwd")).field == "table"
    assert _lean_malformed(lambda m: m.ClearField("hand_vectors")).field == "hand_vectors"
    assert (
        _lean_malformed(lambda m: ndarray_to_tensor(np.zeros((4, 3, 3, 4), np.float32), m.agent_roots)).field
        == "agent_roots"
    )
    assert (
        _lean_malformed(lambda m: ndarray_to_tensor(np.zeros((4, 3, 8), np.float64), m.table_pose)).field
        == "table_pose"
    )
    both = _lean_malformed(lambda m: ndarray_to_tensor(np.zeros((4, 3, 3, 201), np.float32), m.obs_object))
    assert both.field == "obs_object" and "one of the two" in str(both)


def test_proto_has_a_field_per_column():
    from teamhoi.rl.columns import COLUMN_NAMES

    assert set(COLUMN_NAMES) <= set(trajectory_pb2.TrajectoryChunk.DESCRIPTOR.fields_by_name)
