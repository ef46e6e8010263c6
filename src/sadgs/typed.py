"""Plain data (parsed JSON or YAML) into typed dataclasses, every key and value checked.

The one converter behind a run's `config.json`, a batch manifest's settings and a synthetic scene spec: a key
the dataclass does not have, a value of the wrong type or outside a `Literal`'s choices is a `SettingError`
whose message starts with the key's dotted path, so each reader can turn it into a one-line error naming its
file.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, Literal, Optional, Union

_UNIONS = (Union, types.UnionType)


class SettingError(ValueError):
    """A key or value that the dataclass cannot take; the message starts with the key's dotted path."""


def describe(tp: Any) -> str:
    """What a value of type `tp` looks like in a JSON or YAML file, for error messages."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Literal:
        return "one of " + ", ".join(map(str, args))
    if origin in _UNIONS:
        return " or ".join(describe(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_plural(args[0])}"
        return f"a list of {len(args)} {_plural(args[0]) if len(set(args)) == 1 else 'values'}"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    return {type(None): "null", bool: "true or false", int: "an integer", float: "a number", str: "a string",
            Path: "a path"}.get(tp, getattr(tp, "__name__", str(tp)))


def _plural(tp: Any) -> str:
    return {bool: "booleans", int: "integers", float: "numbers", str: "strings", Path: "paths"}.get(
        tp, "lists" if typing.get_origin(tp) is tuple else "mappings" if dataclasses.is_dataclass(tp) else "values")


def _key(where: str, name: str) -> str:
    return f"{where}.{name}" if where else name


def convert(value: Any, tp: Any, where: str, base: Optional[Path] = None) -> Any:
    """`value` as the annotated type `tp` wants it. A relative path is taken relative to `base` when given
    (a manifest's folder), else kept as written."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in _UNIONS:
        if value is None and type(None) in args:
            return None
        for option in (a for a in args if a is not type(None)):
            try:
                return convert(value, option, where, base)
            except SettingError:
                continue
    elif origin is Literal:
        if value in args and not isinstance(value, bool):
            return value
    elif dataclasses.is_dataclass(tp):
        if isinstance(value, dict):
            return build(tp, value, where, base)
    elif origin is tuple:
        if isinstance(value, (list, tuple)):
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(convert(v, args[0], f"{where}[{i}]", base) for i, v in enumerate(value))
            if len(value) == len(args):
                return tuple(convert(v, a, f"{where}[{i}]", base) for i, (v, a) in enumerate(zip(value, args)))
    elif tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    elif tp is Path:
        if isinstance(value, (str, Path)):
            path = Path(value).expanduser()
            return (base / path).resolve() if base is not None and not path.is_absolute() else path
    else:
        raise TypeError(f"{where}: no conversion for the annotated type {tp!r}")
    raise SettingError(f"{where}: {value!r} is not {describe(tp)}")


def _fields(cls: type, data: Any, where: str) -> tuple[dict[str, dataclasses.Field], dict[str, Any]]:
    if not isinstance(data, dict):
        raise SettingError(f"{where or 'the top level'}: {data!r} is not a mapping")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [key for key in data if key not in fields]
    if unknown:
        raise SettingError(f"{_key(where, str(unknown[0]))}: unknown key (known: {', '.join(fields)})")
    return fields, typing.get_type_hints(cls)


def build(cls: type, data: Any, where: str = "", base: Optional[Path] = None) -> Any:
    """A `cls` from a mapping: absent keys take the field's default; a field without one must be present."""
    fields, hints = _fields(cls, data, where)
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = convert(data[name], hints[name], _key(where, name), base)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise SettingError(f"{_key(where, name)}: missing")
    return cls(**kwargs)


def update(obj: Any, data: Any, where: str = "", base: Optional[Path] = None) -> Any:
    """`obj` (a dataclass) with the mapping `data` put in; a nested mapping updates that section in place of
    replacing it, so a manifest can set one field of a section."""
    fields, hints = _fields(type(obj), data, where)
    changes = {}
    for name, value in data.items():
        current = getattr(obj, name)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            changes[name] = update(current, value, _key(where, name), base)
        else:
            changes[name] = convert(value, hints[name], _key(where, name), base)
    return dataclasses.replace(obj, **changes)
