"""GenICam cameras (GigE Vision, USB3 Vision) through Aravis 0.8, via PyGObject.

Needs Debian's ``gir1.2-aravis-0.8`` and PyGObject (``pip install "pygobject<3.51"``: later releases
need girepository-2.0, which Debian 12 lacks). Without them this module raises ImportError, which
the camera registry turns into ``BackendUnavailableError``; nothing else imports it.

Aravis objects are not thread-safe: every Aravis call in this module holds ``self._arv``.
Tested against Debian's GigE Vision simulator ``arv-fake-gv-camera-0.8`` (tests/test_camera_aravis.py).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from appliance.base.errors import CameraDisconnectedError, CameraError, CameraNotFoundError, CameraTimeoutError
from drivers.camera.base import Camera, Frame
from drivers.camera.settings import CameraSettings

try:
    import gi
except ImportError as exc:
    raise ImportError(
        f"PyGObject is missing ({exc}): pip install 'pygobject<3.51' (builds against libgirepository1.0-dev, "
        "libcairo2-dev, pkg-config)"
    ) from exc
try:
    gi.require_version("Aravis", "0.8")
    from gi.repository import Aravis, GLib
except (ValueError, ImportError) as exc:
    raise ImportError(f"the Aravis 0.8 GObject typelib is missing ({exc}): apt-get install gir1.2-aravis-0.8") from exc

BACKEND = "aravis"

# Aravis device errors that mean "the camera does not answer any more" (cable, power, restart),
# as opposed to a refused feature or value, which reconnecting would not fix.
_GONE = {
    int(Aravis.DeviceError.NOT_CONNECTED),
    int(Aravis.DeviceError.TIMEOUT),
    int(Aravis.DeviceError.TRANSFER_ERROR),
    int(Aravis.DeviceError.PROTOCOL_ERROR),
}

# The 8-bit GenICam pixel formats the locator can take, as OpenCV conversions to BGR
# (None: already BGR). OpenCV's BayerRGGB-style names follow the sensor order, like GenICam's.
_TO_BGR: dict[int, int | None] = {
    int(Aravis.PIXEL_FORMAT_MONO_8): cv2.COLOR_GRAY2BGR,
    int(Aravis.PIXEL_FORMAT_RGB_8_PACKED): cv2.COLOR_RGB2BGR,
    int(Aravis.PIXEL_FORMAT_BGR_8_PACKED): None,
    int(Aravis.PIXEL_FORMAT_BAYER_RG_8): cv2.COLOR_BayerRGGB2BGR,
    int(Aravis.PIXEL_FORMAT_BAYER_GR_8): cv2.COLOR_BayerGRBG2BGR,
    int(Aravis.PIXEL_FORMAT_BAYER_GB_8): cv2.COLOR_BayerGBRG2BGR,
    int(Aravis.PIXEL_FORMAT_BAYER_BG_8): cv2.COLOR_BayerBGGR2BGR,
}
_CHANNELS = {int(Aravis.PIXEL_FORMAT_RGB_8_PACKED): 3, int(Aravis.PIXEL_FORMAT_BGR_8_PACKED): 3}
SUPPORTED_PIXEL_FORMATS = ("Mono8", "RGB8", "BGR8", "BayerRG8", "BayerGR8", "BayerGB8", "BayerBG8")

# Longest single wait in timeout_pop_buffer: a closed stream is noticed within this.
_POP_SLICE_S = 0.05

# One process-wide lock for Aravis's global device list (discovery), separate from each camera's.
_DISCOVERY = threading.Lock()


@dataclass(frozen=True)
class DeviceInfo:
    """One camera found by discovery; ``device_id`` is what ``camera.aravis.device`` accepts."""

    device_id: str
    vendor: str
    model: str
    serial: str
    protocol: str
    address: str
    physical_id: str  # GigE Vision: the MAC address


def list_devices() -> list[DeviceInfo]:
    """Discover GenICam cameras on every interface (GigE Vision broadcast takes about a second)."""
    with _DISCOVERY:
        Aravis.update_device_list()
        return [
            DeviceInfo(
                device_id=Aravis.get_device_id(i) or "",
                vendor=Aravis.get_device_vendor(i) or "",
                model=Aravis.get_device_model(i) or "",
                serial=Aravis.get_device_serial_nbr(i) or "",
                protocol=Aravis.get_device_protocol(i) or "",
                address=Aravis.get_device_address(i) or "",
                physical_id=Aravis.get_device_physical_id(i) or "",
            )
            for i in range(Aravis.get_n_devices())
        ]


def resolve_device(wanted: str) -> str:
    """What to hand ``Aravis.Camera.new`` for ``camera.aravis.device``.

    GigE Vision cameras are opened by IP address: Aravis then picks the host interface by routing.
    Opened by discovery id, a camera that answered the broadcast on several interfaces (the
    simulator on 127.0.0.1 does) may be bound to one its stream cannot reach, and never delivers.
    """
    if _is_ipv4(wanted):
        return wanted
    devices = list_devices()
    if wanted:
        mac = wanted.lower()
        matches = [d for d in devices if wanted in (d.device_id, d.serial, d.address) or mac == d.physical_id.lower()]
    else:
        matches = devices
    if not matches:
        seen = ", ".join(d.device_id for d in devices) or "none"
        where = f"{wanted!r}" if wanted else "on any interface"
        raise CameraNotFoundError(
            f"no GenICam camera {where} (camera.aravis.device); cameras found: {seen}", backend=BACKEND
        )
    d = matches[0]
    return d.address if d.protocol == "GigEVision" and d.address else d.device_id


def _is_ipv4(text: str) -> bool:
    parts = text.split(".")
    return len(parts) == 4 and all(p.isdigit() and int(p) < 256 for p in parts)


def _is_gone(exc: Any) -> bool:
    return bool(exc.domain == "arv-device-error-quark" and exc.code in _GONE)


class AravisCamera(Camera):
    """A GenICam camera: software trigger at the encoder tick, or a hardware trigger line.

    ``Frame.host_time``: software trigger: the host monotonic time at which the trigger command was
    sent (middle of its round trip), i.e. the exposure start to within the command latency;
    hardware trigger: the frame's arrival on the host (later than the exposure by the transfer).
    ``Frame.camera_time``: the camera's own timestamp in seconds (its clock, not the host's).
    """

    backend_name = BACKEND

    def __init__(self, settings: CameraSettings) -> None:
        super().__init__(settings)
        self._arv = threading.RLock()
        self._cam: Any = None
        self._stream: Any = None
        self._format = 0
        # Set by Aravis's heartbeat thread when the camera stopped answering: an Event is safe there.
        self._control_lost = threading.Event()
        self._pending: deque[float] = deque()  # host times of software triggers awaiting their frame
        self._frame_id = 0
        self._reaper: threading.Thread | None = None
        self.device_id = ""
        self.applied: dict[str, Any] = {}  # what the camera reports after configuration

    # -- open / configure ---------------------------------------------------------------------
    # Every error leaving this class is detached (no traceback, no chained exception): the frames
    # of a traceback hold the Aravis camera, and whoever dropped the last one would wait out the
    # seconds of GVCP timeouts its finalizer spends on a camera that does not answer.
    def _open(self) -> None:
        failure: CameraError | None = None
        try:
            self._open_locked()
        except CameraError as exc:
            failure = _detached(exc)
        if failure is not None:
            raise failure

    def _open_locked(self) -> None:
        with self._arv:
            if self._reaper is not None and self._reaper.is_alive():
                raise CameraDisconnectedError("the lost camera is still being released", backend=BACKEND)
            self._control_lost.clear()
            self._pending.clear()
            wanted = self.settings.aravis.device
            target = resolve_device(wanted)
            try:
                with _DISCOVERY:
                    self._cam = Aravis.Camera.new(target)
            except GLib.Error as exc:
                shown = f"{wanted!r} at {target}" if wanted != target else f"{wanted!r}"
                raise CameraNotFoundError(
                    f"no GenICam camera {shown} (camera.aravis.device): {exc.message}", backend=BACKEND
                ) from None
            failure: CameraError | None = None
            try:
                self.device_id = self._cam.get_device_id() or wanted
                self._configure(self._cam)
                self._start(self._cam)
            except GLib.Error as exc:
                failure = self._error("configuring the camera", exc)
            except CameraError as exc:
                failure = _detached(exc)
            if failure is not None:
                # Outside the handlers: their tracebacks (holding the camera) are gone by now. A
                # camera that answers (it refused a setting) is released at once, before the caller
                # can open it again; one that does not goes to the release thread.
                if isinstance(failure, CameraDisconnectedError):
                    self._abandon()
                else:
                    self._forget()
                raise failure

    def _configure(self, cam: Any) -> None:
        s = self.settings
        device = cam.get_device()
        if cam.is_gv_device() and not device.is_controller():
            # GigE Vision grants control to one application; the others' writes go unanswered, which
            # would otherwise read as a camera that is not there.
            raise CameraError(
                f"camera {self.device_id} is controlled by another application (a second gangue, arv-viewer): "
                "close it and retry",
                backend=BACKEND,
            )
        if s.pixel_format:
            if s.pixel_format not in SUPPORTED_PIXEL_FORMATS:  # refused before the camera is touched
                raise CameraError(
                    f"camera.pixel_format: {s.pixel_format} is not supported; use one of "
                    f"{', '.join(SUPPORTED_PIXEL_FORMATS)}",
                    backend=BACKEND,
                )
            offered = list(cam.dup_available_pixel_formats_as_strings() or [])
            if s.pixel_format not in offered:
                raise CameraError(
                    f"camera.pixel_format: the camera offers {', '.join(offered)}, not {s.pixel_format!r}",
                    backend=BACKEND,
                )
            cam.set_pixel_format_from_string(s.pixel_format)
        self._format = int(cam.get_pixel_format())
        if self._format not in _TO_BGR:
            raise CameraError(
                f"camera.pixel_format: {cam.get_pixel_format_as_string()} is not supported; use one of "
                f"{', '.join(SUPPORTED_PIXEL_FORMATS)}",
                backend=BACKEND,
            )
        if s.width and s.height:
            self._set_region(cam, s.offset_x, s.offset_y, s.width, s.height)
        if s.exposure_us is not None:
            if cam.is_exposure_auto_available():
                cam.set_exposure_time_auto(Aravis.Auto.OFF)
            lo, hi = cam.get_exposure_time_bounds()
            if not lo <= s.exposure_us <= hi:
                raise CameraError(
                    f"camera.exposure_us: {s.exposure_us} is outside the camera's range [{lo}, {hi}] us",
                    backend=BACKEND,
                )
            cam.set_exposure_time(s.exposure_us)
        if s.gain is not None:
            if cam.is_gain_auto_available():
                cam.set_gain_auto(Aravis.Auto.OFF)
            lo, hi = cam.get_gain_bounds()
            if not lo <= s.gain <= hi:
                raise CameraError(f"camera.gain: {s.gain} is outside the camera's range [{lo}, {hi}]", backend=BACKEND)
            cam.set_gain(s.gain)
        if s.trigger == "software":
            source = "Software"
        else:
            source = s.aravis.trigger_line
            lines = list(cam.dup_available_trigger_sources() or [])
            if source not in lines:
                raise CameraError(
                    f"camera.aravis.trigger_line: the camera's trigger sources are {', '.join(lines)}, not {source!r}",
                    backend=BACKEND,
                )
        # TriggerMode On + TriggerSource + continuous acquisition: one frame per trigger.
        cam.set_trigger(source)
        if cam.is_gv_device() and s.aravis.packet_size:
            cam.gv_set_packet_size(s.aravis.packet_size)
        x, y, w, h = cam.get_region()
        self.applied = {
            "pixel_format": cam.get_pixel_format_as_string(),
            "region": (x, y, w, h),
            "exposure_us": cam.get_exposure_time(),
            "gain": cam.get_gain(),
            "trigger_source": cam.get_trigger_source(),
        }

    def _set_region(self, cam: Any, x: int, y: int, w: int, h: int) -> None:
        sensor_w, sensor_h = cam.get_sensor_size()
        if x + w > sensor_w or y + h > sensor_h:
            raise CameraError(
                f"camera region {w}x{h}+{x}+{y} does not fit the {sensor_w}x{sensor_h} sensor", backend=BACKEND
            )
        cam.set_region(x, y, w, h)
        got = tuple(cam.get_region())
        if got != (x, y, w, h):
            # Cameras round regions to their increments; a silently different size would move every
            # pixel -> belt mm conversion, so refuse instead.
            raise CameraError(
                f"camera refused region {w}x{h}+{x}+{y} (it set {got[2]}x{got[3]}+{got[0]}+{got[1]}): "
                "use multiples of the camera's width/height increments",
                backend=BACKEND,
            )

    def _start(self, cam: Any) -> None:
        stream = cam.create_stream(None, None)
        if stream is None:
            raise CameraError("the camera gave no stream channel", backend=BACKEND)
        payload = cam.get_payload()
        for _ in range(self.settings.aravis.buffers):
            stream.push_buffer(Aravis.Buffer.new_allocate(payload))
        lost = self._control_lost
        cam.get_device().connect("control-lost", lambda *_: lost.set())
        self._stream = stream
        cam.start_acquisition()

    # -- trigger / grab -----------------------------------------------------------------------
    def _trigger(self) -> float:
        failure: CameraError | None = None
        try:
            return self._trigger_locked()
        except CameraError as exc:
            failure = _detached(exc)
        raise failure

    def _trigger_locked(self) -> float:
        with self._arv:
            self._live()
            if self.settings.trigger == "hardware":
                # The encoder fires the camera; frames that arrived before this call are older than
                # the tick the caller waits for.
                t = time.monotonic()
                self._pending.append(t)
                return t
            t0 = time.monotonic()
            try:
                self._cam.software_trigger()
            except GLib.Error as exc:
                raise self._error("software trigger", exc) from None
            t = (t0 + time.monotonic()) / 2  # the camera received the command about half-way
            self._pending.append(t)
            return t

    def _grab(self, timeout_s: float) -> Frame:
        failure: CameraError | None = None
        try:
            return self._grab_locked(timeout_s)
        except CameraError as exc:
            failure = _detached(exc)
        raise failure

    def _grab_locked(self, timeout_s: float) -> Frame:
        deadline = time.monotonic() + timeout_s
        # The wait for the frame runs outside the lock (Aravis's buffer pop/push are thread-safe), so
        # the next encoder tick's trigger from the control thread is never held up by this wait. It
        # waits in short slices and checks between them that the stream it holds is still the
        # camera's: a reconnect or shutdown replaces or drops it.
        with self._arv:
            self._live()
            stream = self._stream
            since = self._pending[0] if self._pending else None
        while True:
            left = deadline - time.monotonic()
            buf = stream.timeout_pop_buffer(max(1, int(min(left, _POP_SLICE_S) * 1e6))) if left > 0 else None
            if buf is None:
                with self._arv:
                    if self._control_lost.is_set():
                        raise CameraDisconnectedError("camera stopped answering (heartbeat lost)", backend=BACKEND)
                    if self._stream is not stream:
                        raise CameraDisconnectedError("camera closed while waiting for a frame", backend=BACKEND)
                    if left > 0:
                        continue
                    if self._pending:
                        # This trigger's frame is given up: when it comes late, it arrives before the
                        # next trigger and is dropped as stale instead of being served for it.
                        self._pending.popleft()
                raise CameraTimeoutError(f"no frame within {timeout_s:.3f} s", backend=BACKEND)
            try:
                arrived = _host_time(buf.get_system_timestamp())
                if since is not None and arrived < since:
                    continue  # stale: exposed before the trigger this grab serves
                status = buf.get_status()
                if status != Aravis.BufferStatus.SUCCESS:
                    with self._arv:
                        if self._pending:
                            self._pending.popleft()
                    raise CameraError(f"incomplete frame ({status.value_nick})", backend=BACKEND)
                image = self._to_bgr(buf)
                camera_ns = buf.get_timestamp()
            finally:
                stream.push_buffer(buf)  # the image was copied out
            with self._arv:
                trigger_time = self._pending.popleft() if self._pending else None
                self._frame_id += 1
                frame_id = self._frame_id
            host = trigger_time if self.settings.trigger == "software" and trigger_time is not None else arrived
            return Frame(
                image=image,
                host_time=host,
                frame_id=frame_id,
                camera_time=camera_ns / 1e9 if camera_ns else None,
            )

    def _to_bgr(self, buf: Any) -> np.ndarray:
        w, h = buf.get_image_width(), buf.get_image_height()
        fmt = int(buf.get_image_pixel_format())
        if fmt not in _TO_BGR:
            raise CameraError(f"frame in unsupported pixel format 0x{fmt:08x}", backend=BACKEND)
        channels = _CHANNELS.get(fmt, 1)
        data = np.frombuffer(buf.get_image_data(), dtype=np.uint8)
        row = w * channels + buf.get_image_padding()[0]
        if data.size < row * h:
            raise CameraError(f"frame holds {data.size} bytes, {w}x{h} needs {row * h}", backend=BACKEND)
        img = data[: row * h].reshape(h, row)[:, : w * channels].reshape(h, w, channels)
        code = _TO_BGR[fmt]
        return img.copy() if code is None else cv2.cvtColor(img if channels == 3 else img[:, :, 0], code)

    # -- close --------------------------------------------------------------------------------
    def _shutdown(self) -> None:
        failure: CameraError | None = None
        with self._arv:
            if self._cam is None:
                return
            if self._control_lost.is_set():
                failure = CameraDisconnectedError("camera stopped answering (heartbeat lost)", backend=BACKEND)
            else:
                try:
                    self._cam.stop_acquisition()
                except GLib.Error as exc:
                    failure = self._error("stopping acquisition", exc)
            if failure is None:
                self._forget()
                return
        self._abandon()
        if not isinstance(failure, CameraDisconnectedError):
            raise failure  # a camera that is gone is no error at shutdown

    def _abandon(self) -> None:
        # The camera is gone. Its finalizers would tell it to stop streaming and release control,
        # waiting out GVCP timeouts (about 7 s here): a thread of its own takes the last references,
        # so the caller fails fast. No other thread touches these objects any more, and a reconnect
        # waits for the release (the old device would otherwise talk to the restarted camera).
        with self._arv:
            doomed = [self._stream, self._cam]
            self._stream = None
            self._cam = None
            self._pending.clear()
        self._reaper = threading.Thread(target=_release, args=(doomed,), name="gangue-aravis-release", daemon=True)
        del doomed
        self._reaper.start()

    def _forget(self) -> None:
        # The camera answers: its finalizers (stop streaming, release control) take milliseconds.
        with self._arv:
            self._stream = None
            self._cam = None
            self._pending.clear()

    def wait_released(self, timeout_s: float) -> bool:
        """Wait for a lost camera's handles to be released (tests, orderly exit); True when done."""
        reaper = self._reaper
        if reaper is not None:
            reaper.join(timeout_s)
            return not reaper.is_alive()
        return True

    def _live(self) -> Any:
        if self._cam is None or self._stream is None:
            raise CameraDisconnectedError("camera is not connected", backend=BACKEND)
        if self._control_lost.is_set():
            raise CameraDisconnectedError("camera stopped answering (heartbeat lost)", backend=BACKEND)
        return self._cam

    def _error(self, what: str, exc: Any) -> CameraError:
        if _is_gone(exc):
            return CameraDisconnectedError(f"{what}: camera does not answer: {exc.message}", backend=BACKEND)
        return CameraError(f"{what}: {exc.message}", backend=BACKEND)


def _release(doomed: list[Any]) -> None:
    doomed.clear()  # the last references: the finalizers run here, on this thread


def _detached(exc: CameraError) -> CameraError:
    exc.__traceback__ = None
    exc.__context__ = None
    exc.__cause__ = None
    return exc


def _host_time(system_ns: int) -> float:
    """Aravis stamps arrivals with the host's wall clock: convert to the monotonic clock of Frame."""
    if not system_ns:
        return time.monotonic()
    return time.monotonic() - (time.time_ns() - system_ns) / 1e9
