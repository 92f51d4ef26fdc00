"""Configuration dataclasses to JSON-able dicts and back: the one helper every ``load`` uses.

    d = config_to_dict(SACConfig(actor_hidden=(64, 64)))     # {"actor_hidden": [64, 64], ...}
    cfg = config_from_dict(SACConfig, read_json(path))        # == SACConfig(actor_hidden=(64, 64))

:func:`config_to_dict` writes fields as plain JSON types (tuples become lists, nested dataclasses
dicts; :func:`unisafe_jax.io.to_jsonable`). :func:`config_from_dict` rebuilds the dataclass from its
field annotations: lists become tuples where the field is a tuple (``tuple[int, ...]``,
``tuple[float, float]``, bare ``tuple``, nested ones such as the world model's ``obs_spec``
``tuple[tuple[str, tuple[int, ...], str], ...]``, and inside ``X | None``), dicts become the nested
(frozen) dataclass a field is annotated with, anything else is passed on as read. A key that is not
a field is refused (``ValueError`` naming the key, the class and its fields), as is a missing
field without a default; fields with defaults may be missing (files written before the field
existed). Values are not type-checked beyond that: the dataclass's own ``__post_init__`` checks
what it checks.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import types
import typing
from typing import Any, Mapping, TypeVar

T = TypeVar("T")


def config_to_dict(config) -> dict[str, Any]:
    """A dataclass instance -> ``{field: JSON value}`` (tuples as lists, nested dataclasses as dicts)."""
    from unisafe_jax.io import to_jsonable

    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise TypeError(f"config_to_dict: expected a dataclass instance, got {type(config).__name__}")
    return to_jsonable(config)


def config_from_dict(cls: type[T], data: Mapping[str, Any], *, source: str | None = None) -> T:
    """``cls(**data)`` with lists turned back into tuples and dicts into nested dataclasses, as
    ``cls``'s field annotations say (module docstring). ``source`` (e.g. the file) prefixes errors."""
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"config_from_dict: {cls!r} is not a dataclass type")
    return _build(cls, data, f"{source}: " if source else "", cls.__name__)


def _build(cls, data, prefix: str, path: str):
    if not isinstance(data, Mapping):
        raise ValueError(f"{prefix}{path}: expected a JSON object for {cls.__name__}, got {type(data).__name__} "
                         f"{data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(str(k) for k in data if k not in fields)
    if unknown:
        raise ValueError(f"{prefix}{path}: unknown key(s) {unknown} for {cls.__name__}; "
                         f"its fields: {sorted(fields)}")
    missing = [n for n, f in fields.items() if f.init and n not in data
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ValueError(f"{prefix}{path}: missing required key(s) {missing} for {cls.__name__}")
    hints = typing.get_type_hints(cls)
    kwargs = {k: _value(hints.get(k, Any), v, prefix, f"{path}.{k}") for k, v in data.items() if fields[k].init}
    return cls(**kwargs)


def _value(tp, value, prefix: str, path: str):
    """``value`` (as read from JSON) shaped as annotation ``tp`` says."""
    if value is None or tp is Any:
        return value
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return _build(tp, value, prefix, path)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        arms = [a for a in args if a is not type(None)]
        if len(arms) == 1:
            return _value(arms[0], value, prefix, path)
        for arm in arms:   # X | Y: the first arm whose container kind matches the value
            if isinstance(value, Mapping) and isinstance(arm, type) and dataclasses.is_dataclass(arm):
                return _build(arm, value, prefix, path)
            if isinstance(value, (list, tuple)) and (arm is tuple or typing.get_origin(arm) is tuple):
                return _value(arm, value, prefix, path)
        return value
    if tp is tuple or origin is tuple:
        if not isinstance(value, (list, tuple)):
            return value          # not a sequence: left to the dataclass's own checks
        if not args:
            return tuple(value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_value(args[0], v, prefix, f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ValueError(f"{prefix}{path}: expected {len(args)} items ({tp}), got {len(value)}: {value!r}")
        return tuple(_value(a, v, prefix, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin is list and isinstance(value, (list, tuple)):
        inner = args[0] if args else Any
        return [_value(inner, v, prefix, f"{path}[{i}]") for i, v in enumerate(value)]
    if origin in (dict, collections.abc.Mapping) and isinstance(value, Mapping) and len(args) == 2:
        return {k: _value(args[1], v, prefix, f"{path}[{k!r}]") for k, v in value.items()}
    return value


__all__ = ["config_to_dict", "config_from_dict"]
