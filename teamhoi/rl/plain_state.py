"""Object state as plain data, so a checkpoint loads with `torch.load(weights_only=True)`.

The sampler's environments mid-episode (MuJoCo data, RNGs, observation windows, episode
trackers, the pending step results) must survive a checkpoint for a bit-exact resume
(teamhoi.train.checkpoint). Pickling them whole would make loading run whatever code a
checkpoint names; instead `capture(obj)` writes the object tree as nested dicts and lists of
numbers, strings, numpy arrays and tensors (what weights_only loading accepts), and
`restore(plain, fresh)` writes it back onto a freshly built object of the same
configuration (`Sampler(cfg, ...)`):

- numpy arrays, tensors, numbers, strings, None: as they are (numpy scalars keep their dtype,
  empty arrays are stored by dtype and shape);
- lists, tuples, dicts (any keys): element by element;
- `numpy.random.Generator`: its bit generator's state (a dict of integers);
- `mujoco.MjData`: every fixed-size array field plus `mj_getState(mjSTATE_INTEGRATION)`,
  copied back into the fresh object's MjData (bound to its freshly compiled model);
- `mujoco.MjModel`, classes and functions: not stored; the fresh object's are kept (they
  follow from the configuration);
- objects of teamhoi's own classes: their `__getstate__()` / `__dict__`, restored onto the
  fresh instance when there is one, else onto `cls.__new__(cls)`. Only classes defined in
  `teamhoi.` modules are ever named, so a checkpoint cannot make this module build anything
  else.

Objects reached twice are stored once and restored as one object (as pickle does), so
aliases between parts of the tree survive.
"""

from __future__ import annotations

import importlib
import types
from typing import Any

import numpy as np
import torch

_TAG = "__plain__"
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "Philox", "MT19937", "SFC64")


class PlainStateError(TypeError):
    pass


def capture(obj: Any) -> Any:
    """`obj` as plain data (module docstring)."""
    return _Capture().encode(obj)


def restore(plain: Any, fresh: Any = None) -> Any:
    """The object `plain` describes, written onto `fresh` where it has a counterpart."""
    return _Restore().decode(plain, fresh)


def _mujoco():
    # deferred: mujoco: heavy, loaded only where this runs (the module imports without it)
    import mujoco

    return mujoco


def _is_mj(value: Any, name: str) -> bool:
    t = type(value)
    return t.__module__.startswith("mujoco") and t.__name__ == name


def _mjdata_arrays(d) -> dict[str, np.ndarray]:
    out = {}
    for name in dir(d):
        if name.startswith("_"):
            continue
        try:
            v = getattr(d, name)
        except Exception:
            continue
        if isinstance(v, np.ndarray) and v.dtype != object and v.flags.writeable:
            out[name] = v
    return out


class _Capture:
    def __init__(self):
        self.memo: dict[int, int] = {}
        self.keep: list[Any] = []  # ids stay unique while capturing

    def encode(self, v: Any) -> Any:
        if v is None or isinstance(v, (bool, int, float, str, bytes)) and not isinstance(v, np.generic):
            return v
        if isinstance(v, np.generic):
            return {_TAG: "np_scalar", "value": np.array(v)}
        if isinstance(v, np.dtype):
            return {_TAG: "dtype", "name": v.str}
        if isinstance(
            v, (type, types.FunctionType, types.BuiltinFunctionType, types.MethodType, types.ModuleType)
        ) or _is_mj(v, "MjModel"):
            return {_TAG: "fresh"}
        ref = self.memo.get(id(v))
        if ref is not None:
            return {_TAG: "ref", "id": ref}
        idx = len(self.memo)
        self.memo[id(v)] = idx
        self.keep.append(v)
        if isinstance(v, (np.ndarray, torch.Tensor)):
            if isinstance(v, np.ndarray) and v.dtype == object:
                raise PlainStateError("an object-dtype numpy array cannot be stored as plain data")
            if isinstance(v, np.ndarray) and v.size == 0:  # numpy pickles empty data as a bytes() call
                return {_TAG: "np_empty", "id": idx, "dtype": v.dtype.str, "shape": list(v.shape)}
            return {_TAG: "array", "id": idx, "value": v.copy() if isinstance(v, np.ndarray) else v.detach().clone()}
        if isinstance(v, list):
            return {_TAG: "list", "id": idx, "items": [self.encode(x) for x in v]}
        if isinstance(v, tuple):
            return {_TAG: "tuple", "id": idx, "items": [self.encode(x) for x in v]}
        if isinstance(v, dict):
            return {_TAG: "dict", "id": idx, "items": [[self.encode(k), self.encode(x)] for k, x in v.items()]}
        if isinstance(v, np.random.Generator):
            return {_TAG: "rng", "id": idx, "state": v.bit_generator.state}
        if _is_mj(v, "MjData"):
            mj = _mujoco()
            spec = mj.mjtState.mjSTATE_INTEGRATION
            state = np.empty(mj.mj_stateSize(v.model, spec))
            mj.mj_getState(v.model, v, state, spec)
            return {
                _TAG: "mjdata",
                "id": idx,
                "arrays": {k: a.copy() for k, a in _mjdata_arrays(v).items() if a.size},
                "state": state,
                "time": float(v.time),
            }
        cls = type(v)
        if not cls.__module__.startswith("teamhoi."):
            raise PlainStateError(
                f"{cls.__module__}.{cls.__qualname__} cannot be stored as plain data (only "
                "teamhoi classes, numpy, torch, MuJoCo data and builtins)"
            )
        fields = (
            v.__getstate__()
            if hasattr(cls, "__getstate__") and cls.__getstate__ is not object.__getstate__
            else vars(v)
        )
        if not isinstance(fields, dict):
            raise PlainStateError(f"{cls.__qualname__}.__getstate__ returned {type(fields).__name__}, not a dict")
        return {
            _TAG: "object",
            "id": idx,
            "class": f"{cls.__module__}:{cls.__qualname__}",
            "fields": {k: self.encode(x) for k, x in fields.items()},
        }


def _resolve_class(name: str) -> type:
    module, _, qualname = name.partition(":")
    if not module.startswith("teamhoi."):
        raise PlainStateError(f"class {name!r}: only teamhoi classes are restored")
    obj: Any = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    if not isinstance(obj, type):
        raise PlainStateError(f"{name!r} is not a class")
    return obj


class _Restore:
    def __init__(self):
        self.objects: dict[int, Any] = {}

    def decode(self, p: Any, fresh: Any = None) -> Any:
        if not isinstance(p, dict) or _TAG not in p:
            if isinstance(p, dict):
                raise PlainStateError("untagged dict in plain state")
            return p
        kind = p[_TAG]
        if kind == "np_scalar":
            return p["value"][()]
        if kind == "dtype":
            return np.dtype(p["name"])
        if kind == "np_empty":
            self.objects[p["id"]] = out_e = np.empty(tuple(p["shape"]), dtype=np.dtype(p["dtype"]))
            return out_e
        if kind == "array":
            self.objects[p["id"]] = p["value"]
            return p["value"]
        if kind == "fresh":
            if fresh is None:
                raise PlainStateError(
                    "a model / class / function is taken from the freshly built object, which "
                    "has none here (configuration differs from the checkpoint's?)"
                )
            return fresh
        if kind == "ref":
            return self.objects[p["id"]]
        idx = p["id"]
        if kind in ("list", "tuple"):
            out: list = []
            if kind == "list":
                self.objects[idx] = out
            seq = fresh if isinstance(fresh, (list, tuple)) and len(fresh) == len(p["items"]) else None
            for i, item in enumerate(p["items"]):
                out.append(self.decode(item, seq[i] if seq is not None else None))
            if kind == "tuple":
                out = tuple(out)
                self.objects[idx] = out
            return out
        if kind == "dict":
            out_d: dict = {}
            self.objects[idx] = out_d
            for k, v in p["items"]:
                key = self.decode(k)
                out_d[key] = self.decode(v, fresh.get(key) if isinstance(fresh, dict) else None)
            return out_d
        if kind == "rng":
            name = p["state"].get("bit_generator")
            if name not in _BIT_GENERATORS:
                raise PlainStateError(f"bit generator {name!r}; allowed {list(_BIT_GENERATORS)}")
            g = (
                fresh
                if isinstance(fresh, np.random.Generator) and type(fresh.bit_generator).__name__ == name
                else np.random.Generator(getattr(np.random, name)())
            )
            g.bit_generator.state = p["state"]
            self.objects[idx] = g
            return g
        if kind == "mjdata":
            if not _is_mj(fresh, "MjData"):
                raise PlainStateError("MuJoCo data without a freshly built counterpart (configuration differs?)")
            mj = _mujoco()
            current = _mjdata_arrays(fresh)
            for name, arr in p["arrays"].items():
                dst = current.get(name)
                if dst is not None and dst.shape == arr.shape:
                    dst[...] = arr
            fresh.time = p["time"]
            mj.mj_setState(
                fresh.model, fresh, np.asarray(p["state"], dtype=np.float64), mj.mjtState.mjSTATE_INTEGRATION
            )
            self.objects[idx] = fresh
            return fresh
        if kind == "object":
            cls = _resolve_class(p["class"])
            inst = fresh if type(fresh) is cls else cls.__new__(cls)
            self.objects[idx] = inst
            current = vars(fresh) if inst is fresh else {}
            fields = {k: self.decode(v, current.get(k)) for k, v in p["fields"].items()}
            if hasattr(cls, "__setstate__") and cls.__setstate__ is not getattr(object, "__setstate__", None):
                inst.__setstate__(fields)
            else:
                inst.__dict__.update(fields)
            return inst
        raise PlainStateError(f"unknown plain-state tag {kind!r}")
