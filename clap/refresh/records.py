"""Frozen records from plain mappings (a YAML file's), strictly: every unknown key, missing key and value of the
wrong type is refused with one line naming the key's full path (``prompts.settings.m``)."""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from typing import Any, Literal, get_args, get_origin, get_type_hints

from clap.errors import ClapError


class ConfigError(ClapError, ValueError):
    """A configuration value that cannot be used, named by its key."""


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _describe(kind: Any) -> str:
    origin = get_origin(kind)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(kind))
    if origin in (tuple, list):
        return f"a list of {_describe(get_args(kind)[0])}"
    if origin in (typing.Union, types.UnionType):
        return " or ".join("null" if a is type(None) else _describe(a) for a in get_args(kind))
    if dataclasses.is_dataclass(kind):
        return f"a mapping of {', '.join(f.name for f in dataclasses.fields(kind))}"
    return {str: "a string", int: "an integer", float: "a number", bool: "true or false"}.get(kind, str(kind))


def convert(kind: Any, value: Any, path: str) -> Any:
    """``value`` as ``kind`` (a dataclass, Literal, Optional, tuple, or a plain scalar type), or a ConfigError."""
    origin = get_origin(kind)
    if origin in (typing.Union, types.UnionType):
        options = get_args(kind)
        if value is None and type(None) in options:
            return None
        present = [o for o in options if o is not type(None)]
        if len(present) == 1:  # X or null, given a value: X's own error says exactly what is wrong
            return convert(present[0], value, path)
        errors = []
        for option in (o for o in options if o is not type(None)):
            try:
                return convert(option, value, path)
            except ConfigError as exc:
                errors.append(exc)
        raise ConfigError(f"{path}: expected {_describe(kind)}, got {value!r}")
    if origin is Literal:
        if value not in get_args(kind):
            raise ConfigError(f"{path}: expected {_describe(kind)}, got {value!r}")
        return value
    if origin in (tuple, list):
        if isinstance(value, str):  # "rain, dusk" reads as a list too: what a person writes on one line
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected {_describe(kind)}, got {value!r}")
        inner = get_args(kind)[0]
        return tuple(convert(inner, v, f"{path}[{i}]") for i, v in enumerate(value))
    if dataclasses.is_dataclass(kind):
        return from_mapping(kind, value, path)
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        try:
            return float(value)
        except OverflowError:  # an integer of hundreds of digits
            raise ConfigError(f"{path}: expected a number, got an integer too large for one") from None
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if kind is str:
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{path}: expected a non-empty string, got {value!r}")
        return value
    if kind is Any or kind is dict or get_origin(kind) is dict:
        if kind is not Any and not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping, got {value!r}")
        return value
    raise ConfigError(f"{path}: no reader for {kind!r}")  # a record this module cannot read: a bug, said plainly


def from_mapping(cls: type, data: Any, path: str = "") -> Any:
    """An instance of the dataclass ``cls`` from ``data``; fields left out keep their defaults."""
    where = path or "the config"
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected {_describe(cls)}, got {data!r}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in data:
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f"; did you mean {_join(path, close[0])!r}?" if close else f"; {where} takes {', '.join(fields)}"
            raise ConfigError(f"unknown key {_join(path, str(key))!r}{hint}")
    values = {}
    for name, f in fields.items():
        if name in data:
            values[name] = convert(hints[name], data[name], _join(path, name))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"missing key {_join(path, name)!r} ({_describe(hints[name])})")
    try:
        return cls(**values)
    except ConfigError:
        raise
    except (ClapError, ValueError) as exc:  # the record's own check: name where it came from
        raise ConfigError(f"{where}: {exc}") from None


def without_derived(cls: type, data: Any) -> Any:
    """``data`` less the fields ``cls`` makes itself (``init=False``, at any depth): a record's dump, as Prefect stores
    a flow's record parameters, holds them, and reading it back must not take them for a user's unknown keys."""
    if not dataclasses.is_dataclass(cls) or not isinstance(data, dict):
        return data
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    out = {}
    for key, value in data.items():
        f = fields.get(key)
        if f is not None and not f.init:
            continue
        kind = hints.get(key)
        options = [a for a in get_args(kind) if a is not type(None)] if get_origin(kind) in (typing.Union,
                                                                                             types.UnionType) else [kind]
        nested = next((o for o in options if dataclasses.is_dataclass(o)), None)
        out[key] = without_derived(nested, value) if nested is not None else value
    return out


def to_mapping(record: Any) -> Any:
    """A record as plain YAML-ready values (tuples as lists), the inverse of ``from_mapping``."""
    if dataclasses.is_dataclass(record):
        return {f.name: to_mapping(getattr(record, f.name)) for f in dataclasses.fields(record) if f.init}
    if isinstance(record, (tuple, list)):
        return [to_mapping(v) for v in record]
    return record
