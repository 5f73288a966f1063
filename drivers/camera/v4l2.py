"""USB (UVC) cameras through OpenCV's V4L2 backend.

V4L2 cameras stream continuously and have no trigger input here, so a software trigger means
"the next frame exposed after this call": the driver queue is one buffer deep (CAP_PROP_BUFFERSIZE
1), and the frame waiting in it, exposed before the trigger, is dropped before the grab.

Every requested setting is read back; a driver that silently keeps another value (a resolution it
does not offer, a fourcc it cannot send) is refused with the value it kept.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np

from appliance.base.errors import CameraDisconnectedError, CameraError, CameraNotFoundError
from drivers.camera.base import Camera, Frame
from drivers.camera.settings import CameraSettings

BACKEND = "v4l2"

# OpenCV's V4L2 backend passes CAP_PROP_AUTO_EXPOSURE to V4L2_CID_EXPOSURE_AUTO as is:
# 1 = V4L2_EXPOSURE_MANUAL. CAP_PROP_EXPOSURE is V4L2_CID_EXPOSURE_ABSOLUTE, in 100 us units.
V4L2_EXPOSURE_MANUAL = 1
EXPOSURE_UNIT_US = 100.0


@dataclass(frozen=True)
class V4l2Request:
    """What the settings ask of the driver, validated before any device is touched."""

    device: str
    fourcc: str
    width: int
    height: int
    fps: float
    exposure: float | None  # driver units (100 us)
    gain: float | None


def request_from_settings(settings: CameraSettings) -> V4l2Request:
    """Validate the camera settings for V4L2; CameraError names the key that cannot work."""
    v = settings.v4l2
    if not v.device:
        raise CameraError("camera.v4l2.device is empty (e.g. /dev/video0)", backend=BACKEND)
    if v.fourcc and (len(v.fourcc) != 4 or not v.fourcc.isascii()):
        raise CameraError(
            f"camera.v4l2.fourcc must be 4 ASCII characters (MJPG, YUYV), got {v.fourcc!r}", backend=BACKEND
        )
    if settings.trigger != "software":
        raise CameraError("camera.trigger: V4L2 cameras have no trigger input here; use software", backend=BACKEND)
    if settings.pixel_format:
        raise CameraError(
            "camera.pixel_format is the GenICam name; for V4L2 set camera.v4l2.fourcc and leave it empty",
            backend=BACKEND,
        )
    if settings.offset_x or settings.offset_y:
        raise CameraError("camera.offset_x/offset_y: V4L2 has no region offset; only width and height", backend=BACKEND)
    exposure = None
    if settings.exposure_us is not None:
        exposure = max(1.0, round(settings.exposure_us / EXPOSURE_UNIT_US))
    return V4l2Request(
        device=v.device,
        fourcc=v.fourcc,
        width=settings.width,
        height=settings.height,
        fps=v.fps,
        exposure=exposure,
        gain=settings.gain,
    )


def fourcc_text(code: float) -> str:
    n = int(code)
    return "".join(chr((n >> (8 * i)) & 0xFF) for i in range(4))


def list_devices() -> list[str]:
    """V4L2 device nodes, by-id names first (they name the same camera after re-plugging)."""
    by_id = "/dev/v4l/by-id"
    named = sorted(os.path.join(by_id, n) for n in os.listdir(by_id)) if os.path.isdir(by_id) else []
    nodes = sorted(os.path.join("/dev", n) for n in os.listdir("/dev") if n.startswith("video"))
    return named + nodes


class V4l2Camera(Camera):
    backend_name = BACKEND

    def __init__(self, settings: CameraSettings) -> None:
        super().__init__(settings)
        self.request = request_from_settings(settings)  # a bad setting fails before opening
        self._cap: cv2.VideoCapture | None = None
        self._io = threading.Lock()  # one VideoCapture, one caller at a time
        # Trigger times have their own lock: a trigger must not wait for a read in progress (up to a frame).
        self._pending_lock = threading.Lock()
        self._pending: list[float] = []
        self._frame_id = 0

    def _open(self) -> None:
        r = self.request
        if not os.path.exists(r.device):
            raise CameraNotFoundError(f"no V4L2 device {r.device} (camera.v4l2.device)", backend=BACKEND)
        cap = cv2.VideoCapture(r.device, cv2.CAP_V4L2)
        if not cap.isOpened():
            raise CameraError(
                f"cannot open {r.device}: not a capture device, busy, or no permission (video group)", backend=BACKEND
            )
        try:
            self._configure(cap, r)
        except CameraError:
            cap.release()
            raise
        with self._io, self._pending_lock:
            self._cap = cap
            self._pending.clear()

    def _configure(self, cap: cv2.VideoCapture, r: V4l2Request) -> None:
        # Order matters to V4L2: format and size before rate, buffers last (they are reallocated).
        if r.fourcc:
            self._set(cap, cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*r.fourcc), "camera.v4l2.fourcc", r.fourcc)
            got = fourcc_text(cap.get(cv2.CAP_PROP_FOURCC))
            if got != r.fourcc:
                raise CameraError(f"{r.device} refused fourcc {r.fourcc} (it sends {got})", backend=BACKEND)
        if r.width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, r.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, r.height)
            got_wh = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
            if got_wh != (r.width, r.height):
                raise CameraError(
                    f"{r.device} refused {r.width}x{r.height} (it gives {got_wh[0]}x{got_wh[1]}): "
                    "camera.width/height must be a size the camera offers (v4l2-ctl --list-formats-ext)",
                    backend=BACKEND,
                )
        if r.fps:
            self._set(cap, cv2.CAP_PROP_FPS, r.fps, "camera.v4l2.fps", r.fps)
        if r.exposure is not None:
            self._set(
                cap, cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_EXPOSURE_MANUAL, "camera.exposure_us (manual mode)", "manual"
            )
            self._set(cap, cv2.CAP_PROP_EXPOSURE, r.exposure, "camera.exposure_us", r.exposure * EXPOSURE_UNIT_US)
        if r.gain is not None:
            self._set(cap, cv2.CAP_PROP_GAIN, r.gain, "camera.gain", r.gain)
        # One buffer: the frame in the queue is at most one frame period old (dropped at trigger).
        self._set(cap, cv2.CAP_PROP_BUFFERSIZE, 1, "buffer size", 1)
        # Honoured where OpenCV's V4L2 backend supports it; otherwise its own select() timeout applies.
        cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, self.settings.grab_timeout_s * 1000)

    def _set(self, cap: cv2.VideoCapture, prop: int, value: float, key: str, shown: object) -> None:
        if not cap.set(prop, value):
            raise CameraError(f"{self.request.device} refused {key} = {shown}", backend=BACKEND)

    def _trigger(self) -> float:
        t = time.monotonic()
        with self._pending_lock:
            self._pending.append(t)
        return t

    def _grab(self, timeout_s: float) -> Frame:
        with self._io:
            cap = self._cap
            if cap is None:
                raise CameraDisconnectedError("camera is not connected", backend=BACKEND)
            with self._pending_lock:
                since = self._pending.pop(0) if self._pending else None
            if since is not None:
                cap.grab()  # the queued frame was exposed before the trigger
            ok, image = cap.read()
            done = time.monotonic()
            if not ok or image is None:
                gone = not os.path.exists(self.request.device)
                why = "device node vanished (unplugged)" if gone else "read failed"
                raise CameraDisconnectedError(f"{self.request.device}: {why}", backend=BACKEND)
            # The driver stamps buffers with CLOCK_MONOTONIC (ms): the same clock as Frame.host_time.
            stamp = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            host = stamp if 0 < done - stamp < 5.0 else done
            self._frame_id += 1
            return Frame(
                image=np.ascontiguousarray(image), host_time=host, frame_id=self._frame_id, camera_time=stamp or None
            )

    def _shutdown(self) -> None:
        with self._io:
            cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()
