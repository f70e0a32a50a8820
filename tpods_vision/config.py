"""Config loading: frozen dataclasses from TOML, validated at the edge.

Every config in the project is a frozen dataclass with defaults in code. A TOML
table overrides only the keys it sets. :func:`from_dict` validates recursively:
an unknown key, a wrong type or a value out of range raises :class:`ConfigError`
naming the file, the dotted key path and what was expected.

Range checks are declared on the dataclass field with
``field(default=..., metadata=bounds(lo, hi))`` or ``metadata=choices(...)``.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file or table is invalid; the message names file, key and expectation."""

    def __init__(self, source: str, key: str, expected: str, got: Any = None):
        self.source, self.key, self.expected = source, key, expected
        got_txt = "" if got is None else f", got {got!r}"
        super().__init__(f"{source}: key '{key}': expected {expected}{got_txt}")


def bounds(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
           hi_open: bool = False) -> dict:
    """Field metadata declaring a numeric range (closed unless ``*_open``)."""
    return {"bounds": (lo, hi, lo_open, hi_open)}


def choices(*values: Any) -> dict:
    """Field metadata declaring the allowed values of a field."""
    return {"choices": tuple(values)}


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp)).replace("typing.", "")


def _convert(value: Any, tp: Any, source: str, key: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(value, a, source, key)
            except ConfigError as e:
                errors.append(e.expected)
        raise ConfigError(source, key, " or ".join(errors), value)
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(source, key, f"one of {list(args)}", value)
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(source, key, f"a table ({_type_name(tp)})", value)
        return from_dict(tp, value, source=source, prefix=key)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(source, key, "an array", value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], source, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(source, key, f"an array of {len(args)} items", value)
        return tuple(_convert(v, a, source, f"{key}[{i}]") for i, (v, a) in
                     enumerate(zip(value, args, strict=True)))
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(source, key, "a table", value)
        kt, vt = args if args else (str, Any)
        return {k: _convert(v, vt, source, f"{key}.{k}") for k, v in value.items()}
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(source, key, "a number", value)
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(source, key, "an integer", value)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(source, key, "true or false", value)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(source, key, "a string", value)
        return value
    raise ConfigError(source, key, f"a value of type {_type_name(tp)}", value)


def _check_meta(value: Any, meta: Mapping, source: str, key: str) -> None:
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(source, key, f"one of {list(meta['choices'])}", value)
    if "bounds" in meta and value is not None:
        lo, hi, lo_open, hi_open = meta["bounds"]
        vals = value if isinstance(value, tuple) else (value,)
        for v in vals:
            if lo is not None and (v < lo or (lo_open and v == lo)):
                rel = ">" if lo_open else ">="
                raise ConfigError(source, key, f"a value {rel} {lo}", value)
            if hi is not None and (v > hi or (hi_open and v == hi)):
                rel = "<" if hi_open else "<="
                raise ConfigError(source, key, f"a value {rel} {hi}", value)


def from_dict(cls: type[T], data: Mapping[str, Any], *, source: str = "<config>",
              prefix: str = "", base: T | None = None) -> T:
    """Build dataclass ``cls`` from a mapping, overriding ``base`` (or the defaults).

    Parameters
    ----------
    cls : type
        A dataclass type.
    data : Mapping
        Parsed TOML table; keys it lacks keep the value of ``base`` or the default.
    source : str
        File name used in error messages.
    prefix : str
        Dotted key path of this table, for error messages.
    base : cls, optional
        Instance whose values are overridden.

    Raises
    ------
    ConfigError
        Unknown key, wrong type, or value out of range.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(source, prefix or "<root>", "a table", data)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    hints = typing.get_type_hints(cls)
    for k in data:
        if k not in fields:
            path = f"{prefix}.{k}" if prefix else k
            raise ConfigError(source, path, f"one of the known keys {sorted(fields)}",
                              "unknown key")
    kwargs = {}
    for name, f in fields.items():
        path = f"{prefix}.{name}" if prefix else name
        if name in data:
            tp = hints[name]
            if dataclasses.is_dataclass(tp) and isinstance(data[name], Mapping):
                sub_base = getattr(base, name) if base is not None else None
                val = from_dict(tp, data[name], source=source, prefix=path, base=sub_base)
            else:
                val = _convert(data[name], tp, source, path)
            _check_meta(val, f.metadata, source, path)
            kwargs[name] = val
        elif base is not None:
            kwargs[name] = getattr(base, name)
    try:
        obj = cls(**kwargs)
    except (ValueError, TypeError) as e:
        raise ConfigError(source, prefix or "<root>", str(e)) from e
    return obj


def read_toml(path: str | Path) -> dict:
    """Parse a TOML file; a syntax error names the file."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(str(path), "<file>", "an existing TOML file", "missing") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(str(path), "<file>", f"valid TOML ({e})") from None


def load(cls: type[T], path: str | Path | None = None, *, section: str | None = None,
         base: T | None = None) -> T:
    """Load ``cls`` from ``path`` (optionally from one ``[section]`` table).

    With ``path=None`` the defaults (or ``base``) are returned.
    """
    if path is None:
        return base if base is not None else cls()
    data = read_toml(path)
    if section is not None:
        data = data.get(section, {})
    return from_dict(cls, data, source=str(path), prefix=section or "", base=base)
