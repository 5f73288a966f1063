"""The simulated sorting camera: a camera backend that renders the world at the trigger instant."""

from __future__ import annotations

import time

import numpy as np

from appliance.base.errors import CameraTimeoutError
from drivers.camera.base import Camera, Frame, SoftwareTriggers
from drivers.camera.settings import CameraSettings
from simulator.scene import CameraModel, Lighting, SceneRenderer
from simulator.world import SimWorld


class SimCamera(Camera):
    """Renders the sorting view of ``world`` as it was at the moment of the trigger.

    Lighting differs from the recognition camera's and varies a little frame to frame.
    """

    backend_name = "sim"

    def __init__(
        self,
        settings: CameraSettings,
        world: SimWorld,
        model: CameraModel,
        renderer: SceneRenderer,
        seed: int = 0,
        exposure_s: float = 0.0005,
    ) -> None:
        super().__init__(settings)
        self.world = world
        self.model = model
        self.renderer = renderer
        self.exposure_s = exposure_s
        self._rng = np.random.default_rng(seed)
        self._base_lighting = Lighting(gain=0.85, gamma=1.15, gradient=0.25, gradient_angle_deg=30.0, noise_sigma=3.0)
        self._triggers = SoftwareTriggers(self.backend_name)
        self._frame_id = 0
        self._drop_until = 0.0
        self.dropped_frames = 0

    def drop_frames(self, duration_s: float) -> None:
        """Fault (``gangue demo --faults camera-drop``): for ``duration_s`` every triggered frame is lost
        (the grab times out after a short wait), as with a loose cable or a saturated GigE link."""
        self._drop_until = time.monotonic() + duration_s

    def _open(self) -> None:
        pass

    def _trigger(self) -> float:
        return self._triggers.fire()

    def _grab(self, timeout_s: float) -> Frame:
        t_trigger = self._triggers.take(timeout_s)
        if time.monotonic() < self._drop_until:
            self.dropped_frames += 1
            time.sleep(min(timeout_s, 0.02))
            raise CameraTimeoutError("simulated frame drop: no frame after the trigger", backend=self.backend_name)
        t_exp = t_trigger + self.exposure_s / 2  # mid-exposure is the instant the image shows
        travel = self.world.belt.position_mm(t_exp)
        rocks = self.world.visible(self.model, travel)
        jitter = self._rng.normal(size=2)
        light = Lighting(
            gain=self._base_lighting.gain * (1 + 0.05 * float(jitter[0])),
            gamma=self._base_lighting.gamma,
            gradient=self._base_lighting.gradient,
            gradient_angle_deg=self._base_lighting.gradient_angle_deg + 10 * float(jitter[1]),
            noise_sigma=self._base_lighting.noise_sigma,
        )
        image = self.renderer.render(self.model, rocks, travel, light, self._rng)
        self._frame_id += 1
        return Frame(image=image, host_time=t_exp, frame_id=self._frame_id, camera_time=t_exp - self.world.belt.t0)
