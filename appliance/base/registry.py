"""Backends registered by name and imported on first use (python-can style)."""

from __future__ import annotations

import importlib
from typing import Generic, TypeVar

from appliance.base.errors import BackendUnavailableError, UnknownBackendError

T = TypeVar("T")


class BackendRegistry(Generic[T]):
    """Maps a backend name to ``"package.module:ClassName"`` and imports it only when asked for.

    ``kind`` names the family in error messages ("camera", "plc", ...).
    """

    def __init__(self, kind: str, builtins: dict[str, str]) -> None:
        self.kind = kind
        self._targets: dict[str, str | type[T]] = dict(builtins)

    def register(self, name: str, target: str | type[T]) -> None:
        """Add or replace a backend; ``target`` is a class or a lazy ``"module:Class"`` string."""
        self._targets[name] = target

    def names(self) -> list[str]:
        return sorted(self._targets)

    def load(self, name: str) -> type[T]:
        try:
            target = self._targets[name]
        except KeyError:
            raise UnknownBackendError(self.kind, name, self.names()) from None
        if not isinstance(target, str):
            return target
        module_name, _, attr = target.partition(":")
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            raise BackendUnavailableError(
                f"{self.kind} backend {name!r} needs a package that is not installed: {exc}", backend=name
            ) from exc
        cls: type[T] = getattr(module, attr)
        self._targets[name] = cls
        return cls
