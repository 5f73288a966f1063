"""The ``delayed`` locator backend: another backend behind a fixed extra time per target.

For tests and soaks only (``locator.backend: delayed``): ``locator.delayed.inner`` does the
matching, and every ``locator.delayed.every``-th target first waits ``locator.delayed.delay_s``.
A large delay hangs the locate thread, which is how the systemd watchdog test hangs a real
``gangue run``; ``set_delay`` lets the demo's ``slow-match`` fault slow matching down for a while.
The delay is spent in ``locate_prepared`` (the sorting-time path), after the inner backend is warm.
"""

from __future__ import annotations

import dataclasses
import itertools
import threading
from collections.abc import Callable

import numpy as np

from appliance.base.errors import ConfigError
from appliance.locator import Box, LocateResult, Locator, MatchSet, PreparedTarget, registry
from appliance.locator.settings import LocatorSettings


class DelayedLocator(Locator):
    backend_name = "delayed"

    def __init__(self, settings: LocatorSettings) -> None:
        super().__init__(settings)
        inner = settings.delayed.inner
        if inner == self.backend_name:
            raise ConfigError("", "locator.delayed.inner", "cannot be 'delayed' itself")
        self.inner = registry.load(inner)(dataclasses.replace(settings, backend=inner))
        self.backend_name = f"delayed({self.inner.backend_name})"
        self._delay_s = settings.delayed.delay_s
        self._every = settings.delayed.every
        self._count = itertools.count(1)
        self._wake = threading.Event()  # set: cut a delay in progress short (set_delay)

    def set_delay(self, delay_s: float, every: int | None = None) -> None:
        """Change the delay from now on (a delay already being spent ends early when lowered)."""
        if delay_s < self._delay_s:
            self._wake.set()
        self._delay_s = max(0.0, delay_s)
        if every is not None:
            self._every = max(1, every)

    @property
    def delay_s(self) -> float:
        return self._delay_s

    def warm_up(self) -> None:
        self.inner.warm_up()

    def prepare(
        self,
        recognition: np.ndarray,
        polygon: np.ndarray,
        yield_to: Callable[[], None] | None = None,
        scale_hint: float | None = None,
    ) -> PreparedTarget:
        return self.inner.prepare(recognition, polygon, yield_to, scale_hint)

    def locate_prepared(
        self,
        prepared: PreparedTarget,
        sorting: np.ndarray,
        search_box: Box | None = None,
        scale_hint: float | None = None,
        global_search: bool = False,
    ) -> LocateResult:
        if self._delay_s > 0 and next(self._count) % self._every == 0:
            self._wake.clear()
            self._wake.wait(self._delay_s)
        return self.inner.locate_prepared(prepared, sorting, search_box, scale_hint, global_search)

    def _match(
        self, prepared: PreparedTarget, sorting_crop: np.ndarray, timings: dict[str, float], scale_hint: float | None
    ) -> MatchSet:  # pragma: no cover - locate_prepared delegates whole
        return self.inner._match(prepared, sorting_crop, timings, scale_hint)


registry.register("delayed", DelayedLocator)
