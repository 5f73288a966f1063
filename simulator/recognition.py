"""The simulated upstream recognition system: photographs each target at the recognition line and
drops ``<id>.png`` then ``<id>.json`` into the appliance's spool, each written atomically."""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from calibration.belt_geometry import rect_pose
from simulator.scene import CameraModel, Lighting, Pose2D, SceneRenderer, recognition_view
from simulator.world import SimRock, SimWorld

RECOGNITION_SIZE = (455, 360)
RECOGNITION_MM_PER_PX = 0.8


def write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


class SimRecognitionSystem:
    def __init__(
        self,
        world: SimWorld,
        renderer: SceneRenderer,
        spool_dir: Path,
        targets: list[SimRock],
        seed: int = 0,
        position_noise_mm: float = 3.0,
        endless: bool = False,
    ) -> None:
        self.world = world
        self.renderer = renderer
        self.spool_dir = spool_dir
        self.queue = sorted(targets, key=lambda r: -r.pre.x_mm)  # most downstream first
        self.recognised: list[str] = []  # target ids written into the spool, in order
        self.first_at: float | None = None  # host time of the first recognition
        self._queue_lock = threading.Lock()
        self.rng = np.random.default_rng(seed + 7)
        self.position_noise_mm = position_noise_mm
        self.endless = endless  # keep waiting for targets added later (soak) instead of ending
        self.dropped: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim-recognition", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)

    @property
    def done(self) -> bool:
        return not self.queue

    def add(self, targets: list[SimRock]) -> None:
        """More targets (upstream of those queued), for an endless belt: the thread keeps running."""
        with self._queue_lock:
            self.queue.extend(sorted(targets, key=lambda r: -r.pre.x_mm))

    def _run(self) -> None:
        line = -self.world.recognition_offset_mm
        while not self._stop.is_set():
            with self._queue_lock:
                nxt = self.queue[0] if self.queue else None
            if nxt is None:
                if not self.endless:
                    return
                self._stop.wait(0.005)
                continue
            t = time.monotonic()
            travel = self.world.belt.position_mm(t)
            if nxt.pre.x_mm + travel >= line:
                with self._queue_lock:
                    self.queue.pop(0)
                self._recognise(nxt, t)
                assert nxt.target_id is not None
                if not self.recognised:
                    self.first_at = t
                self.recognised.append(nxt.target_id)
            else:
                self._stop.wait(0.002)

    def _crop_camera(self, rock: SimRock, pose: Pose2D) -> CameraModel:
        """The recognition crop: not centred on the target, but always holding all of it."""
        outline = pose.transform(rock.rock.outline_mm)
        w, h = RECOGNITION_SIZE
        for scale in (20.0, 10.0, 0.0):
            jitter = self.rng.normal(scale=scale, size=2) if scale else np.zeros(2)
            cam = CameraModel.looking_down(
                RECOGNITION_SIZE, (pose.x_mm + float(jitter[0]), pose.y_mm + float(jitter[1])), RECOGNITION_MM_PER_PX
            )
            px = cam.world_to_image(outline)
            if px.min() >= 1 and px[:, 0].max() <= w - 2 and px[:, 1].max() <= h - 2:
                break
        return cam

    def _recognise(self, rock: SimRock, t: float) -> None:
        assert rock.target_id is not None
        belt = self.world.belt
        count = belt.encoder_count(t)
        travel = belt.position_mm(t)
        pose = self.world.world_pose(rock, travel)
        cam = self._crop_camera(rock, pose)
        light = Lighting.random(self.rng, strength=0.5)
        image, polygon = recognition_view(
            self.renderer, cam, rock.rock, pose, self.world.neighbours(rock, travel), travel, light, self.rng
        )
        outline_world = pose.transform(rock.rock.outline_mm)
        rect = rect_pose(outline_world)
        noise = self.rng.normal(scale=self.position_noise_mm, size=2)
        offset = self.world.recognition_offset_mm
        doc = {
            "id": rock.target_id,
            "class": "gangue",
            "encoder_count": int(count),
            # Recognition frame: its origin is `offset` mm upstream of the sorting frame's.
            "belt_position_mm": {"x": rect.x_mm + offset + float(noise[0]), "y": rect.y_mm + float(noise[1])},
            "size_mm": [round(rect.length_mm, 1), round(rect.width_mm, 1)],
            "target": {"polygon": np.round(polygon, 2).tolist()},
        }
        ok, png = cv2.imencode(".png", image)
        assert ok
        write_atomic(self.spool_dir / f"{rock.target_id}.png", png.tobytes())
        write_atomic(self.spool_dir / f"{rock.target_id}.json", json.dumps(doc).encode())
