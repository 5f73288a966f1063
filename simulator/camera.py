"""The simulated sorting camera: a camera backend whose frames show the world at the trigger instant.

The frames are rendered by the camera's own process (``simulator/camera_hardware.py``), as a real
camera's are by its electronics: this driver sends the instant's state (belt travel, the rocks in view
and their poses) and receives the image.
"""

from __future__ import annotations

import time

from appliance.base.errors import CameraTimeoutError
from drivers.camera.base import Camera, Frame, SoftwareTriggers, registry
from drivers.camera.settings import CameraSettings
from simulator.camera_hardware import CameraHardware
from simulator.world import SimWorld


class SimCamera(Camera):
    """Renders the sorting view of ``world`` as it was at the moment of the trigger.

    Lighting differs from the recognition camera's and varies a little frame to frame (the draws of
    session ``seed`` in the camera process).
    """

    backend_name = "sim"

    def __init__(
        self,
        settings: CameraSettings,
        world: SimWorld,
        hardware: CameraHardware,
        seed: int = 0,
        exposure_s: float = 0.0005,
    ) -> None:
        super().__init__(settings)
        if hardware.model is None:
            raise ValueError("SimCamera needs the sorting camera's hardware (a CameraHardware with a model)")
        self.world = world
        self.hardware = hardware
        self.model = hardware.model
        self.exposure_s = exposure_s
        self._seed = seed
        self._session: int | None = None
        self._triggers = SoftwareTriggers(self.backend_name)
        self._frame_id = 0
        self._drop_until = 0.0
        self.dropped_frames = 0

    def drop_frames(self, duration_s: float) -> None:
        """Fault (``gangue demo --faults camera-drop``): for ``duration_s`` every triggered frame is lost
        (the grab times out after a short wait), as with a loose cable or a saturated GigE link."""
        self._drop_until = time.monotonic() + duration_s

    def _open(self) -> None:
        if self._session is None:
            self._session = self.hardware.open_session(self._seed)

    def _trigger(self) -> float:
        return self._triggers.fire()

    def _grab(self, timeout_s: float) -> Frame:
        t_trigger = self._triggers.take(timeout_s)
        if time.monotonic() < self._drop_until:
            self.dropped_frames += 1
            time.sleep(min(timeout_s, 0.02))
            raise CameraTimeoutError("simulated frame drop: no frame after the trigger", backend=self.backend_name)
        assert self._session is not None, "opened before the first grab"
        t_exp = t_trigger + self.exposure_s / 2  # mid-exposure is the instant the image shows
        travel = self.world.belt.position_mm(t_exp)
        placed = [
            (self.world.recipe(rock), (pose.x_mm, pose.y_mm, pose.theta_deg))
            for rock, pose in self.world.visible(self.model, travel)
        ]
        image = self.hardware.frame(self._session, travel, placed, timeout_s)
        self._frame_id += 1
        return Frame(image=image, host_time=t_exp, frame_id=self._frame_id, camera_time=t_exp - self.world.belt.t0)


# The name a configuration gives the simulated camera (camera.backend: sim, in simulator/demo.yaml): known once
# the simulator is imported. The demo hands the service its camera, built with the simulated world.
registry.register(SimCamera.backend_name, SimCamera)
