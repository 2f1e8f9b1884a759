"""The learner group's wire without pickle (issue 32, docs/reliability.md "Learner group
rendezvous"): signed store values and signed, size-checked messages of raw tensors.

Anyone who reaches a TCPStore can read and write every key of it (it has no authentication),
and a gloo peer's bytes are whatever arrives. So a follower executes nothing it receives and
believes nothing unsigned:

- `group_key(token)`: the group secret, HMAC-SHA256 of the run's gRPC auth token
  (services.wire.auth) under a fixed label: one-way, so a process holding the group secret
  alone cannot call the services.
- `Signer`: `sign(key, obj)` -> `<hex HMAC>.<JSON>`, the MAC over the store key's name and the
  JSON (a value copied to another key fails); `open(key, raw)` checks the MAC in constant time
  (`hmac.compare_digest`) before a byte of the JSON is parsed, and raises `ForgedValue`.
  The group config is signed with the group secret itself; every later value and message with
  a key of the session (HMAC of the group secret and the leader's random session id, in the
  config), so values of an earlier group of the same run cannot be replayed into this one.
- `pack(obj)` / `unpack(buffer, header_bytes, limit)`: a message as one uint8 buffer, a JSON
  header (the object's tree: dicts, lists, tuples, numbers, strings, `RolloutChunk`s, and
  references into a tensor table of dtype, shape, offset and byte count) followed by the
  tensors' raw bytes, 64-byte aligned. Unpacking checks every dtype against `DTYPES`, every
  shape's rank and entries, byte count = prod(shape) x itemsize and every extent inside the
  buffer before any tensor is viewed; numpy arrays are views of the buffer, torch tensors
  copies of their extent (nothing is allocated from a declared size beyond the buffer,
  whose size the signed frame declared and the follower checked). Only the types above are
  built; no code runs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import json
import math
from typing import Any

import numpy as np
import torch

from teamhoi.rl.batch import RolloutChunk

LABEL = b"teamhoi learner group v1"
ALIGN = 64
MAX_RANK = 8
MAC_HEX = 64  # hex digits of an HMAC-SHA256
# dtype name -> (torch dtype, numpy dtype or None). Little-endian hosts only (x86, arm64).
DTYPES: dict[str, tuple[torch.dtype, np.dtype | None]] = {
    "float32": (torch.float32, np.dtype("<f4")),
    "float64": (torch.float64, np.dtype("<f8")),
    "float16": (torch.float16, np.dtype("<f2")),
    "bfloat16": (torch.bfloat16, None),
    "int64": (torch.int64, np.dtype("<i8")),
    "int32": (torch.int32, np.dtype("<i4")),
    "int16": (torch.int16, np.dtype("<i2")),
    "int8": (torch.int8, np.dtype("i1")),
    "uint8": (torch.uint8, np.dtype("u1")),
    "bool": (torch.bool, np.dtype("bool")),
}
_TORCH_NAME = {t: name for name, (t, _) in DTYPES.items()}
_NUMPY_NAME = {n: name for name, (_, n) in DTYPES.items() if n is not None}
_CHUNK_FIELDS = frozenset(f.name for f in dataclasses.fields(RolloutChunk))


class ForgedValue(ValueError):
    """A store value or message that does not carry the group's MAC (written by a process
    without the group secret, or for another key / session), or is malformed."""


def group_key(token: str) -> bytes:
    """The group key of a run whose group secret (or, with one shared token, gRPC auth token) is
    `token`: a process holding only the key can sign group messages, not call the services."""
    if not token:
        raise ValueError("learner group: no group secret (the run's group secret or auth token is empty)")
    return hmac.new(token.encode(), LABEL, hashlib.sha256).digest()


def _mac(key: bytes, name: str, body: bytes) -> str:
    h = hmac.new(key, name.encode(), hashlib.sha256)
    h.update(b"\0")
    h.update(body)
    return h.hexdigest()


class Signer:
    """Signs and opens the group's store values (module docstring). `session` None: the
    group secret itself (the config); else the session's key."""

    def __init__(self, secret: bytes, session: str | None = None):
        self.key = (
            secret if session is None else hmac.new(secret, b"session\0" + session.encode(), hashlib.sha256).digest()
        )

    def sign(self, name: str, obj: Any) -> bytes:
        body = json.dumps(obj, separators=(",", ":")).encode()
        return _mac(self.key, name, body).encode() + b"." + body

    def open(self, name: str, raw: bytes) -> Any:
        raw = bytes(raw)
        sent, dot, body = raw[:MAC_HEX], raw[MAC_HEX : MAC_HEX + 1], raw[MAC_HEX + 1 :]
        if dot != b"." or not hmac.compare_digest(sent, _mac(self.key, name, body).encode()):
            raise ForgedValue(f"{name}: {len(raw)} bytes not signed with this group's secret")
        return json.loads(body)

    def payload_mac(self, name: str, buffer: torch.Tensor) -> str:
        return _mac(self.key, "payload:" + name, memoryview(buffer.numpy()))


# ----------------------------------------------------------------------------- messages


def _align(n: int) -> int:
    return (n + ALIGN - 1) // ALIGN * ALIGN


def _encode(obj: Any, tensors: list) -> Any:
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (int, np.integer)) and not isinstance(obj, np.bool_):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj)
    if isinstance(obj, torch.Tensor):
        if obj.dtype not in _TORCH_NAME:
            raise TypeError(f"group message: tensor dtype {obj.dtype} is not one of {sorted(DTYPES)}")
        tensors.append(obj)
        return {"T": len(tensors) - 1}
    if isinstance(obj, np.ndarray):
        if obj.dtype not in _NUMPY_NAME:
            raise TypeError(f"group message: array dtype {obj.dtype} is not one of {sorted(_NUMPY_NAME.values())}")
        tensors.append(obj)
        return {"N": len(tensors) - 1}
    if isinstance(obj, RolloutChunk):
        return {"C": {f.name: _encode(getattr(obj, f.name), tensors) for f in dataclasses.fields(obj)}}
    if isinstance(obj, dict):
        for k in obj:
            if not isinstance(k, (str, int)) or isinstance(k, bool):
                raise TypeError(f"group message: dict key {k!r} is neither str nor int")
        return {"d": [[k, _encode(v, tensors)] for k, v in obj.items()]}
    if isinstance(obj, tuple):
        return {"t": [_encode(v, tensors) for v in obj]}
    if isinstance(obj, list):
        return {"l": [_encode(v, tensors) for v in obj]}
    raise TypeError(f"group message: cannot send a {type(obj).__name__}")


def _flat_bytes(t) -> torch.Tensor:
    if isinstance(t, np.ndarray):
        a = np.ascontiguousarray(t)
        return torch.from_numpy(a.reshape(-1).view(np.uint8)) if a.size else torch.empty(0, dtype=torch.uint8)
    t = t.detach().cpu().contiguous()
    return t.reshape(-1).view(torch.uint8) if t.numel() else torch.empty(0, dtype=torch.uint8)


def pack(obj: Any) -> tuple[torch.Tensor, int]:
    """`obj` as one uint8 buffer (header JSON, then each tensor's bytes from the next 64-byte
    boundary; offsets in the table count from there) and the header's length."""
    tensors: list = []
    tree = _encode(obj, tensors)
    table, off = [], 0
    for t in tensors:
        name = _NUMPY_NAME[t.dtype] if isinstance(t, np.ndarray) else _TORCH_NAME[t.dtype]
        table.append([name, [int(s) for s in t.shape], off, int(t.nbytes)])
        off = _align(off + int(t.nbytes))
    header = json.dumps({"tree": tree, "tensors": table}, separators=(",", ":")).encode()
    start = _align(len(header))
    buffer = torch.zeros(start + (table[-1][2] + table[-1][3] if table else 0), dtype=torch.uint8)
    buffer[: len(header)] = torch.frombuffer(bytearray(header), dtype=torch.uint8)
    for (_, _, off, nbytes), t in zip(table, tensors):
        buffer[start + off : start + off + nbytes] = _flat_bytes(t)
    return buffer, len(header)


def _int(value: Any, what: str, low: int, high: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise ForgedValue(f"{what}: {value!r} is not an integer in [{low}, {high}]")
    return value


def _views(table: Any, buffer: torch.Tensor, header_bytes: int) -> list[tuple[str, torch.Tensor]]:
    """Every tensor of the table as a view of the buffer, each entry checked first."""
    if not isinstance(table, list):
        raise ForgedValue("group message: the tensor table is not a list")
    base = _align(header_bytes)
    total, start, out = int(buffer.numel()) - base, 0, []
    for i, entry in enumerate(table):
        if not (isinstance(entry, list) and len(entry) == 4 and entry[0] in DTYPES and isinstance(entry[1], list)):
            raise ForgedValue(
                f"group message: tensor {i}: {str(entry)[:80]} is not [dtype in {sorted(DTYPES)}, shape, offset, bytes]"
            )
        name, shape, off, nbytes = entry
        if len(shape) > MAX_RANK:
            raise ForgedValue(f"group message: tensor {i}: rank {len(shape)} > {MAX_RANK}")
        dims = [_int(s, f"group message: tensor {i} shape", 0, total) for s in shape]
        torch_dtype = DTYPES[name][0]
        itemsize = torch.empty(0, dtype=torch_dtype).element_size()
        want = math.prod(dims) * itemsize
        nbytes = _int(nbytes, f"group message: tensor {i} bytes", 0, total)
        if nbytes != want:
            raise ForgedValue(f"group message: tensor {i}: {nbytes} bytes for shape {dims} of {name} ({want})")
        off = _int(off, f"group message: tensor {i} offset", start, total - nbytes)
        if off % ALIGN:
            raise ForgedValue(f"group message: tensor {i}: offset {off} not {ALIGN}-byte aligned")
        start = off + nbytes
        out.append((name, buffer[base + off : base + off + nbytes].view(torch_dtype).reshape(dims)))
    return out


def _decode(node: Any, views: list[tuple[str, torch.Tensor]]) -> Any:
    if node is None or isinstance(node, (bool, int, float, str)):
        return node
    if not (isinstance(node, dict) and len(node) == 1):
        raise ForgedValue(f"group message: {str(node)[:80]} is not a tree node")
    ((tag, value),) = node.items()
    if tag in ("T", "N"):
        index = _int(value, "group message: tensor reference", 0, len(views) - 1)
        name, view = views[index]
        if tag == "T":
            # A tensor of its own storage: some consumers (Generator.set_state) read a
            # ByteTensor from its storage's start, not from a view's offset.
            return view.clone()
        if DTYPES[name][1] is None:
            raise ForgedValue(f"group message: a numpy array of {name}")
        return view.numpy()
    if tag in ("l", "t") and isinstance(value, list):
        items = [_decode(v, views) for v in value]
        return items if tag == "l" else tuple(items)
    if tag == "d" and isinstance(value, list):
        out = {}
        for pair in value:
            if not (isinstance(pair, list) and len(pair) == 2 and isinstance(pair[0], (str, int))):
                raise ForgedValue(f"group message: dict entry {str(pair)[:80]}")
            out[pair[0]] = _decode(pair[1], views)
        return out
    if tag == "C" and isinstance(value, dict) and set(value) <= _CHUNK_FIELDS:
        return RolloutChunk(**{k: _decode(v, views) for k, v in value.items()})
    raise ForgedValue(f"group message: unknown node {tag!r}")


def unpack(buffer: torch.Tensor, header_bytes: int) -> Any:
    """Inverse of `pack` (module docstring: every declared figure checked, then views)."""
    header_bytes = _int(header_bytes, "group message: header bytes", 2, int(buffer.numel()))
    try:
        header = json.loads(buffer[:header_bytes].numpy().tobytes())
    except (ValueError, RecursionError) as exc:
        raise ForgedValue(f"group message: the header is not JSON: {exc}") from None
    if not (isinstance(header, dict) and set(header) == {"tree", "tensors"}):
        raise ForgedValue("group message: the header is not {tree, tensors}")
    try:
        return _decode(header["tree"], _views(header["tensors"], buffer, header_bytes))
    except RecursionError:
        raise ForgedValue("group message: the tree nests too deep") from None
