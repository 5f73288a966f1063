"""The V4L2 backend without a camera: this machine (and CI's) has no /dev/video* and no v4l2loopback
module, so what is tested is what needs no device: the clear errors for a missing or unusable device
path, and the validation and conversion of the settings. Streaming from a real UVC camera is not
tested here (checked by hand on a sorter: `gangue camera grab` with camera.backend: v4l2).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from appliance.base.errors import CameraError, CameraNotFoundError, ConfigError
from appliance.config import config_from_dict
from drivers.camera import registry
from drivers.camera.settings import CameraSettings, V4l2CameraSettings
from drivers.camera.v4l2 import fourcc_text, list_devices, request_from_settings

MINIMAL = {"spool": {"directory": "/srv/spool"}, "calibration": {"file": "/srv/cal.yaml"}}


def v4l2(device: str, **over: Any) -> CameraSettings:
    fourcc = over.pop("fourcc", "MJPG")
    return CameraSettings(backend="v4l2", v4l2=V4l2CameraSettings(device=device, fourcc=fourcc), **over)


def test_missing_device_path_is_not_found_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "video9"
    cam = registry.load("v4l2")(v4l2(str(path)))
    with pytest.raises(CameraNotFoundError) as err:
        cam.open()
    assert str(path) in str(err.value)
    assert "camera.v4l2.device" in str(err.value)
    assert err.value.backend == "v4l2"


@pytest.mark.parametrize("kind", ["regular file", "/dev/null"])
def test_a_path_that_is_no_capture_device_is_refused(tmp_path: Path, kind: str) -> None:
    path = tmp_path / "not-a-camera" if kind == "regular file" else Path("/dev/null")
    if kind == "regular file":
        path.write_bytes(b"\0" * 16)
    cam = registry.load("v4l2")(v4l2(str(path)))
    with pytest.raises(CameraError, match="cannot open") as err:
        cam.open()
    assert not isinstance(err.value, CameraNotFoundError)  # it exists: a different fix
    assert str(path) in str(err.value)


@pytest.mark.parametrize(
    ("over", "key"),
    [
        ({"trigger": "hardware"}, "camera.trigger"),
        ({"pixel_format": "Mono8"}, "camera.v4l2.fourcc"),
        ({"width": 640, "height": 480, "offset_x": 8}, "camera.offset_x"),
        ({"fourcc": "MJPEG"}, "camera.v4l2.fourcc"),
    ],
)
def test_settings_v4l2_cannot_honour_are_refused_before_opening(over: dict[str, Any], key: str) -> None:
    with pytest.raises(CameraError) as err:
        registry.load("v4l2")(v4l2("/dev/video0", **over))
    assert key in str(err.value)


def test_request_converts_exposure_to_driver_units() -> None:
    r = request_from_settings(v4l2("/dev/video0", exposure_us=2000.0, gain=12.0, width=1280, height=720))
    assert r.exposure == 20  # V4L2_CID_EXPOSURE_ABSOLUTE counts 100 us
    assert r.gain == 12.0
    assert (r.width, r.height, r.fourcc) == (1280, 720, "MJPG")
    assert request_from_settings(v4l2("/dev/video0", exposure_us=30.0)).exposure == 1  # never 0 (= auto)
    assert request_from_settings(v4l2("/dev/video0")).exposure is None  # leave the camera's exposure


def test_fourcc_round_trip() -> None:
    import cv2

    assert fourcc_text(cv2.VideoWriter.fourcc(*"YUYV")) == "YUYV"


def test_v4l2_keys_load_from_yaml() -> None:
    cfg = config_from_dict(
        {
            **MINIMAL,
            "camera": {
                "backend": "v4l2",
                "width": 640,
                "height": 480,
                "v4l2": {"device": "/dev/v4l/by-id/x", "fourcc": "YUYV", "fps": 30},
            },
        },
        file="t.yaml",
    )
    assert cfg.camera.v4l2 == V4l2CameraSettings(device="/dev/v4l/by-id/x", fourcc="YUYV", fps=30.0)


@pytest.mark.parametrize(
    ("camera", "key"),
    [
        ({"width": 640}, "camera.width"),
        ({"offset_x": 4}, "camera.offset_x"),
        ({"reconnect_delay_s": 2.0, "reconnect_delay_max_s": 1.0}, "camera.reconnect_delay_max_s"),
        ({"trigger": "line"}, "camera.trigger"),
        ({"exposure_us": 0}, "camera.exposure_us"),
    ],
)
def test_camera_settings_cross_checks(camera: dict[str, Any], key: str) -> None:
    with pytest.raises(ConfigError) as err:
        config_from_dict({**MINIMAL, "camera": camera}, file="t.yaml")
    assert err.value.key == key


def test_list_devices_is_a_list_here() -> None:
    assert all(d.startswith("/dev/") for d in list_devices())
