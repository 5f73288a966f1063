"""Camera base class: open, trigger, grab with timeout, shutdown (safe twice), and reconnection.

A backend raises ``CameraDisconnectedError`` when its camera stops answering. The base class then
releases the backend's handles and reopens the camera on a later ``trigger``/``grab`` once the
backoff wait has passed (``camera.reconnect_delay_s``, doubled per failed attempt up to
``camera.reconnect_delay_max_s``). Until then those calls fail at once with
``CameraDisconnectedError``: the caller (the service's control loop) fails the targets of that
capture and carries on, instead of blocking on a camera that is not there.
"""

from __future__ import annotations

import logging
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from appliance.base.backoff import Backoff
from appliance.base.errors import CameraDisconnectedError, CameraError, CameraTimeoutError
from appliance.base.registry import BackendRegistry
from drivers.camera.settings import CameraSettings

log = logging.getLogger(__name__)

R = TypeVar("R")


@dataclass(frozen=True)
class Frame:
    """One sorting image. ``host_time`` is the host monotonic time of the exposure."""

    image: np.ndarray
    host_time: float
    frame_id: int
    camera_time: float | None = None


class SoftwareTriggers:
    """Software triggers waiting for their grab, oldest first: the shared part of the cameras that
    produce a frame on demand (files, simulator)."""

    def __init__(self, backend: str) -> None:
        self.backend = backend
        self._pending: list[float] = []
        self._cond = threading.Condition()

    def fire(self) -> float:
        t = time.monotonic()
        with self._cond:
            self._pending.append(t)
            self._cond.notify()
        return t

    def take(self, timeout_s: float) -> float:
        """Host time of the oldest unserved trigger; CameraTimeoutError when none comes in time."""
        with self._cond:
            if not self._cond.wait_for(lambda: bool(self._pending), timeout=timeout_s):
                raise CameraTimeoutError(f"no trigger within {timeout_s:.3f} s", backend=self.backend)
            return self._pending.pop(0)


class Camera(ABC):
    backend_name = "abstract"

    def __init__(self, settings: CameraSettings) -> None:
        self.settings = settings
        self._opened = False
        self._closed = False
        self._lock = threading.Lock()
        # Reconnection state, guarded by _lock (trigger and grab may come from different threads).
        self._lost: CameraError | None = None
        self._retry_at = 0.0
        self._backoff = Backoff(settings.reconnect_delay_s, settings.reconnect_delay_max_s)
        self.reconnects = 0  # successful reopenings after a loss

    @property
    def connected(self) -> bool:
        """False from a disconnect until the camera has been reopened."""
        return self._opened and not self._closed and self._lost is None

    def open(self) -> None:
        if self._closed:
            raise CameraError("camera is shut down", backend=self.backend_name)
        if not self._opened:
            self._open()
            self._opened = True

    def trigger(self) -> float:
        """Fire a trigger (software mode; a no-op in hardware mode); returns its host time."""
        self._require_open()
        self._ensure_connected()
        return self._guard(self._trigger)

    def grab(self, timeout_s: float | None = None) -> Frame:
        self._require_open()
        self._ensure_connected()
        wait = self.settings.grab_timeout_s if timeout_s is None else timeout_s
        return self._guard(lambda: self._grab(wait))

    def shutdown(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            lost = self._lost is not None
        if self._opened and not lost:  # a lost camera's handles were released already
            self._shutdown()

    def _require_open(self) -> None:
        if not self._opened or self._closed:
            raise CameraError("camera is not open", backend=self.backend_name)

    def _guard(self, call: Callable[[], R]) -> R:
        try:
            return call()
        except CameraDisconnectedError as exc:
            self._mark_lost(exc)
            raise

    def _mark_lost(self, exc: CameraError) -> None:
        with self._lock:
            if self._lost is not None or self._closed:
                return
            self._lost = exc
            self._backoff.reset()
            wait = self._backoff.next_wait()
            self._retry_at = time.monotonic() + wait
            self._release()
        log.error("camera lost: %s; reopening in %.2f s", exc, wait)

    def _ensure_connected(self) -> None:
        """Reopen a lost camera once its backoff wait is over; until then fail fast."""
        with self._lock:
            if self._lost is None:
                return
            cause = self._lost
            now = time.monotonic()
            if now < self._retry_at:
                raise CameraDisconnectedError(
                    f"camera lost ({cause}); next reconnect attempt in {self._retry_at - now:.2f} s",
                    backend=self.backend_name,
                )
            try:
                self._open()
            except CameraError as exc:
                self._release()  # whatever the failed attempt opened half-way
                wait = self._backoff.next_wait()
                self._retry_at = time.monotonic() + wait
                raise CameraDisconnectedError(
                    f"camera lost ({cause}); reconnect failed: {exc}; next attempt in {wait:.2f} s",
                    backend=self.backend_name,
                ) from exc
            self._lost = None
            self._backoff.reset()
            self.reconnects += 1
        log.info("camera reopened after a loss (%d reconnects so far)", self.reconnects)

    def _release(self) -> None:
        """Drop the handles of a lost camera; a release that fails too is expected (it is gone)."""
        try:
            self._abandon()
        except CameraError as exc:
            log.debug("releasing a lost camera: %s", exc)

    @abstractmethod
    def _open(self) -> None:
        """Connect and configure. Also called to reopen after a loss: must start from scratch."""

    @abstractmethod
    def _trigger(self) -> float: ...

    @abstractmethod
    def _grab(self, timeout_s: float) -> Frame: ...

    def _shutdown(self) -> None:  # noqa: B027 - optional hook
        pass

    def _abandon(self) -> None:
        """Release a camera that stopped answering; backends override it to skip talking to it."""
        self._shutdown()


# Imported on first use: the aravis backend needs PyGObject and Debian's gir1.2-aravis-0.8, which a
# files-only or V4L2 installation does not have.
registry: BackendRegistry[Camera] = BackendRegistry(
    "camera",
    {
        "files": "drivers.camera.files:FileCamera",
        "aravis": "drivers.camera.aravis:AravisCamera",
        "v4l2": "drivers.camera.v4l2:V4l2Camera",
    },
)


def open_camera(settings: CameraSettings) -> Camera:
    camera = registry.load(settings.backend)(settings)
    camera.open()
    return camera
