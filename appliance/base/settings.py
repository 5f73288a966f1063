"""YAML -> typed, frozen dataclasses, at one boundary.

Every section of the configuration is a frozen dataclass whose fields carry a default, a one-line
doc and optional bounds. ``build`` walks a mapping against such a class, rejects unknown keys and
names the file and the dotted key path of anything that is wrong: a class's own check across its fields
(``__post_init__`` raising ValueError or GangueError) is reported at the key path of its section.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin

from appliance.base.errors import ConfigError, GangueError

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
    """Build dataclass ``cls`` from ``data``; relative paths resolve against ``base_dir``.

    Every error of ``data`` is found before raising: one ``ConfigError`` lists them all (``errors``)."""
    errors: list[ConfigError] = []
    value = collect(cls, data, file=file, key=key, base_dir=base_dir, errors=errors)
    if errors or value is None:
        raise ConfigError.combine(errors)
    return value


def collect(
    cls: type[T], data: Any, *, file: str, key: str = "", base_dir: Path | None = None, errors: list[ConfigError]
) -> T | None:
    """``build`` that appends its errors to ``errors`` instead of raising. A bad value with a default
    takes the default, so the checks across keys can still run on the result; None when a required
    value is missing or bad."""
    try:
        return _build(cls, data, key, _Context(file, base_dir, errors))
    except ConfigError as exc:
        errors.append(exc)
    except _Invalid:
        pass
    return None


@dataclasses.dataclass
class _Context:
    file: str
    base_dir: Path | None
    errors: list[ConfigError]

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(self.file, key, message)


class _Invalid(Exception):
    """A value that could not be built; its errors are recorded in the context."""


def _build(cls: type[T], data: Any, key: str, ctx: _Context) -> T:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ctx.error(key, f"expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    known = len(ctx.errors)  # errors found before this section's own
    for name in sorted(set(data) - set(fields), key=str):
        close = closest(str(name), list(fields))
        hint = f"did you mean {close!r}? " if close else ""
        ctx.errors.append(
            ctx.error(_join(key, str(name)), f"unknown key ({hint}valid keys here: {', '.join(sorted(fields))})")
        )
    values: dict[str, Any] = {}
    failed = False
    for name, f in fields.items():
        path = _join(key, name)
        if name in data:
            try:
                values[name] = _value(hints[name], data[name], path, ctx)
                _check_bounds(f, values[name], ctx, path)
            except (ConfigError, _Invalid) as exc:
                if isinstance(exc, ConfigError):
                    ctx.errors.append(exc)
                if f.default is not _MISSING:
                    values[name] = f.default
                elif f.default_factory is not _MISSING:
                    values[name] = f.default_factory()
                else:
                    values.pop(name, None)
                    failed = True
        elif f.default is _MISSING and f.default_factory is _MISSING:
            hint = hints[name]
            if dataclasses.is_dataclass(hint):
                try:
                    values[name] = _build(hint, {}, path, ctx)  # type: ignore[arg-type]
                except (ConfigError, _Invalid) as exc:
                    if isinstance(exc, ConfigError):
                        ctx.errors.append(exc)
                    failed = True
            else:
                ctx.errors.append(ctx.error(path, "required key is missing"))
                failed = True
    if failed:
        raise _Invalid
    try:
        return cls(**values)
    except ConfigError:
        raise
    except (GangueError, ValueError) as exc:  # the class's own check across its fields (__post_init__)
        if len(ctx.errors) > known:
            raise _Invalid from None  # it judged a default standing in for a bad value, reported already
        message = str(exc).removeprefix(f"{cls.__name__}: ") or type(exc).__name__
        raise ctx.error(key, message) from None


def closest(name: str, valid: list[str]) -> str | None:
    """The valid name nearest ``name`` (difflib, case ignored), None when none is near: "did you mean"."""
    lowered = {v.lower(): v for v in valid}
    close = difflib.get_close_matches(name.lower(), list(lowered), n=1)
    return lowered[close[0]] if close else None


def _join(key: str, name: str) -> str:
    return f"{key}.{name}" if key else name


def _check_bounds(f: dataclasses.Field[Any], value: Any, ctx: _Context, key: str) -> None:
    lo, hi = f.metadata.get("min"), f.metadata.get("max")
    if isinstance(value, bool) or not isinstance(value, int | float):
        return
    if lo is not None and value < lo:
        raise ctx.error(key, f"must be >= {lo}, got {value}")
    if hi is not None and value > hi:
        raise ctx.error(key, f"must be <= {hi}, got {value}")


def _items(pairs: list[tuple[str, Any, Any]], ctx: _Context) -> list[Any]:
    """Convert every (key, hint, value), recording each bad one; _Invalid after all are tried if any was bad."""
    out, bad = [], False
    for key, hint, value in pairs:
        try:
            out.append(_value(hint, value, key, ctx))
        except ConfigError as exc:
            ctx.errors.append(exc)
            bad = True
        except _Invalid:
            bad = True
    if bad:
        raise _Invalid
    return out


def _value(hint: Any, value: Any, key: str, ctx: _Context) -> Any:
    origin = get_origin(hint)
    if origin in (Union, types.UnionType):
        args = get_args(hint)
        if value is None and type(None) in args:
            return None
        messages: list[str] = []
        for arg in args:
            if arg is type(None):
                continue
            trial = _Context(ctx.file, ctx.base_dir, [])
            try:
                result = _value(arg, value, key, trial)
            except ConfigError as exc:
                trial.errors.append(exc)
            except _Invalid:
                pass
            else:
                if not trial.errors:
                    return result
            messages.extend(e.message if e.key == key else f"{e.key}: {e.message}" for e in trial.errors)
        raise ctx.error(key, "; ".join(messages))
    if origin is Literal:
        choices = get_args(hint)
        if not any(value == c and type(value) is type(c) for c in choices):
            close = closest(value, [c for c in choices if isinstance(c, str)]) if isinstance(value, str) else None
            hint_text = f" (did you mean {close!r}?)" if close else ""
            raise ctx.error(key, f"must be one of {', '.join(map(repr, choices))}, got {value!r}{hint_text}")
        return value
    if origin is tuple:
        args = get_args(hint)
        if not isinstance(value, list | tuple):
            raise ctx.error(key, f"expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_items([(f"{key}[{i}]", args[0], v) for i, v in enumerate(value)], ctx))
        if len(value) != len(args):
            raise ctx.error(key, f"expected a list of {len(args)} items, got {len(value)}")
        return tuple(_items([(f"{key}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value, strict=True))], ctx))
    if origin is dict:
        kt, vt = get_args(hint)
        if not isinstance(value, dict):
            raise ctx.error(key, f"expected a mapping, got {type(value).__name__}")
        pairs = [(key, kt, k) for k in value] + [(f"{key}.{k}", vt, v) for k, v in value.items()]
        items = _items(pairs, ctx)  # keys and values alike: every bad one is reported
        return types.MappingProxyType(dict(zip(items[: len(value)], items[len(value) :], strict=True)))
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, key, ctx)  # type: ignore[arg-type]
    if hint is bool:
        if not isinstance(value, bool):
            raise ctx.error(key, f"expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ctx.error(key, f"expected an integer, got {_short(value)}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ctx.error(key, f"expected a number, got {_short(value)}")
        try:
            number = float(value)
        except OverflowError:
            raise ctx.error(key, f"{_short(value)} is not a finite number") from None
        if not math.isfinite(number):
            raise ctx.error(key, f"{number} is not a finite number")  # NaN compares false with every bound
        return number
    if hint is str:
        if not isinstance(value, str):
            raise ctx.error(key, f"expected a string, got {_short(value)}")
        return value
    if hint is Path:
        if not isinstance(value, str) or not value:
            raise ctx.error(key, f"expected a path, got {_short(value)}")
        if "\0" in value:
            raise ctx.error(key, "a path cannot hold a NUL character")
        p = Path(value).expanduser()
        if not p.is_absolute() and ctx.base_dir is not None:
            p = ctx.base_dir / p
        return Path(os.path.normpath(p))  # 'config/../models' and 'models' are the same place
    raise ctx.error(key, f"unsupported setting type {hint!r}")  # a programming error, named anyway


def _short(value: Any, limit: int = 60) -> str:
    """``repr`` of a bad value, cut to ``limit`` characters (a 5000-digit integer stays one short line)."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 192:
        return f"an integer of about {int(value.bit_length() * math.log10(2)) + 1} digits"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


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
