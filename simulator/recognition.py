"""The simulated upstream recognition system: photographs each target at the recognition line and
drops ``<id>.png`` then ``<id>.json`` into the appliance's spool, each written atomically.

The photograph is taken by the recognition camera's own process (``simulator/camera_hardware.py``):
this thread only watches the belt, sends the instant's state and writes the files."""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

from simulator import sim_cpu
from simulator.camera_hardware import RECOGNITION_MM_PER_PX, RECOGNITION_SIZE, CameraHardware
from simulator.world import SimRock, SimWorld

__all__ = ["RECOGNITION_MM_PER_PX", "RECOGNITION_SIZE", "SimRecognitionSystem", "write_atomic"]


def write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


class SimRecognitionSystem:
    def __init__(
        self,
        world: SimWorld,
        hardware: CameraHardware,
        spool_dir: Path,
        targets: list[SimRock],
        seed: int = 0,
        position_noise_mm: float = 3.0,
        endless: bool = False,
    ) -> None:
        self.world = world
        self.hardware = hardware
        self.spool_dir = spool_dir
        self.queue = sorted(targets, key=lambda r: -r.pre.x_mm)  # most downstream first
        self.recognised: list[str] = []  # target ids written into the spool, in order
        self.first_at: float | None = None  # host time of the first recognition
        self._queue_lock = threading.Lock()
        self._seed = seed + 7  # the camera process's random draws for this system's photographs
        self._session: int | None = None
        self.position_noise_mm = position_noise_mm
        self.endless = endless  # keep waiting for targets added later (soak) instead of ending
        self.dropped: list[str] = []
        self._stop = threading.Event()
        self._thread = sim_cpu.thread(self._run, "sim-recognition")

    def start(self) -> None:
        self._session = self.hardware.open_session(self._seed)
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

    def _recognise(self, rock: SimRock, t: float) -> None:
        assert rock.target_id is not None and self._session is not None
        belt = self.world.belt
        count = belt.encoder_count(t)
        travel = belt.position_mm(t)
        pose = self.world.world_pose(rock, travel)
        neighbours = [
            (self.world.recipe(r), (p.x_mm, p.y_mm, p.theta_deg)) for r, p in self.world.neighbours(rock, travel)
        ]
        target = (self.world.recipe(rock.rock), (pose.x_mm, pose.y_mm, pose.theta_deg))
        offset = self.world.recognition_offset_mm
        png, fields = self.hardware.shot(self._session, target, neighbours, travel, offset, self.position_noise_mm)
        # Recognition frame: its origin is `offset` mm upstream of the sorting frame's.
        doc = {"id": rock.target_id, "class": "gangue", "encoder_count": int(count), **fields}
        write_atomic(self.spool_dir / f"{rock.target_id}.png", png)
        write_atomic(self.spool_dir / f"{rock.target_id}.json", json.dumps(doc).encode())
