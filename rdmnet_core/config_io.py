"""Typed configuration: dataclasses filled from YAML (or dicts), with unknown keys and wrongly typed values rejected.

Type rules of :func:`from_dict` (by the field's annotation): ``bool`` takes only a real bool (``"no"``, ``0`` and
``"true"`` are refused); ``int`` takes an int (not a bool); ``float`` takes an int or a float (stored as float);
``str`` takes a str; ``Optional[X]`` also takes None; ``Tuple[X, ...]`` / ``Tuple[X, Y]`` / ``List[X]`` take a
list or tuple whose items follow X (fixed-length tuples: that many items); nested dataclasses take a mapping.
A value of another type raises :class:`ConfigTypeError` (a ``TypeError`` and a ``ValueError``) naming the dotted key.
"""
from __future__ import annotations

import dataclasses
import re
import types
import typing
from pathlib import Path
from typing import Any, Dict, Type, TypeVar, Union

import yaml

T = TypeVar("T")


class ConfigTypeError(TypeError, ValueError):
    """A config value of the wrong type; the message names the dotted key, the expected and the given type."""


def _type_name(hint: Any) -> str:
    if hint is type(None):
        return "null"
    if isinstance(hint, type):
        return hint.__name__
    return str(hint).replace("typing.", "")


def _fail(key: str, hint: Any, value: Any) -> None:
    raise ConfigTypeError(f"config key {key!r}: expected {_type_name(hint)}, got {type(value).__name__} "
                          f"{value!r}")


def check_value(hint: Any, value: Any, key: str) -> Any:
    """``value`` checked against the annotation ``hint`` (rules in the module docstring); returns it, converted
    where the rules say so (int -> float, list -> tuple, mapping -> dataclass)."""
    if hint is None or hint is Any:
        return value
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin is Union or (hasattr(types, "UnionType") and isinstance(hint, getattr(types, "UnionType"))):
        if value is None:
            if type(None) in args:
                return None
            _fail(key, hint, value)
        inner = None
        for arm in (a for a in args if a is not type(None)):
            try:
                return check_value(arm, value, key)
            except ConfigTypeError as exc:
                if isinstance(value, dict) and dataclasses.is_dataclass(arm):
                    inner = exc  # a mapping for the group arm: its error names the inner key that is wrong
        if inner is not None:
            raise inner
        _fail(key, hint, value)
    if origin is typing.Literal:
        if value not in args:
            raise ConfigTypeError(f"config key {key!r}: expected one of {list(args)}, got {value!r}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            _fail(key, hint, value)
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                raise ConfigTypeError(f"config key {key!r}: expected {len(args)} items ({_type_name(hint)}), got "
                                      f"{len(value)}: {value!r}")
            items = [check_value(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value))]
        else:
            item = args[0] if args else Any
            items = [check_value(item, v, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else list(items)
    if origin is dict:
        if not isinstance(value, dict):
            _fail(key, hint, value)
        return value
    if dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        if isinstance(value, dict):
            return from_dict(hint, value, where=key)
        _fail(key, hint, value)
    if hint is bool:
        if not isinstance(value, bool):
            _fail(key, hint, value)
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(key, hint, value)
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            _fail(key, hint, value)
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            _fail(key, hint, value)
        return value
    if isinstance(hint, type) and hint.__module__ == "builtins" and not isinstance(value, hint):
        _fail(key, hint, value)
    return value  # other annotations (numpy arrays, forward references): not config values, left as given


def from_dict(cls: Type[T], data: Dict[str, Any], *, where: str = "") -> T:
    """Build dataclass ``cls`` from ``data``; nested dataclasses are built recursively.

    Unknown keys raise ``ValueError`` naming the key, so a typo in a YAML file is never silently ignored; values
    of the wrong type raise :class:`ConfigTypeError` naming the dotted key (rules in the module docstring).
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls} is not a dataclass")
    data = dict(data or {})
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown config key(s) {unknown} in {where or cls.__name__}; known: {sorted(names)}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        key = f"{where}.{f.name}" if where else f.name
        kwargs[f.name] = check_value(hints.get(f.name), data[f.name], key)
    return cls(**kwargs)


def to_dict(obj: Any) -> Dict[str, Any]:
    """Plain-python dict of a dataclass (tuples become lists), for YAML dumps of the effective config."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(obj)


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader, with YAML 1.2 floats: a plain ``1e-4`` is a number (YAML 1.1 needs ``1.0e-4`` and
    would otherwise give the string "1e-4", which the type check then refuses). Quoted scalars stay strings."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                |[-+]?\.(?:inf|Inf|INF)
                |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def load_yaml(path: Union[str, Path]) -> Dict[str, Any]:
    with open(path, "r", encoding="utf-8") as fh:
        data = yaml.load(fh, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping at top level, got {type(data).__name__}")
    return data


def load_config(cls: Type[T], path: Union[str, Path], section: str = "") -> T:
    """Load dataclass ``cls`` from a YAML file, optionally from one top-level ``section``."""
    data = load_yaml(path)
    if section:
        data = data.get(section, {})
    return from_dict(cls, data, where=f"{path}{':' + section if section else ''}")


def dump_yaml(obj: Any, path: Union[str, Path]) -> None:
    with open(path, "w", encoding="utf-8") as fh:
        yaml.safe_dump(to_dict(obj) if dataclasses.is_dataclass(obj) else obj, fh, sort_keys=False)
