"""Cameras: triggered grabs returning timestamped frames."""

from drivers.camera.base import Camera, Frame, open_camera, registry

__all__ = ["Camera", "Frame", "open_camera", "registry"]
