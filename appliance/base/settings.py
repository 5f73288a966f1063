"""YAML -> typed, frozen dataclasses, at one boundary.

Every section of the configuration is a frozen dataclass whose fields carry a default, a one-line
doc and optional bounds. ``build`` walks a mapping against such a class, rejects unknown keys and
names the file and the dotted key path of anything that is wrong.
"""

from __future__ import annotations

import dataclasses
import os
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

from appliance.base.errors import ConfigError

T = TypeVar("T")

_MISSING = dataclasses.MISSING


def setting(
    default: Any = _MISSING,
    *,
    doc: str,
    min: float | None = None,
    max: float | None = None,
    factory: Any = _MISSING,
) -> Any:
    """A dataclass field with documentation and bounds (checked by ``build``)."""
    meta = {"doc": doc, "min": min, "max": max}
    if factory is not _MISSING:
        return dataclasses.field(default_factory=factory, metadata=meta)
    if default is _MISSING:
        return dataclasses.field(metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def build(cls: type[T], data: Any, *, file: str, key: str = "", base_dir: Path | None = None) -> T:
    """Build dataclass ``cls`` from ``data``; relative paths resolve against ``base_dir``."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(file, key, f"expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = _join(key, str(unknown[0]))
        raise ConfigError(file, where, f"unknown key (valid keys here: {', '.join(sorted(fields))})")
    values: dict[str, Any] = {}
    for name, f in fields.items():
        path = _join(key, name)
        if name in data:
            values[name] = _convert(hints[name], data[name], file=file, key=path, base_dir=base_dir)
            _check_bounds(f, values[name], file=file, key=path)
        elif f.default is _MISSING and f.default_factory is _MISSING:
            hint = hints[name]
            if dataclasses.is_dataclass(hint):
                values[name] = build(hint, {}, file=file, key=path, base_dir=base_dir)  # type: ignore[arg-type]
            else:
                raise ConfigError(file, path, "required key is missing")
    return cls(**values)


def _join(key: str, name: str) -> str:
    return f"{key}.{name}" if key else name


def _check_bounds(f: dataclasses.Field[Any], value: Any, *, file: str, key: str) -> None:
    lo, hi = f.metadata.get("min"), f.metadata.get("max")
    if isinstance(value, bool) or not isinstance(value, int | float):
        return
    if lo is not None and value < lo:
        raise ConfigError(file, key, f"must be >= {lo}, got {value}")
    if hi is not None and value > hi:
        raise ConfigError(file, key, f"must be <= {hi}, got {value}")


def _convert(hint: Any, value: Any, *, file: str, key: str, base_dir: Path | None) -> Any:
    origin = get_origin(hint)
    if origin in (Union, types.UnionType):
        args = get_args(hint)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(arg, value, file=file, key=key, base_dir=base_dir)
            except ConfigError as exc:
                errors.append(exc.message)
        raise ConfigError(file, key, "; ".join(errors))
    if origin is Literal:
        choices = get_args(hint)
        if value not in choices:
            raise ConfigError(file, key, f"must be one of {', '.join(map(repr, choices))}, got {value!r}")
        return value
    if origin is tuple:
        args = get_args(hint)
        if not isinstance(value, list | tuple):
            raise ConfigError(file, key, f"expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(
                _convert(args[0], v, file=file, key=f"{key}[{i}]", base_dir=base_dir) for i, v in enumerate(value)
            )
        if len(value) != len(args):
            raise ConfigError(file, key, f"expected a list of {len(args)} items, got {len(value)}")
        return tuple(
            _convert(a, v, file=file, key=f"{key}[{i}]", base_dir=base_dir)
            for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if origin is dict:
        kt, vt = get_args(hint)
        if not isinstance(value, dict):
            raise ConfigError(file, key, f"expected a mapping, got {type(value).__name__}")
        return types.MappingProxyType(
            {
                _convert(kt, k, file=file, key=key, base_dir=base_dir): _convert(
                    vt, v, file=file, key=f"{key}.{k}", base_dir=base_dir
                )
                for k, v in value.items()
            }
        )
    if dataclasses.is_dataclass(hint):
        return build(hint, value, file=file, key=key, base_dir=base_dir)  # type: ignore[arg-type]
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(file, key, f"expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(file, key, f"expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(file, key, f"expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(file, key, f"expected a string, got {value!r}")
        return value
    if hint is Path:
        if not isinstance(value, str) or not value:
            raise ConfigError(file, key, f"expected a path, got {value!r}")
        p = Path(value).expanduser()
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p
        return Path(os.path.normpath(p))  # 'config/../models' and 'models' are the same place
    raise ConfigError(file, key, f"unsupported setting type {hint!r}")  # a programming error, named anyway


def describe(cls: type[Any], prefix: str = "") -> list[tuple[str, str, str, str]]:
    """(key path, type, default, doc) for every leaf setting: used to check the documentation."""
    rows: list[tuple[str, str, str, str]] = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        path = _join(prefix, f.name)
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            rows.extend(describe(hint, path))  # type: ignore[arg-type]
            continue
        if f.default is not _MISSING:
            default = repr(f.default)
        elif f.default_factory is not _MISSING:
            default = repr(f.default_factory())
        else:
            default = "(required)"
        rows.append((path, _type_name(hint), default, str(f.metadata.get("doc", ""))))
    return rows


def _type_name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")
