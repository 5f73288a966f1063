"""Camera base class: open, software trigger, grab with timeout, shutdown (safe twice)."""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from appliance.config import CameraSettings
from appliance.errors import CameraError, CameraTimeoutError
from drivers.registry import BackendRegistry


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

    def open(self) -> None:
        if self._closed:
            raise CameraError("camera is shut down", backend=self.backend_name)
        if not self._opened:
            self._open()
            self._opened = True

    def trigger(self) -> float:
        """Fire a software trigger; returns the host time of the trigger."""
        self._require_open()
        return self._trigger()

    def grab(self, timeout_s: float | None = None) -> Frame:
        self._require_open()
        return self._grab(self.settings.grab_timeout_s if timeout_s is None else timeout_s)

    def shutdown(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if self._opened:
            self._shutdown()

    def _require_open(self) -> None:
        if not self._opened or self._closed:
            raise CameraError("camera is not open", backend=self.backend_name)

    @abstractmethod
    def _open(self) -> None: ...

    @abstractmethod
    def _trigger(self) -> float: ...

    @abstractmethod
    def _grab(self, timeout_s: float) -> Frame: ...

    def _shutdown(self) -> None:  # noqa: B027 - optional hook
        pass


registry: BackendRegistry[Camera] = BackendRegistry("camera", {"files": "drivers.camera.files:FileCamera"})


def open_camera(settings: CameraSettings) -> Camera:
    camera = registry.load(settings.backend)(settings)
    camera.open()
    return camera
