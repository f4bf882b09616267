"""Typed configuration: dataclasses filled from YAML (or dicts), with unknown keys and wrongly typed values rejected.

Type rules of :func:`from_dict` (by the field's annotation): ``bool`` takes only a real bool (``"no"``, ``0`` and
``"true"`` are refused); ``int`` takes an int (not a bool); ``float`` takes an int or a float (stored as float);
``str`` takes a str; ``Optional[X]`` also takes None; ``Tuple[X, ...]`` / ``Tuple[X, Y]`` / ``List[X]`` take a
list or tuple whose items follow X (fixed-length tuples: that many items); nested dataclasses take a mapping.
A value of another type raises :class:`ConfigTypeError` (a ``TypeError`` and a ``ValueError``) naming the dotted key.

Ranges: a config dataclass declares the allowed values of each numeric field in a class-level table
``RANGES: ClassVar[Dict[str, Range]]`` (the items of a numeric tuple each). Every numeric setting must be finite
(NaN compares false with everything, so a NaN threshold silently disables the check it feeds); :class:`Range` adds
the sign and bounds. :func:`range_problems` is the one check: :func:`from_dict` runs it on every value of a file
and :func:`check_ranges` (called by each dataclass's ``__post_init__``) on a tree built in code. Problems are
collected, not raised one by one: a file's :class:`ConfigError` lists every bad key, with its value and range.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
import re
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Type, TypeVar, Union

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """Bad config values. ``problems`` has one line per bad key (the dotted key, the value, what is allowed); the
    message lists all of them, so a file with three mistakes needs one round trip, not three."""

    def __init__(self, problems: Union[str, Sequence[str]], where: str = "") -> None:
        self.problems: List[str] = [problems] if isinstance(problems, str) else list(problems)
        self.where = where
        head = f"{where}: " if where else ""
        if len(self.problems) == 1:
            message = head + self.problems[0]
        else:
            message = f"{head}{len(self.problems)} bad config values:\n  " + "\n  ".join(self.problems)
        super().__init__(message)

    def __reduce__(self):  # picklable (the network's child process reports errors to its parent)
        return type(self), (self.problems, self.where)


class ConfigTypeError(ConfigError, TypeError):
    """A config value of the wrong type; the message names the dotted key, the expected and the given type."""


@dataclass(frozen=True)
class Range:
    """Allowed values of a numeric setting: always finite, and within the bounds given (``gt`` / ``ge`` below,
    ``lt`` / ``le`` above; none: any finite value)."""

    gt: Optional[float] = None
    ge: Optional[float] = None
    lt: Optional[float] = None
    le: Optional[float] = None

    def __post_init__(self) -> None:
        if (self.gt is not None and self.ge is not None) or (self.lt is not None and self.le is not None):
            raise TypeError(f"{self!r}: give at most one lower bound (gt | ge) and one upper bound (lt | le)")

    def allows(self, value: float) -> bool:
        return (math.isfinite(value) and (self.gt is None or value > self.gt) and (self.ge is None or value >= self.ge)
                and (self.lt is None or value < self.lt) and (self.le is None or value <= self.le))

    @property
    def bounds(self) -> str:
        """"> 0", ">= 1", "[0, 1)", "(0, 180]"; empty without bounds."""
        lo = f"({self.gt:g}" if self.gt is not None else f"[{self.ge:g}" if self.ge is not None else ""
        hi = f"{self.lt:g})" if self.lt is not None else f"{self.le:g}]" if self.le is not None else ""
        if lo and hi:
            return f"{lo}, {hi}"
        if lo:
            return f"{'>' if lo[0] == '(' else '>='} {lo[1:]}"
        if hi:
            return f"{'<' if hi[-1] == ')' else '<='} {hi[:-1]}"
        return ""

    def __str__(self) -> str:
        return f"finite, {self.bounds}" if self.bounds else "finite"


def ranges_of(cls: type) -> Dict[str, Range]:
    """The ``RANGES`` table of dataclass ``cls`` (inherited ones included); a name that is no field is a typo."""
    table: Dict[str, Range] = getattr(cls, "RANGES", None) or {}
    stray = sorted(set(table) - {f.name for f in dataclasses.fields(cls)})
    if stray:
        raise TypeError(f"{cls.__name__}.RANGES names no field: {stray}")
    return table


def range_problems(rng: Range, value: Any, key: str) -> List[str]:
    """What is wrong with ``value`` of setting ``key`` against ``rng`` (empty: nothing); the items of a list or
    tuple are checked each. None passes (an Optional's "unset"; whether None is allowed is the type check's)."""
    if value is None:
        return []
    if isinstance(value, (list, tuple)):
        return [p for i, v in enumerate(value) for p in range_problems(rng, v, f"{key}[{i}]")]
    if isinstance(value, bool) or not isinstance(value, numbers.Real):  # True is no number of anything
        return [f"config key {key!r}: expected a number ({rng}), got {type(value).__name__} {value!r}"]
    if rng.allows(value):
        return []
    return [f"config key {key!r} = {value!r}: {'not finite' if not math.isfinite(value) else 'out of range'} "
            f"(allowed: {rng})"]


def check_ranges(obj: Any, where: str = "") -> None:
    """Raise :class:`ConfigError` listing every field of dataclass instance ``obj`` outside its range (its own
    fields; nested groups check theirs when they are built)."""
    problems = [p for name, rng in ranges_of(type(obj)).items()
                for p in range_problems(rng, getattr(obj, name), f"{where}.{name}" if where else name)]
    if problems:
        raise ConfigError(problems)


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
    of the wrong type raise :class:`ConfigTypeError` naming the dotted key (rules in the module docstring), values
    outside their ``RANGES`` a :class:`ConfigError`; either lists every bad key of ``data`` (nested groups too).
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls} is not a dataclass")
    data = dict(data or {})
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"unknown config key(s) {unknown} in {where or cls.__name__}; known: {sorted(names)}")
    ranges = ranges_of(cls)
    kwargs = {}
    problems: List[str] = []
    wrong_type = False
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        key = f"{where}.{f.name}" if where else f.name
        try:
            value = check_value(hints.get(f.name), data[f.name], key)
        except ConfigError as exc:  # this key (or a group's keys) is wrong: go on, the message lists every one
            problems.extend(exc.problems)
            wrong_type = wrong_type or isinstance(exc, ConfigTypeError)
            continue
        if f.name in ranges:
            problems.extend(range_problems(ranges[f.name], value, key))
        kwargs[f.name] = value
    if problems:
        raise (ConfigTypeError if wrong_type else ConfigError)(problems)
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
