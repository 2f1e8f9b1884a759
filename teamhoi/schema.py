"""How a component declares its settings: dataclass fields with help text and limits.

Every config section (the run config's `envs`, `ppo`, `amp`, `network`, teamhoi.config) is a
dataclass whose fields are made by `config_field` (imported as `_f`): the help text and the
limits (`min`/`max`, `choices`, `item_*`, `nonempty`) sit in the field's metadata, so
validation, error messages and `teamhoi config show` all come from the one declaration.
A mapping field (`dict[str, float]`) names its allowed keys in `keys`, and `item_*` bound its
values. `validate_fields` checks a section (or the whole run config) against it; an invalid value
raises `ConfigError` naming the dotted field, the bad value and what is allowed.

A leaf module: the component modules that declare a section import it, and so does
teamhoi.config, which composes the sections; it imports only the leaf teamhoi.errors.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import types
import typing
from dataclasses import field
from typing import Any

from teamhoi.errors import UserError


class ConfigError(UserError):
    """A config value is unknown, mistyped or out of range (message names the field)."""


def config_field(
    default: Any = dataclasses.MISSING,
    *,
    help: str,
    min: float | None = None,
    max: float | None = None,
    choices: tuple | None = None,
    factory: Any = None,
    item_min: float | None = None,
    item_max: float | None = None,
    item_choices: tuple | None = None,
    nonempty: bool = False,
    run_level: bool = False,
    derived: bool = False,
    keys: tuple[str, ...] | None = None,
):
    """A dataclass field with its help text and limits in metadata.

    `min`/`max` bound a number; `choices` a string; `item_*` bound each element of a list (or
    each value of a mapping); `keys` are the names a mapping may hold; `nonempty` requires a
    list to have at least one element. Two kinds of field are not keys of their section
    (teamhoi.config leaves them out of overrides, `to_dict` and `config show`), though the
    component reads them: `run_level` marks one taken from the run-level field of the same
    name (`train.<name>`, copied in when the run config is validated); `derived` one that the
    section's `from_config` builder sets from the run (the body's dimensions, the stage,
    another section's value; its help says which).
    """
    meta = {
        "help": help,
        "min": min,
        "max": max,
        "choices": choices,
        "item_min": item_min,
        "item_max": item_max,
        "item_choices": item_choices,
        "nonempty": nonempty,
        "run_level": run_level,
        "derived": derived,
        "keys": keys,
    }
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def is_key(f: dataclasses.Field) -> bool:
    """Whether a section's field is a key of the run config (not `run_level`, not `derived`)."""
    return not (f.metadata.get("run_level") or f.metadata.get("derived"))


def with_run_values(cls, section, **values: Any):
    """A copy of the `cls` section `section` with its non-key fields (`run_level`, `derived`)
    set to `values`: what a component's `from_config` builder returns. TypeError for a section
    of another type; ValueError naming the allowed names for a key field or an unknown name."""
    if not isinstance(section, cls):
        raise TypeError(
            f"{cls.__name__}.from_config: expected a section of type {cls.__name__}, got {type(section).__name__}"
        )
    allowed = {f.name for f in dataclasses.fields(cls) if not is_key(f)}
    unknown = sorted(set(values) - allowed)
    if unknown:
        raise ValueError(
            f"{cls.__name__}.from_config: {unknown} are not run-level or derived settings "
            f"(section keys come from the section); allowed: {sorted(allowed)}"
        )
    return dataclasses.replace(section, **values)


def field_type(cls, name: str):
    hints = typing.get_type_hints(cls)
    return hints[name]


def unwrap_optional(tp):
    """(inner type, optional?) for `X | None`."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def describe_limits(meta: dict) -> str:
    parts = []
    if meta.get("choices"):
        parts.append("one of " + ", ".join(repr(c) for c in meta["choices"]))
    if meta.get("min") is not None or meta.get("max") is not None:
        parts.append(f"in [{meta.get('min', '-inf')}, {meta.get('max', 'inf')}]")
    if meta.get("keys"):
        parts.append("keys " + ", ".join(meta["keys"]))
    if meta.get("item_min") is not None or meta.get("item_max") is not None:
        parts.append(
            f"each {'value' if meta.get('keys') else 'item'} in [{meta.get('item_min')}, {meta.get('item_max')}]"
        )
    if meta.get("nonempty"):
        parts.append("non-empty")
    return "; ".join(parts) or "any value of the declared type"


def _check_value(path: str, value, tp, meta: dict) -> None:
    inner, optional = unwrap_optional(tp)
    if value is None:
        if optional:
            return
        raise ConfigError(f"{path}: None is not allowed (expected {inner.__name__})")
    origin = typing.get_origin(inner)
    if origin is dict:
        _, item_tp = typing.get_args(inner)
        keys = meta.get("keys")
        if not isinstance(value, dict):
            example = f"{{{keys[0]}: 1.0}}" if keys else "{name: value}"
            raise ConfigError(
                f"{path}: expected a mapping of name -> {item_tp.__name__} (e.g. {example}), got {value!r}"
            )
        for k, item in value.items():
            if keys is not None and k not in keys:
                raise ConfigError(f"{path}: unknown name {k!r}; allowed names: " + ", ".join(keys))
            _check_scalar(f"{path}.{k}", item, item_tp, {"min": meta.get("item_min"), "max": meta.get("item_max")})
        return
    if origin is list:
        (item_tp,) = typing.get_args(inner)
        if not isinstance(value, list):
            raise ConfigError(f"{path}: expected a list of {item_tp.__name__}, got {value!r}")
        if meta.get("nonempty") and not value:
            raise ConfigError(f"{path}: must be a non-empty list")
        for i, item in enumerate(value):
            _check_scalar(
                f"{path}[{i}]",
                item,
                item_tp,
                {"min": meta.get("item_min"), "max": meta.get("item_max"), "choices": meta.get("item_choices")},
            )
        return
    _check_scalar(path, value, inner, meta)


def _check_scalar(path: str, value, tp, meta: dict) -> None:
    if tp is bool:
        ok = isinstance(value, bool)
    elif tp is int:  # numbers.Integral: numpy integers too (an environment's size read off an array)
        ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    elif tp is float:
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    elif tp is str:
        ok = isinstance(value, str)
    else:  # pragma: no cover - only the types above are declared
        ok = isinstance(value, tp)
    if not ok:
        raise ConfigError(f"{path}: expected {tp.__name__}, got {value!r} ({type(value).__name__})")
    lo, hi, choices = meta.get("min"), meta.get("max"), meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{path}: {value!r} is not allowed; allowed values: " + ", ".join(repr(c) for c in choices))
    if lo is not None and value < lo or hi is not None and value > hi:
        raise ConfigError(f"{path}: {value!r} is out of range; allowed range [{lo}, {hi}]")


def validate_fields(obj, prefix: str = "") -> None:
    """Check every field of the dataclass `obj` (and of nested dataclasses) against its declared
    type and limits; ConfigError naming `prefix` + the field otherwise."""
    for f in dataclasses.fields(obj):
        path = f"{prefix}{f.name}"
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            validate_fields(value, path + ".")
            continue
        _check_value(path, value, field_type(type(obj), f.name), f.metadata)
