"""Typed configuration: frozen dataclasses overridden from nested mappings (YAML).

Each module keeps its own dataclass beside its code (``frontend/config.py``,
...); :func:`from_mapping` fills one from a dict, recursing into nested
dataclasses. Unknown keys, wrong types and bad enum values raise
:class:`vio.errors.ConfigError` with the dotted key and a suggestion.
:func:`to_mapping` is the inverse (used for ``config.yaml`` dumps), so a
parameter is declared in exactly one place.
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import types
import typing
from typing import Any, TypeVar

from vio.errors import ConfigError

T = TypeVar("T")


def _convert(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, where)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if errors else f"{where}: invalid value {value!r}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
        return from_mapping(tp, value, where)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        choices = [m.value for m in tp]
        for m in tp:
            if value == m.value or (isinstance(value, str) and value.lower() == m.name.lower()):
                return m
        raise ConfigError(f"{where}: {value!r} is not one of {choices}")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__}")
        args = typing.get_args(tp)
        item = args[0] if args else Any
        items = [_convert(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def from_mapping(cls: type[T], data: dict[str, Any] | None, where: str = "") -> T:
    """Build dataclass ``cls`` from defaults overridden by ``data`` (nested dicts)."""
    data = data or {}
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        dotted = f"{where}.{key}" if where else str(key)
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f"; did you mean '{close[0]}'?" if close else f"; known keys: {', '.join(fields)}"
            raise ConfigError(f"{dotted}: unknown key{hint}")
        kwargs[key] = _convert(value, hints[key], dotted)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where or cls.__name__}: {err}") from err


def to_mapping(obj: Any) -> Any:
    """Dataclass -> plain dicts/lists/scalars (enums as their values)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (list, tuple)):
        return [to_mapping(v) for v in obj]
    return obj


def require(section: str, cfg: Any, names: tuple[str, ...], ok: Any, rule: str) -> None:
    """The one validation style of every config dataclass (called from ``__post_init__``, so an invalid
    configuration cannot be built): ``ConfigError("section.name: must be RULE, got VALUE")`` for the first
    of ``names`` whose value fails ``ok(value)``."""
    for name in names:
        value = getattr(cfg, name)
        if not ok(value):
            key = f"{section}.{name}" if section else name
            raise ConfigError(f"{key}: must be {rule}, got {value!r}")


def read_yaml(path: Any, what: str) -> Any:
    """The parsed content of the YAML file ``path`` (None for an empty file); a missing file or invalid YAML is
    one ConfigError naming the file (and line): ``PATH: WHAT file not found``, ``PATH:LINE: not valid YAML``."""
    from pathlib import Path

    import yaml

    path = Path(path)
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: {what} file not found") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        raise ConfigError(f"{where}: not valid YAML ({getattr(err, 'problem', err)})") from err
