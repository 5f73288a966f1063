"""The simulated cameras' own hardware: a process per camera that renders its frames.

A real camera exposes, reads out and sends its image with its own electronics; the appliance's CPU only
receives it. The simulated sorting camera and the simulated recognition camera therefore render in
processes of their own (``CameraHardware``), not on the appliance's threads: the demo and the soak
then measure the appliance, not the renderer.

Each process builds the same scene assets as the simulator from the same seed (``camera_renderer(seed)``,
``RockFactory(seed)``): a rock crosses the pipe as its recipe (kind, id, size), never as pixels, and
the process rebuilds it once and keeps it. A request names the instant's state exactly (belt travel,
every visible rock's pose), so a frame shows the world at its trigger instant as an in-process render
would, pixel for pixel (``sorting_frame`` and ``recognition_shot`` are the functions both run, on
``CameraSession``s of the same seed). Random draws (lighting jitter, the offsets into the sensor noise)
come from a generator per session, kept in the process, in request order.

What a camera's electronics do for free, the processes keep cheap. The renderer is the fast one
(``SceneRenderer(fast=True)``): vectorised warps that read only the window of the belt tile in view,
8-bit blends, box-filtered shadows, on one OpenCV thread. A session draws its sensor noise once,
``NOISE_BANK_EXPOSURES`` exposures' worth, and each exposure reads it from a random offset. The
photographs are stored PNGs (``PNG_PARAMS``). No frame or photograph is cached: each shows the rocks,
their poses and the neighbours of its request.

The process is ``python -m simulator.camera_hardware FD`` on one end of a socket pair (a
``multiprocessing`` connection): a new interpreter, so nothing of the caller's threads is copied and its
main module is not imported again. Its first message is ``(seed, model)``; then, one request at a time
under a lock: ``("session", key, seed)``; ``("rocks", [recipe, ...])``, no answer; ``("frame", key, travel,
[(recipe, pose), ...])`` -> the image's bytes; ``("spool", key, directory, belt profile, t0, offset, noise)``,
no answer: the session writes its photographs into the spool itself (``_SpoolWriter``); ``("plan", key,
target id, recipe, pose, neighbours, travel)``, no answer: the photograph of that instant, rendered now and
written when the belt gets there; ``("taken", key, final)`` -> the (target id, host time) written since the
last ask; ``("cpu",)`` -> the process's CPU seconds; ``None`` ends it.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing.connection
import os
import socket
import subprocess
import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from appliance.base.errors import CameraError, CameraTimeoutError
from calibration.belt_geometry import rect_pose
from simulator.belt import BeltProfile, SimBelt
from simulator.scene import (
    BeltTexture,
    CameraModel,
    Image,
    Lighting,
    NoiseBank,
    Pose2D,
    Rock,
    RockFactory,
    SceneRenderer,
    recognition_view,
)
from simulator.world import RockRecipe

PoseTuple = tuple[float, float, float]
SORTING_LIGHT = Lighting(gain=0.85, gamma=1.15, gradient=0.25, gradient_angle_deg=30.0, noise_sigma=3.0)
RECOGNITION_SIZE = (455, 360)
RECOGNITION_MM_PER_PX = 0.8
MAX_ROCKS = 600  # rocks kept built in a camera process (the soak reuses a pool of 80; a demo of 100 has ~450)
# Stored and unfiltered (zlib level 0): a fifteenth of level 1's encoding CPU and a fifth of the appliance's
# decoding, for files of 0.5 MB (the sensor noise left level 1 little to compress); the same pixels.
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 0, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
NOISE_BANK_EXPOSURES = 4  # a camera stream's sensor noise, in exposures: every frame reads a stretch of it
READY_TIMEOUT_S = 120.0  # a cold start imports numpy and OpenCV and builds the belt texture
BACKEND = "sim"


def write_atomic(path: Path, data: bytes) -> None:
    """``data`` into ``path`` through a temporary name: a reader never sees half a file."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def camera_renderer(seed: int) -> SceneRenderer:
    """The renderer of a camera process of the demo's ``seed`` (fast warps, see ``SceneRenderer``)."""
    return SceneRenderer(BeltTexture(seed), fast=True)


class CameraSession:
    """A stream of a camera's random draws (from ``seed``) and its sensor noise, drawn once from the same
    generator: ``NOISE_BANK_EXPOSURES`` images of ``image_size``."""

    def __init__(self, seed: int, image_size: tuple[int, int]) -> None:
        self.rng = np.random.default_rng(seed)
        w, h = image_size
        self.noise = NoiseBank(self.rng, NOISE_BANK_EXPOSURES * w * h * 3)


def sorting_frame(
    renderer: SceneRenderer,
    model: CameraModel,
    rocks: Sequence[tuple[Rock, Pose2D]],
    travel_mm: float,
    session: CameraSession,
) -> Image:
    """The sorting camera's view at belt travel ``travel_mm``; its lighting varies a little frame to frame."""
    rng = session.rng
    jitter = rng.normal(size=2)
    base = SORTING_LIGHT
    light = Lighting(
        gain=base.gain * (1 + 0.05 * float(jitter[0])),
        gamma=base.gamma,
        gradient=base.gradient,
        gradient_angle_deg=base.gradient_angle_deg + 10 * float(jitter[1]),
        noise_sigma=base.noise_sigma,
    )
    return renderer.render(model, rocks, travel_mm, light, rng, noise=session.noise)


def _crop_camera(rock: Rock, pose: Pose2D, rng: np.random.Generator) -> CameraModel:
    """The recognition crop: not centred on the target, but always holding all of it."""
    outline = pose.transform(rock.outline_mm)
    w, h = RECOGNITION_SIZE
    cam = CameraModel.looking_down(RECOGNITION_SIZE, (pose.x_mm, pose.y_mm), RECOGNITION_MM_PER_PX)
    for scale in (20.0, 10.0, 0.0):
        jitter = rng.normal(scale=scale, size=2) if scale else np.zeros(2)
        cam = CameraModel.looking_down(
            RECOGNITION_SIZE, (pose.x_mm + float(jitter[0]), pose.y_mm + float(jitter[1])), RECOGNITION_MM_PER_PX
        )
        px = cam.world_to_image(outline)
        if px.min() >= 1 and px[:, 0].max() <= w - 2 and px[:, 1].max() <= h - 2:
            break
    return cam


def recognition_shot(
    renderer: SceneRenderer,
    rock: Rock,
    pose: Pose2D,
    neighbours: Sequence[tuple[Rock, Pose2D]],
    travel_mm: float,
    offset_mm: float,
    position_noise_mm: float,
    session: CameraSession,
) -> tuple[bytes, dict[str, Any]]:
    """The recognition system's photograph of a target (PNG) and what it reports about it: the belt
    position (in the recognition frame, ``offset_mm`` upstream, with its measurement noise), the size and
    the outline in the image's pixels."""
    rng = session.rng
    cam = _crop_camera(rock, pose, rng)
    light = Lighting.random(rng, strength=0.5)
    image, polygon = recognition_view(renderer, cam, rock, pose, neighbours, travel_mm, light, rng, session.noise)
    rect = rect_pose(pose.transform(rock.outline_mm))
    noise = rng.normal(scale=position_noise_mm, size=2)
    fields = {
        "belt_position_mm": {"x": rect.x_mm + offset_mm + float(noise[0]), "y": rect.y_mm + float(noise[1])},
        "size_mm": [round(rect.length_mm, 1), round(rect.width_mm, 1)],
        "target": {"polygon": np.round(polygon, 2).tolist()},
    }
    ok, png = cv2.imencode(".png", image, PNG_PARAMS)
    if not ok:
        raise RuntimeError("PNG encoding of the recognition image failed")
    return png.tobytes(), fields


@dataclass
class _SpoolWriter:
    """The recognition system's output stage, in the camera's process: each planned photograph is rendered when
    its plan arrives and written into the spool (PNG, then JSON) once the belt has carried the rock onto the
    recognition line, with the encoder count of that instant. So the files come on time however busy the
    appliance's process is, and the simulator's threads in it only send a plan per target."""

    spool: Path
    belt: SimBelt
    offset_mm: float
    noise_mm: float
    due: list[tuple[float, str, bytes, dict[str, Any]]] = field(default_factory=list)  # (travel, id, png, fields)
    written: list[tuple[str, float]] = field(default_factory=list)  # (id, host time), not yet reported

    def write_due(self) -> float:
        """Write what the belt has reached; the seconds until the next is due (at most 0.05)."""
        now = time.monotonic()
        travel = self.belt.position_mm(now)
        while self.due and self.due[0][0] <= travel:
            at, target_id, png, fields = self.due.pop(0)
            doc = {"id": target_id, "class": "gangue", "encoder_count": self.belt.count_at_travel(at), **fields}
            write_atomic(self.spool / f"{target_id}.png", png)
            write_atomic(self.spool / f"{target_id}.json", json.dumps(doc).encode())
            self.written.append((target_id, time.monotonic()))
        if not self.due:
            return 0.05
        # The belt never runs slower than half its nominal speed (the profile's fluctuation is far smaller).
        return min(0.05, max(0.0, (self.due[0][0] - travel) / (0.5 * self.belt.profile.speed_mm_s)))


class _Firmware:
    """The camera process's state: the scene assets, the rocks built so far, a generator per session."""

    def __init__(self, seed: int, model: CameraModel | None) -> None:
        self.renderer = camera_renderer(seed)
        self.factory = RockFactory(seed)
        self.model = model
        self.rocks: OrderedDict[int, Rock] = OrderedDict()
        self.sessions: dict[int, CameraSession] = {}
        self.writers: dict[int, _SpoolWriter] = {}

    def rock(self, recipe: RockRecipe) -> Rock:
        kind, rock_id, size = recipe
        rock = self.rocks.get(rock_id)
        if rock is None:
            rock = self.factory.make(kind, rock_id, size_mm=size)  # type: ignore[arg-type]
            self.rocks[rock_id] = rock
            while len(self.rocks) > MAX_ROCKS:
                self.rocks.popitem(last=False)
        else:
            self.rocks.move_to_end(rock_id)
        return rock

    def placed(self, items: Sequence[tuple[RockRecipe, PoseTuple]]) -> list[tuple[Rock, Pose2D]]:
        return [(self.rock(recipe), Pose2D(*pose)) for recipe, pose in items]

    def serve(self, conn: multiprocessing.connection.Connection) -> None:
        conn.send("ready")
        while True:
            wait: float | None = None
            for writer in self.writers.values():
                wait = min(writer.write_due(), 0.05 if wait is None else wait)
            try:
                if wait is not None and not conn.poll(wait):
                    continue
                msg = conn.recv()
            except EOFError:
                return
            if msg is None:
                return
            op = msg[0]
            if op == "session":
                size = RECOGNITION_SIZE if self.model is None else self.model.image_size
                self.sessions[msg[1]] = CameraSession(msg[2], size)
            elif op == "rocks":
                for recipe in msg[1]:
                    self.rock(recipe)
            elif op == "frame":
                _, key, travel, items = msg
                assert self.model is not None
                image = sorting_frame(self.renderer, self.model, self.placed(items), travel, self.sessions[key])
                conn.send_bytes(np.ascontiguousarray(image).reshape(-1).data)
            elif op == "spool":
                _, key, spool, profile, t0, offset, noise_mm = msg
                self.writers[key] = _SpoolWriter(Path(spool), SimBelt(profile, t0), offset, noise_mm)
            elif op == "plan":
                _, key, target_id, recipe, pose, neighbours, travel = msg
                writer = self.writers[key]
                png, fields = recognition_shot(
                    self.renderer,
                    self.rock(recipe),
                    Pose2D(*pose),
                    self.placed(neighbours),
                    travel,
                    writer.offset_mm,
                    writer.noise_mm,
                    self.sessions[key],
                )
                writer.due.append((travel, target_id, png, fields))
            elif op == "taken":
                _, key, final = msg
                writer = self.writers[key]
                if final:
                    writer.due.clear()
                conn.send(writer.written)
                writer.written = []
            elif op == "cpu":
                conn.send(time.process_time())


def main(argv: Sequence[str]) -> None:
    """The camera process: serve the connection on file descriptor ``argv[0]`` until told to stop."""
    # One OpenCV thread: the camera's cores are the appliance's, and a pool's hand-offs on a frame's many
    # small warps and blends cost more CPU than they save.
    cv2.setNumThreads(1)
    conn = multiprocessing.connection.Connection(int(argv[0]))
    seed, model = conn.recv()
    _Firmware(seed, model).serve(conn)


class CameraHardware:
    """A simulated camera's process, seen from the simulator's side of the cable.

    ``model``: the sorting camera's model (frames), or None for the recognition camera (shots).
    ``start`` returns at once; ``wait_ready`` blocks until the process serves.
    """

    def __init__(self, seed: int, model: CameraModel | None = None, name: str = "sim-camera") -> None:
        self.seed = seed
        self.model = model
        self.name = name
        self._lock = threading.Lock()
        self._sessions = 0
        self._sent: set[int] = set()  # rock ids whose recipe the process has had
        self._proc: subprocess.Popen[bytes] | None = None
        self._conn: multiprocessing.connection.Connection | None = None
        self._ready = False
        self._late: list[str] = []  # answers still to come for requests that timed out: "bytes" or "obj"

    def start(self) -> None:
        ours, theirs = socket.socketpair()
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p))
        with theirs:
            proc = subprocess.Popen(
                [sys.executable, "-m", "simulator.camera_hardware", str(theirs.fileno())],
                pass_fds=(theirs.fileno(),),
                env=env,
            )
        conn = multiprocessing.connection.Connection(ours.detach())
        conn.send((self.seed, self.model))
        self._proc, self._conn = proc, conn

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        if self._ready:
            return
        if self._conn is None:
            self.start()
        conn = self._conn
        assert conn is not None
        if not conn.poll(timeout_s):
            raise CameraError(f"{self.name}: the camera process did not start in {timeout_s:.0f} s", backend=BACKEND)
        if conn.recv() != "ready":
            raise CameraError(f"{self.name}: the camera process answered wrongly at its start", backend=BACKEND)
        self._ready = True

    def stop(self) -> None:
        with self._lock:
            conn, proc = self._conn, self._proc
            self._conn = self._proc = None
            self._ready = False
        if conn is not None:
            with contextlib.suppress(OSError):  # already gone
                conn.send(None)
            conn.close()
        if proc is not None:
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.terminate()
                proc.wait(timeout=5)

    def _live_conn(self) -> multiprocessing.connection.Connection:
        """The pipe, with the late answers of timed-out requests read and dropped (under the lock)."""
        if not self._ready:
            self.wait_ready()
        conn = self._conn
        if conn is None:
            raise CameraError(f"{self.name}: the camera process is stopped", backend=BACKEND)
        while self._late:
            if not conn.poll(READY_TIMEOUT_S):
                raise CameraTimeoutError(f"{self.name}: the camera process stopped answering", backend=BACKEND)
            conn.recv_bytes() if self._late.pop(0) == "bytes" else conn.recv()
        return conn

    def open_session(self, seed: int) -> int:
        """A new stream of random draws (one per simulated camera driver, for its frames' noise)."""
        with self._lock:
            self._sessions += 1
            key = self._sessions
            self._live_conn().send(("session", key, seed))
        return key

    def announce(self, recipes: Sequence[RockRecipe]) -> None:
        """Rocks that will come into view: the process builds them now, before a frame needs them."""
        with self._lock:
            new = [r for r in recipes if r[1] not in self._sent]
            if new:
                self._live_conn().send(("rocks", new))
                self._sent.update(r[1] for r in new)

    def frame(
        self, key: int, travel_mm: float, placed: Sequence[tuple[RockRecipe, PoseTuple]], timeout_s: float
    ) -> Image:
        """The sorting camera's frame at belt travel ``travel_mm`` with these rocks in view."""
        assert self.model is not None, "the recognition camera takes shots, not frames"
        w, h = self.model.image_size
        buf = bytearray(w * h * 3)
        with self._lock:
            conn = self._live_conn()
            self._sent.update(recipe[1] for recipe, _ in placed)
            conn.send(("frame", key, float(travel_mm), list(placed)))
            if not conn.poll(timeout_s):
                self._late.append("bytes")
                raise CameraTimeoutError(f"{self.name}: no frame within {timeout_s:.2f} s", backend=BACKEND)
            n = conn.recv_bytes_into(buf)
        if n != len(buf):
            raise CameraError(f"{self.name}: frame of {n} bytes, expected {len(buf)}", backend=BACKEND)
        return np.frombuffer(buf, dtype=np.uint8).reshape(h, w, 3)

    def start_recognition(
        self, key: int, spool: Path, profile: BeltProfile, t0: float, offset_mm: float, position_noise_mm: float
    ) -> None:
        """Session ``key`` writes its photographs into ``spool`` itself, each when the belt (``profile``
        from ``t0``) has carried its rock onto the recognition line (``plan``)."""
        with self._lock:
            self._live_conn().send(("spool", key, str(spool), profile, t0, offset_mm, position_noise_mm))

    def plan(
        self,
        key: int,
        target_id: str,
        target: tuple[RockRecipe, PoseTuple],
        neighbours: Sequence[tuple[RockRecipe, PoseTuple]],
        travel_mm: float,
    ) -> None:
        """Photograph ``target`` as it lies at belt travel ``travel_mm`` (its recognition instant), rendered
        now, written into the spool once the belt gets there; no answer."""
        with self._lock:
            self._live_conn().send(("plan", key, target_id, target[0], target[1], list(neighbours), travel_mm))

    def taken(self, key: int, final: bool = False) -> list[tuple[str, float]]:
        """The photographs written since the last call, as (target id, host time); ``final``: the planned
        ones not yet written are dropped first (the recognition system stops)."""
        with self._lock:
            conn = self._live_conn()
            conn.send(("taken", key, final))
            if not conn.poll(READY_TIMEOUT_S):
                self._late.append("obj")
                raise CameraTimeoutError(f"{self.name}: no answer within {READY_TIMEOUT_S:.0f} s", backend=BACKEND)
            written: list[tuple[str, float]] = conn.recv()
        return written

    def cpu_s(self) -> float | None:
        """CPU seconds the camera process has used (None once it is stopped)."""
        with self._lock:
            if self._conn is None:
                return None
            conn = self._live_conn()
            conn.send(("cpu",))
            return float(conn.recv())


if __name__ == "__main__":
    main(sys.argv[1:])
