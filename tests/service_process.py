"""The real ``gangue run`` as a child process, against a simulated sorter in the test process.

Everything talks over 127.0.0.1 or a unix socket the test owns:

- the simulated PLC (pymodbus server) serves the encoder of a simulated belt and acknowledges targets;
- the sorting camera is the ``files`` backend serving one rendered image with a rock at the trigger
  line, and every recognition target is a recognition view of that rock, written into the spool with
  the encoder count of the moment it is written: each target reaches the trigger line
  offset / speed seconds later and is found in that image;
- ``NOTIFY_SOCKET`` is a datagram socket bound by the test (``Notifications``), ``WATCHDOG_USEC``
  is set, so the child behaves as under systemd;
- the health/metrics endpoint listens on a free loopback port.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from appliance.base.paths import REPO_ROOT
from calibration.belt_geometry import rect_pose
from calibration.model import SortingCalibration, save_calibration
from simulator.belt import BeltProfile, SimBelt
from simulator.plc import SimulatedPlc
from simulator.recognition import RECOGNITION_MM_PER_PX, RECOGNITION_SIZE, write_atomic
from simulator.scene import BeltTexture, CameraModel, Lighting, SceneRenderer, recognition_view
from simulator.world import Disturbance, SimWorld

GANGUE = Path(sys.executable).with_name("gangue")
OFFSET_MM = 800.0  # recognition line -> trigger line: 2 s at 400 mm/s
SORTING_SIZE = (960, 720)
SORTING_MM_PER_PX = 0.6


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class Notifications:
    """The systemd side of sd_notify: a datagram socket; every message kept with its arrival time."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                for line in data.decode().splitlines():
                    self.messages.append((time.monotonic(), line))

    def times(self, message: str) -> list[float]:
        with self._lock:
            return [t for t, m in self.messages if m == message]

    def lines(self, prefix: str = "") -> list[str]:
        with self._lock:
            return [m for _, m in self.messages if m.startswith(prefix)]

    def wait_for(self, message: str, timeout_s: float) -> float:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            got = self.times(message)
            if got:
                return got[0]
            time.sleep(0.05)
        raise AssertionError(f"no {message!r} within {timeout_s} s; got {self.lines()}")

    def close(self) -> None:
        self._stop.set()
        self.sock.close()
        self._thread.join(timeout=2)


@dataclass
class StaticSorter:
    """Belt, PLC and one rock, rendered once for both cameras."""

    root: Path
    belt: SimBelt
    plc: SimulatedPlc
    recognition_png: bytes
    recognition_doc: dict[str, Any]
    sorting_png: Path
    calibration_file: Path
    written: list[str] = field(default_factory=list)

    @classmethod
    def build(cls, root: Path, seed: int = 5) -> StaticSorter:
        root.mkdir(parents=True, exist_ok=True)
        belt = SimBelt(BeltProfile(fluctuation=()), time.monotonic())
        world = SimWorld(belt, seed, OFFSET_MM, Disturbance(0.0, 0.0, 0.0))
        renderer = SceneRenderer(BeltTexture(seed))
        rng = np.random.default_rng(seed)
        target = world.add_group(0.0, "rock")
        # Recognition: the rock on the recognition line (world x = -OFFSET_MM).
        travel_r = -OFFSET_MM
        pose = world.world_pose(target, travel_r)
        cam_r = CameraModel.looking_down(RECOGNITION_SIZE, (pose.x_mm, pose.y_mm), RECOGNITION_MM_PER_PX)
        image, polygon = recognition_view(
            renderer, cam_r, target.rock, pose, world.neighbours(target, travel_r), travel_r,
            Lighting.random(rng, strength=0.3), rng,
        )  # fmt: skip
        rect = rect_pose(pose.transform(target.rock.outline_mm))
        doc = {
            "class": "gangue",
            "belt_position_mm": {"x": rect.x_mm + OFFSET_MM, "y": rect.y_mm},
            "size_mm": [round(rect.length_mm, 1), round(rect.width_mm, 1)],
            "target": {"polygon": np.round(polygon, 2).tolist()},
        }
        ok, png = cv2.imencode(".png", image)
        assert ok
        # Sorting: the rock on the trigger line (world x = 0).
        cam_s = CameraModel.looking_down(SORTING_SIZE, (0.0, 0.0), SORTING_MM_PER_PX, tilt_deg=(2.0, 1.0))
        travel_s = -world.belt_pose(target, 0.0).x_mm
        sorting = renderer.render(cam_s, world.visible(cam_s, travel_s), travel_s, Lighting(gain=0.9), rng)
        sorting_png = root / "sorting" / "frame.png"
        sorting_png.parent.mkdir(exist_ok=True)
        cv2.imwrite(str(sorting_png), sorting)
        h = np.linalg.inv(cam_s.homography_img_from_world)
        cal = SortingCalibration(
            image_size=SORTING_SIZE,
            homography=h / h[2, 2],
            counts_per_mm=belt.profile.counts_per_mm,
            recognition_offset_mm=OFFSET_MM,
            recognition_mm_per_px=RECOGNITION_MM_PER_PX,
            metadata={"source": "tests/service_process.py"},
        )
        cal_file = root / "calibration.yaml"
        save_calibration(cal, cal_file)
        rmap = REPO_ROOT / "config" / "modbus_map.yaml"
        plc = SimulatedPlc(rmap, encoder=lambda: belt.encoder_count(time.monotonic()))
        plc.start()
        return cls(root, belt, plc, png.tobytes(), doc, sorting_png, cal_file)

    @property
    def spool(self) -> Path:
        return self.root / "spool"

    def write_target(self, target_id: str, upstream_mm: float = 0.0) -> None:
        """The rock reported ``upstream_mm`` farther up the belt than the recognition line: it reaches the
        trigger line (OFFSET_MM + upstream_mm) / speed after this call. The one sorting image shows it there,
        so a capture is right only when the service triggers on time; a late trigger sees it off its
        prediction (the static frame cannot show a rock that has moved on)."""
        self.spool.mkdir(parents=True, exist_ok=True)
        doc = dict(self.recognition_doc, id=target_id, encoder_count=self.belt.encoder_count(time.monotonic()))
        pos = self.recognition_doc["belt_position_mm"]
        doc["belt_position_mm"] = {"x": pos["x"] - upstream_mm, "y": pos["y"]}
        write_atomic(self.spool / f"{target_id}.png", self.recognition_png)
        write_atomic(self.spool / f"{target_id}.json", json.dumps(doc).encode())
        self.written.append(target_id)

    def config(self, http_port: int, **service: Any) -> Path:
        locator = service.pop("locator", {"backend": "classical"})
        data = {
            "spool": {"directory": str(self.spool), "poll_interval_s": 0.01},
            "calibration": {"file": str(self.calibration_file)},
            "tracking": {"search_margin_mm": 60.0},
            "encoder": {"poll_hz": 200, "modbus": {"host": "127.0.0.1", "port": self.plc.port}},
            "camera": {"backend": "files", "files": {"pattern": str(self.sorting_png)}},
            "locator": locator,
            "plc": {
                "max_target_age_s": 30.0,
                "modbus": {
                    "host": "127.0.0.1",
                    "port": self.plc.port,
                    "reconnect_delay_s": 0.05,
                    "reconnect_delay_max_s": 0.5,
                },
            },
            "service": {"http": {"host": "127.0.0.1", "port": http_port}, **service},
            "state_dir": str(self.root / "state"),
            "log_level": "INFO",
        }
        path = self.root / "appliance.yaml"
        path.write_text(yaml.safe_dump(data), encoding="utf-8")
        return path

    def stop(self) -> None:
        self.plc.stop()


class GangueRun:
    """``gangue run --config CONFIG`` under a notify socket; its log is read line by line."""

    def __init__(self, config: Path, notify: Path, watchdog_usec: int = 1_000_000) -> None:
        env = dict(os.environ, NOTIFY_SOCKET=str(notify), WATCHDOG_USEC=str(watchdog_usec))
        env.pop("WATCHDOG_PID", None)
        env.pop("JOURNAL_STREAM", None)
        self.proc = subprocess.Popen(
            [str(GANGUE), "run", "--config", str(config)],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=env,
            text=True,
        )
        self.log: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.log.append(line.rstrip("\n"))

    def events(self, kind: str) -> list[str]:
        """Target ids of the log lines 'target ID KIND ...' (one event per line)."""
        pat = re.compile(rf"target (\S+) {kind}\b")
        return [m.group(1) for line in list(self.log) if (m := pat.search(line))]

    def written_seqs(self) -> dict[int, str]:
        pat = re.compile(r"target (\S+) written seq=(\d+)")
        return {int(m.group(2)): m.group(1) for line in list(self.log) if (m := pat.search(line))}

    def terminate(self, timeout_s: float = 30.0) -> int:
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(timeout=timeout_s)
        self._reader.join(timeout=5)
        return rc

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self._reader.join(timeout=5)

    def tail(self, n: int = 40) -> str:
        return "\n".join(self.log[-n:])


def http_get(port: int, path: str) -> tuple[int, str]:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as resp:
            return resp.status, resp.read().decode()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode()
