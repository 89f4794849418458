"""Nested frozen-dataclass configs <-> JSON dictionaries (unknown keys are errors)."""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from z3d.utils.io import read_json_object, write_json_atomic

C = TypeVar("C")


def config_to_dict(config: Any) -> dict[str, Any]:
    """A JSON-ready dict of a (nested) dataclass config; tuples become lists."""
    if not dataclasses.is_dataclass(config):
        raise TypeError(f"config_to_dict: expected a dataclass, got {type(config).__name__}")
    return json.loads(json.dumps(dataclasses.asdict(config)))


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ValueError(
                f"{where}: expected an object for {annotation.__name__}, got {type(value).__name__}"
            )
        return config_from_dict(annotation, value, where=where)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except (ValueError, TypeError):
                continue
        raise ValueError(f"{where}: {value!r} matches none of {args}")
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise ValueError(f"{where}: expected {len(args)} items, got {len(value)}")
        return tuple(
            _coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args or [Any] * len(value)))
        )
    if origin is typing.Literal:
        if value not in args:
            raise ValueError(f"{where}: {value!r} is not one of {args}")
        return value
    if annotation is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if annotation in (int, float, str, bool) and not isinstance(value, annotation):
        raise ValueError(f"{where}: expected {annotation.__name__}, got {value!r}")
    return value


def config_from_dict(cls: type[C], data: dict[str, Any], *, where: str = "config") -> C:
    """Build dataclass ``cls`` from ``data``; nested dataclasses are built recursively.

    Raises:
        ValueError: on unknown keys or values of the wrong type, naming the dotted field.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown} for {cls.__name__}; known: {sorted(fields)}")
    kwargs = {name: _coerce(value, hints[name], f"{where}.{name}") for name, value in data.items()}
    return cls(**kwargs)


def save_config(config: Any, path: str | Path) -> None:
    """Write ``config`` as JSON (atomically), tagged with its class name."""
    write_json_atomic(path, {"class": type(config).__name__, "config": config_to_dict(config)})


def load_config(cls: type[C], path: str | Path) -> C:
    """Read a config written by :func:`save_config` into ``cls``."""
    path = Path(path)
    data = read_json_object(path)
    if "config" not in data:
        raise ValueError(f"{path}: expected an object with a 'config' field")
    if data.get("class") not in (None, cls.__name__):
        raise ValueError(f"{path}: field 'class' is {data.get('class')!r}, expected {cls.__name__!r}")
    return config_from_dict(cls, data["config"], where=str(path))
