"""``gangue camera list`` and ``gangue camera grab``: commissioning a sorting camera."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

import cv2

from appliance.base.errors import CameraError, ConfigError
from appliance.base.settings import build
from appliance.cli.exits import EXIT_OK
from drivers.camera.base import registry
from drivers.camera.settings import CameraSettings, check_camera_settings


def load_camera_settings(path: Path) -> CameraSettings:
    """The ``camera`` section of an appliance configuration (or of a file holding only that section).

    Only the camera is checked: commissioning comes before the spool and the calibration exist.
    """
    from appliance.config import read_config_file

    data = read_config_file(path)
    if not isinstance(data, dict) or "camera" not in data:
        raise ConfigError(str(path), "camera", "no camera section")
    settings = build(CameraSettings, data["camera"], file=str(path), key="camera", base_dir=path.parent)
    check_camera_settings(settings, str(path))
    return settings


def camera_inventory() -> dict[str, Any]:
    """Every camera this machine can see, per backend; a backend that cannot load says why."""
    out: dict[str, Any] = {"backends": registry.names()}
    try:
        from drivers.camera import aravis
    except ImportError as exc:
        out["aravis"] = {"available": False, "reason": str(exc)}
    else:
        out["aravis"] = {"available": True, "devices": [vars(d) for d in aravis.list_devices()]}
    from drivers.camera import v4l2

    out["v4l2"] = {"available": True, "devices": v4l2.list_devices()}
    return out


def cmd_camera_list(args: argparse.Namespace) -> int:
    inv = camera_inventory()
    if args.json:
        print(json.dumps(inv))
        return EXIT_OK
    ara = inv["aravis"]
    if not ara["available"]:
        print(f"aravis: unavailable: {ara['reason']}")
    elif not ara["devices"]:
        print("aravis: no GenICam camera found")
    for d in ara.get("devices", []):
        what = f"{d['vendor']} {d['model']}, serial {d['serial']}, {d['protocol']} {d['address']}"
        print(f"aravis: {d['device_id']}  ({what})")
    if not inv["v4l2"]["devices"]:
        print("v4l2: no /dev/video* device")
    for dev in inv["v4l2"]["devices"]:
        print(f"v4l2: {dev}")
    return EXIT_OK


def cmd_camera_grab(args: argparse.Namespace) -> int:
    settings = load_camera_settings(args.config)
    if args.backend:
        settings = dataclasses.replace(settings, backend=args.backend)
    camera = registry.load(settings.backend)(settings)
    camera.open()
    try:
        trigger_time = camera.trigger()
        frame = camera.grab(args.timeout)
    finally:
        camera.shutdown()
    out: Path = args.out
    if not cv2.imwrite(str(out), frame.image):
        raise CameraError(f"cannot write {out}", backend=settings.backend)
    h, w = frame.image.shape[:2]
    summary: dict[str, Any] = {
        "out": str(out),
        "backend": settings.backend,
        "width": w,
        "height": h,
        "channels": 1 if frame.image.ndim == 2 else frame.image.shape[2],
        "frame_id": frame.frame_id,
        "trigger_to_host_time_ms": round((frame.host_time - trigger_time) * 1e3, 3),
        "camera_time": frame.camera_time,
    }
    applied = getattr(camera, "applied", None)
    if applied:
        summary["applied"] = applied
    print(json.dumps(summary))
    return EXIT_OK


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    cam = subparsers.add_parser("camera", help="commission the sorting camera: list cameras, grab one frame")
    cam_sub = cam.add_subparsers(dest="camera_command", required=True)
    ls = cam_sub.add_parser("list", help="list GenICam (Aravis) and V4L2 cameras this machine can see")
    ls.add_argument("--json", action="store_true", help="one JSON object instead of lines")
    ls.set_defaults(func=cmd_camera_list)
    grab = cam_sub.add_parser(
        "grab", help="open the camera of a configuration, trigger once, write the frame (PNG) and print a summary"
    )
    grab.add_argument("--config", required=True, type=Path, help="appliance YAML (its camera section is used)")
    grab.add_argument("--out", required=True, type=Path, help="image file to write (PNG)")
    grab.add_argument("--timeout", type=float, default=None, help="grab timeout in s (default camera.grab_timeout_s)")
    grab.add_argument("--backend", default="", help="override camera.backend")
    grab.set_defaults(func=cmd_camera_grab)
