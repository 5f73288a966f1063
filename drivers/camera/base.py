"""Camera base class: open, software trigger, grab with timeout, shutdown (safe twice)."""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from appliance.config import CameraSettings
from appliance.errors import CameraError
from drivers.registry import BackendRegistry


@dataclass(frozen=True)
class Frame:
    """One sorting image. ``host_time`` is the host monotonic time of the exposure."""

    image: np.ndarray
    host_time: float
    frame_id: int
    camera_time: float | None = None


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
