"""The simulated upstream recognition system: photographs each target at the recognition line and
drops ``<id>.png`` then ``<id>.json`` into the appliance's spool, each written atomically.

The recognition camera's own process (``simulator/camera_hardware.py``) takes the photographs and writes
the files, as a real recognition system does on its own computer: this thread only watches the belt and,
once a target is ``PLAN_AHEAD_MM`` before the line, sends its plan (the rock, its pose and its neighbours'
at the instant it reaches the line, all fixed to the belt there). The process renders it then and writes it
when the belt has carried the rock onto the line, with the encoder count of that instant, so the files
come on time however busy the appliance's process (where this thread runs) is."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from simulator import sim_cpu
from simulator.camera_hardware import RECOGNITION_MM_PER_PX, RECOGNITION_SIZE, CameraHardware, write_atomic
from simulator.world import SimRock, SimWorld

__all__ = ["RECOGNITION_MM_PER_PX", "RECOGNITION_SIZE", "SimRecognitionSystem", "write_atomic"]

# Plans go this far ahead of the line: time to render (tens of ms) even on a 5 m/s belt, and the rows within a
# neighbour's reach upstream are on the belt by then.
PLAN_AHEAD_MM = 600.0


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
        self._recognised: list[str] = []  # target ids written into the spool, in order
        self._first_at: float | None = None
        self._queue_lock = threading.Lock()
        self._seed = seed + 7  # the camera process's random draws for this system's photographs
        self._session: int | None = None
        self.position_noise_mm = position_noise_mm
        self.endless = endless  # keep waiting for targets added later (soak) instead of ending
        self._stopped = False
        self._stop = threading.Event()
        self._thread = sim_cpu.thread(self._run, "sim-recognition")

    def start(self) -> None:
        self._session = self.hardware.open_session(self._seed)
        belt = self.world.belt
        self.hardware.start_recognition(
            self._session,
            self.spool_dir,
            belt.profile,
            belt.t0,
            self.world.recognition_offset_mm,
            self.position_noise_mm,
        )
        self._thread.start()

    def stop(self) -> None:
        """Plan no more; the photographs planned and not yet written are dropped. Safe to call twice."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        if self._session is not None and not self._stopped:
            self._stopped = True
            self._take(final=True)

    @property
    def recognised(self) -> list[str]:
        """The target ids written into the spool so far, in order."""
        if not self._stopped:
            self._take()
        return list(self._recognised)

    @property
    def first_at(self) -> float | None:
        """Host time of the first photograph written (None before it)."""
        if self._first_at is None and not self._stopped:
            self._take()
        return self._first_at

    @property
    def done(self) -> bool:
        return not self.queue

    def add(self, targets: list[SimRock]) -> None:
        """More targets (upstream of those queued), for an endless belt: the thread keeps running."""
        with self._queue_lock:
            self.queue.extend(sorted(targets, key=lambda r: -r.pre.x_mm))

    def _take(self, final: bool = False) -> None:
        if self._session is None:
            return
        for target_id, at in self.hardware.taken(self._session, final):
            if self._first_at is None:
                self._first_at = at
            self._recognised.append(target_id)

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
            travel = self.world.belt.position_mm(time.monotonic())
            if nxt.pre.x_mm + travel >= line - PLAN_AHEAD_MM:
                with self._queue_lock:
                    self.queue.pop(0)
                self._plan(nxt, line - nxt.pre.x_mm)
            else:
                self._stop.wait(0.002)

    def _plan(self, rock: SimRock, travel: float) -> None:
        """Photograph ``rock`` when the belt has travelled ``travel`` (it lies on the recognition line then)."""
        assert rock.target_id is not None and self._session is not None
        pose = self.world.world_pose(rock, travel)
        neighbours = [
            (self.world.recipe(r), (p.x_mm, p.y_mm, p.theta_deg)) for r, p in self.world.neighbours(rock, travel)
        ]
        target = (self.world.recipe(rock.rock), (pose.x_mm, pose.y_mm, pose.theta_deg))
        self.hardware.plan(self._session, rock.target_id, target, neighbours, travel)
