"""File-backed camera: serves a glob of images in sorted order, deterministic."""

from __future__ import annotations

import glob
import threading
import time

import cv2

from appliance.errors import CameraError, CameraNotFoundError, CameraTimeoutError
from drivers.camera.base import Camera, Frame


class FileCamera(Camera):
    backend_name = "files"

    def _open(self) -> None:
        pattern = self.settings.files.pattern
        if not pattern:
            raise CameraNotFoundError("camera.files.pattern is empty", backend=self.backend_name)
        self._paths = sorted(glob.glob(pattern))
        if not self._paths:
            raise CameraNotFoundError(f"no image matches {pattern!r}", backend=self.backend_name)
        self._index = 0
        self._pending: list[float] = []
        self._cond = threading.Condition()
        self._frame_id = 0

    def _trigger(self) -> float:
        t = time.monotonic()
        with self._cond:
            self._pending.append(t)
            self._cond.notify()
        return t

    def _grab(self, timeout_s: float) -> Frame:
        with self._cond:
            if not self._cond.wait_for(lambda: bool(self._pending), timeout=timeout_s):
                raise CameraTimeoutError(f"no trigger within {timeout_s:.3f} s", backend=self.backend_name)
            t = self._pending.pop(0)
        if self._index >= len(self._paths):
            if not self.settings.files.loop:
                raise CameraError("all image files served (camera.files.loop is false)", backend=self.backend_name)
            self._index = 0
        path = self._paths[self._index]
        self._index += 1
        image = cv2.imread(path, cv2.IMREAD_COLOR)
        if image is None:
            raise CameraError(f"cannot read image {path}", backend=self.backend_name)
        self._frame_id += 1
        return Frame(image=image, host_time=t, frame_id=self._frame_id)
