"""File-backed camera: serves a folder or a glob of images in sorted order, one per trigger, deterministic."""

from __future__ import annotations

import glob
import os

import cv2

from appliance.base.errors import CameraError, CameraNotFoundError
from drivers.camera.base import Camera, Frame, SoftwareTriggers

# What a folder pattern serves (a glob picks its own files).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


class FileCamera(Camera):
    backend_name = "files"

    def _open(self) -> None:
        pattern = self.settings.files.pattern
        if not pattern:
            raise CameraNotFoundError("camera.files.pattern is empty", backend=self.backend_name)
        if os.path.isdir(pattern):
            names = sorted(os.listdir(pattern))
            self._paths = [os.path.join(pattern, n) for n in names if n.lower().endswith(IMAGE_SUFFIXES)]
        else:
            self._paths = sorted(glob.glob(pattern))
        if not self._paths:
            raise CameraNotFoundError(f"no image matches {pattern!r}", backend=self.backend_name)
        self._index = 0
        self._triggers = SoftwareTriggers(self.backend_name)
        self._frame_id = 0

    def _trigger(self) -> float:
        return self._triggers.fire()

    def _grab(self, timeout_s: float) -> Frame:
        t = self._triggers.take(timeout_s)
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
