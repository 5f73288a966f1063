"""Settings of the sorting camera, one dataclass per backend, and the checks across its keys."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from appliance.base.errors import ConfigError
from appliance.base.settings import setting

CameraTrigger = Literal["software", "hardware"]


@dataclass(frozen=True)
class FileCameraSettings:
    pattern: str = setting(
        "", doc="Folder, or glob, of image files served in sorted order by the 'files' camera (one per trigger)"
    )
    loop: bool = setting(True, doc="Start again at the first file after the last")


@dataclass(frozen=True)
class AravisCameraSettings:
    device: str = setting(
        "", doc="GenICam camera to open: Aravis device id, serial number, IP address or MAC; empty = the first found"
    )
    trigger_line: str = setting("Line0", doc="TriggerSource used when camera.trigger is hardware (the encoder input)")
    buffers: int = setting(4, doc="Stream buffers queued to the camera", min=2, max=64)
    packet_size: int = setting(
        0, doc="GigE Vision stream packet size in bytes; 0 = negotiate the largest the network carries", min=0
    )


@dataclass(frozen=True)
class V4l2CameraSettings:
    device: str = setting("/dev/video0", doc="V4L2 device path (a /dev/v4l/by-id/ path survives re-plugging)")
    fourcc: str = setting("MJPG", doc="Pixel format fourcc asked of the driver (MJPG, YUYV, ...); empty = default")
    fps: float = setting(0.0, doc="Frame rate requested from the driver; 0 = leave the driver's", min=0, max=1000)


@dataclass(frozen=True)
class CameraSettings:
    backend: str = setting(
        "files", doc="Camera backend: aravis (GenICam), v4l2 (USB/UVC), files (images from disk); sim: the demo's"
    )
    grab_timeout_s: float = setting(1.0, doc="Longest wait for a triggered frame", min=0.01, max=60)
    trigger: CameraTrigger = setting(
        "software",
        doc="software: the appliance triggers at the encoder tick; hardware: the camera's trigger line is wired "
        "to the encoder (aravis only)",
    )
    exposure_us: float | None = setting(None, doc="Exposure time in microseconds; null = leave the camera's", min=1)
    gain: float | None = setting(
        None, doc="Gain (GenICam: usually dB; V4L2: the driver's raw value); null = leave the camera's", min=0
    )
    pixel_format: str = setting("", doc="GenICam PixelFormat (Mono8, RGB8, BayerRG8, ...); empty = the camera's")
    width: int = setting(0, doc="Region of interest width in pixels; 0 = leave the camera's region", min=0)
    height: int = setting(0, doc="Region of interest height in pixels; 0 = leave the camera's region", min=0)
    offset_x: int = setting(0, doc="Region of interest left edge (needs width and height)", min=0)
    offset_y: int = setting(0, doc="Region of interest top edge (needs width and height)", min=0)
    reconnect_delay_s: float = setting(
        0.5, doc="After a lost camera, first wait before reopening it (doubles after each failure)", min=0.01
    )
    reconnect_delay_max_s: float = setting(10.0, doc="Reconnect wait cap (bounded exponential backoff)", min=0.01)
    files: FileCameraSettings = field(default_factory=FileCameraSettings)
    aravis: AravisCameraSettings = field(default_factory=AravisCameraSettings)
    v4l2: V4l2CameraSettings = field(default_factory=V4l2CameraSettings)


def camera_settings_errors(camera: CameraSettings, file: str, key: str = "camera") -> list[ConfigError]:
    """Relations between camera keys that single-key bounds cannot express, each broken one an error."""
    errors = []
    if camera.reconnect_delay_max_s < camera.reconnect_delay_s:
        errors.append(ConfigError(file, f"{key}.reconnect_delay_max_s", f"must be >= {key}.reconnect_delay_s"))
    if (camera.width == 0) != (camera.height == 0):
        errors.append(ConfigError(file, f"{key}.width", "set width and height together (both 0 = the camera's region)"))
    if camera.width == 0 and (camera.offset_x or camera.offset_y):
        errors.append(ConfigError(file, f"{key}.offset_x", "a region offset needs width and height"))
    return errors


def check_camera_settings(camera: CameraSettings, file: str, key: str = "camera") -> None:
    """``camera_settings_errors`` raised as one ConfigError (also used by `gangue camera`)."""
    errors = camera_settings_errors(camera, file, key)
    if errors:
        raise ConfigError.combine(errors)
