"""``gangue demo``: the real service against the simulated sorter over loopback Modbus TCP.

The simulated PLC (a pymodbus server) serves the encoder of the simulated belt and acknowledges
grasp targets like a robot; the simulated recognition system feeds the spool; the simulated
sorting camera renders the belt at each trigger. With ``plc_role="server"`` (``gangue demo --plc-role
server``, or ``--set plc.modbus.role=server``) the appliance hosts the mailbox and the simulated robot
is its Modbus client (``simulator/robot_client.py``): it writes the belt's encoder count into the
appliance every scan, and the appliance's encoder takes each write, stamped at its arrival (the
embedded configuration's Modbus encoder points at the appliance's own server: ``plc_server``). The faults
keep their names: ``plc-restart`` power-cycles the robot, ``plc-drop`` breaks its connection,
``plc-refuse`` silences it for 1 s. Errors are measured from what the PLC actually received against the
simulator's ground truth at the encoder count written with the target.

``faults`` (``gangue demo --faults LIST``, ``all`` for every one) injects faults on a schedule: the
first ``fault_interval_s`` after the start, then one every ``fault_interval_s``, cycling through the
list in order. After each fault the simulated PLC pulses plc_command.reset_faults (as an operator
acknowledging the alarm), and once more at the end. The names (``FAULTS``):

- ``plc-restart``: the PLC power-cycles (every register back to 0; its retained memory of consumed
  seqs survives, as a real PLC's retentive data would);
- ``plc-drop``: the PLC closes every open Modbus connection (it keeps listening);
- ``plc-refuse``: the PLC stops listening for 1 s (connections refused), then listens again with
  its registers as they were;
- ``slow-ack``: the robot takes 0.3 s to acknowledge each target, for 3 s;
- ``no-ack-burst``: the robot takes no target and acknowledges nothing for 1.5 s;
- ``appliance-restart``: the appliance is stopped without draining (its PLC link shuts down with
  targets queued and unacknowledged, as in a crash), a torn half line is appended to its journal (a
  crash in the middle of a write) and a new service starts on the same state directory: it replays
  the journal;
- ``camera-drop``: the sorting camera loses every frame for 1 s (the grab times out): the targets
  triggered meanwhile fail with a ``camera:`` reason (counted, in ``failed/``), none is located;
- ``corrupt-recognition``: the recognition system writes malformed pairs into the spool (JSON that
  does not parse, a truncated PNG, an unknown class, a JSON without its image): the spool moves each
  aside to ``failed/`` with a ``.reason`` (``corrupt_injected`` / ``corrupt_moved_aside``);
- ``slow-match``: matching takes 0.15 s longer per target for 3 s (the ``delayed`` locator backend,
  selected by the demo's configuration when this fault is asked for, around the chosen backend).

The summary then still has to show lost = 0 and duplicated = 0. It also reports ``faults_injected``,
the status and fault bits the PLC saw during the run and the fault bits left after the last reset.
"""

from __future__ import annotations

import gc
import itertools
import json
import logging
import socket
import statistics
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from tqdm import tqdm

from appliance.base.errors import GangueError
from appliance.base.paths import REPO_ROOT
from appliance.config import ApplianceConfig, deep_merge, load_config
from appliance.service.live_view import LiveView
from appliance.service.pipeline import Service, TargetEvent, failure_kind
from appliance.service.web import WebServer
from calibration.model import SortingCalibration, save_calibration
from simulator import sim_cpu
from simulator.belt import BeltProfile, SimBelt
from simulator.camera import SimCamera
from simulator.camera_hardware import CameraHardware
from simulator.delayed_locator import DelayedLocator
from simulator.plc import SimulatedPlc
from simulator.recognition import RECOGNITION_MM_PER_PX, SimRecognitionSystem, write_atomic
from simulator.robot_client import SimulatedRobotClient
from simulator.scene import CameraModel
from simulator.world import SimRock, SimWorld

DEMO_CONFIG = Path(__file__).with_name("demo.yaml")
SORTING_SIZE = (1440, 1080)
SORTING_MM_PER_PX = 0.5
RECOGNITION_OFFSET_MM = 1500.0
GROUP_SPACING_MM = 330.0
TERMINAL = {"acked", "failed", "not_found", "dropped"}
FAULTS = (
    "plc-restart",
    "plc-drop",
    "plc-refuse",
    "slow-ack",
    "no-ack-burst",
    "appliance-restart",
    "camera-drop",
    "corrupt-recognition",
    "slow-match",
)
SLOW_MATCH_DELAY_S = 0.15
SLOW_MATCH_FOR_S = 3.0
CAMERA_DROP_S = 1.0
CORRUPT_KINDS = ("badjson", "badpng", "badclass", "noimage")
RESET_PULSE_S = 0.7  # longer than the link's heartbeat period (0.5 s), so the appliance sees the edge

log = logging.getLogger("simulator.demo")

# The robot PLC of the demo: the Modbus server (plc.modbus.role client) or the client of the appliance's server.
RobotPlc = SimulatedPlc | SimulatedRobotClient


def parse_faults(text: str | Sequence[str] | None) -> list[str]:
    """``"a,b"``, a list of names or ``"all"`` -> fault names in order; an unknown name is an error."""
    if not text:
        return []
    items = [t.strip() for t in text.split(",")] if isinstance(text, str) else [t.strip() for t in text]
    names: list[str] = []
    for item in items:
        if not item:
            continue
        if item == "all":
            names.extend(FAULTS)
        elif item in FAULTS:
            names.append(item)
        else:
            raise GangueError(f"unknown fault {item!r}; valid: {', '.join(FAULTS)}, all")
    return names


@dataclass
class SimulatedSorter:
    """Everything on the far side of the appliance's cables, built from one seed."""

    belt: SimBelt
    world: SimWorld
    sorting_camera: CameraModel
    plc: RobotPlc
    calibration: SortingCalibration
    # The two cameras' own processes (started by build; wait_ready before the belt's clock starts).
    sorting_hw: CameraHardware
    recognition_hw: CameraHardware

    @classmethod
    def build(
        cls,
        seed: int,
        t0: float,
        profile: BeltProfile | None = None,
        rock_pool: int = 0,
        sorting_size: tuple[int, int] = SORTING_SIZE,
        sorting_mm_per_px: float = SORTING_MM_PER_PX,
        plc_role: str = "client",
    ) -> SimulatedSorter:
        belt = SimBelt(profile or BeltProfile(), t0)
        world = SimWorld(belt, seed, RECOGNITION_OFFSET_MM, rock_pool=rock_pool)
        cam = CameraModel.looking_down(sorting_size, (0.0, 0.0), sorting_mm_per_px, tilt_deg=(3.0, 2.0))
        sorting_hw = CameraHardware(seed, cam, name="sim-sorting-camera")
        recognition_hw = CameraHardware(seed, None, name="sim-recognition-camera")
        sorting_hw.start()  # they start (imports, belt texture) while the caller builds the belt load
        recognition_hw.start()
        h = np.linalg.inv(cam.homography_img_from_world)
        calibration = SortingCalibration(
            image_size=sorting_size,
            homography=h / h[2, 2],
            counts_per_mm=belt.profile.counts_per_mm,
            recognition_offset_mm=RECOGNITION_OFFSET_MM,
            recognition_mm_per_px=RECOGNITION_MM_PER_PX,
            metadata={"source": "simulator", "seed": seed},
        )
        rmap, encoder = REPO_ROOT / "config" / "modbus_map.yaml", lambda: belt.encoder_count(time.monotonic())
        plc: RobotPlc
        if plc_role == "server":  # the appliance's server listens on a free port; the robot connects to it
            plc = SimulatedRobotClient(rmap, port=free_port(), encoder=encoder)
        else:
            plc = SimulatedPlc(rmap, encoder=encoder)
        return cls(belt, world, cam, plc, calibration, sorting_hw, recognition_hw)

    def wait_ready(self) -> None:
        """Both camera processes serve, with the world's rock pool (if any) built in them as in the world."""
        recipes = self.world.fill_pool() if self.world.rock_pool > 0 else []
        for hw in (self.sorting_hw, self.recognition_hw):
            hw.wait_ready()
            hw.announce(recipes)
        for hw in (self.sorting_hw, self.recognition_hw):
            hw.cpu_s()  # a round trip: the process has built what was announced before it answers

    def announce(self, rocks: Sequence[SimRock]) -> None:
        """Rocks now on the belt: both camera processes build them before a frame needs them."""
        recipes = self.world.recipes(list(rocks))
        self.sorting_hw.announce(recipes)
        self.recognition_hw.announce(recipes)

    def stop_cameras(self) -> None:
        self.sorting_hw.stop()
        self.recognition_hw.stop()

    def camera_cpu_s(self) -> float | None:
        """CPU seconds both camera processes have used (None when one is not running)."""
        a, b = self.sorting_hw.cpu_s(), self.recognition_hw.cpu_s()
        return None if a is None or b is None else a + b


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (for the appliance's Modbus server in the demo)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def plc_role_of(settings: dict[str, Any] | None) -> str:
    """``plc.modbus.role`` of ``gangue demo --set`` overrides (client unless they say server)."""
    modbus = ((settings or {}).get("plc") or {}).get("modbus") or {}
    return str(modbus.get("role", "client")) if isinstance(modbus, dict) else "client"


def demo_config(
    state_dir: Path,
    plc_port: int,
    log_level: str,
    locator: str | None = None,
    slow_match: bool = False,
    settings: dict[str, Any] | None = None,
) -> ApplianceConfig:
    """The embedded configuration with the demo's paths and ports; ``settings`` (``gangue demo --set``) is
    merged over it."""
    overrides: dict[str, Any] = {
        "spool": {"directory": str(state_dir / "spool")},
        "calibration": {"file": str(state_dir / "calibration.yaml")},
        "encoder": {"modbus": {"port": plc_port}},
        "plc": {"modbus": {"port": plc_port}},
        "state_dir": str(state_dir / "state"),
        "log_level": log_level,
    }
    if locator is not None:
        overrides["locator"] = {"backend": locator}
    if settings:
        overrides = deep_merge(overrides, settings)
    if slow_match:  # the delayed backend around the chosen one; the fault turns its delay up and down
        inner = load_config(DEMO_CONFIG, overrides=overrides).locator.backend
        delayed = {"backend": "delayed", "delayed": {"inner": inner, "delay_s": 0.0}}
        overrides = deep_merge(overrides, {"locator": delayed})
    return load_config(DEMO_CONFIG, overrides=overrides)


def parse_settings(items: Sequence[str] | None) -> dict[str, Any]:
    """``["locator.classical.max_features=1000", ...]`` -> nested overrides (values parsed as YAML)."""
    out: dict[str, Any] = {}
    for item in items or ():
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise GangueError(f"--set: expected KEY=VALUE (dotted key), got {item!r}")
        node = out
        *parents, leaf = key.strip().split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = yaml.safe_load(raw)
    return out


class CorruptRecognition:
    """Malformed recognition pairs dropped into the spool (the ``corrupt-recognition`` fault)."""

    def __init__(self, spool: Path) -> None:
        self.spool = spool
        self.ids: list[str] = []
        self._n = itertools.count()

    def inject(self) -> None:
        ok, png = cv2.imencode(".png", np.full((360, 455, 3), 90, np.uint8))
        assert ok
        good = png.tobytes()
        n = next(self._n)
        for kind in CORRUPT_KINDS:
            tid = f"corrupt{n:04d}-{kind}"
            doc = {"id": tid, "class": "gangue", "encoder_count": 1000, "belt_position_mm": {"x": 0, "y": 0},
                   "target": {"box": [10, 10, 200, 200]}}  # fmt: skip
            image: bytes | None = good
            data = json.dumps(doc).encode()
            if kind == "badjson":
                data = b'{"id": "' + tid.encode() + b'", "class": gan'
            elif kind == "badpng":
                image = good[: len(good) // 3]
            elif kind == "badclass":
                data = json.dumps(dict(doc, **{"class": "granite"})).encode()
            elif kind == "noimage":
                image = None
            if image is not None:
                write_atomic(self.spool / f"{tid}.png", image)
            write_atomic(self.spool / f"{tid}.json", data)
            self.ids.append(tid)

    def moved_aside(self) -> int:
        """Corrupt pairs the spool moved to failed/ with a reason file."""
        failed = self.spool / "failed"
        return sum(1 for tid in self.ids if (failed / f"{tid}.reason").exists())


def _percentile(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 2) if values else None


class FaultInjector:
    """Injects the named faults on a schedule and watches the status/fault words the PLC sees."""

    def __init__(
        self,
        faults: Sequence[str],
        plc: RobotPlc,
        restart_appliance: Callable[[], None],
        interval_s: float,
        hooks: dict[str, Callable[[], None]] | None = None,
    ) -> None:
        self.faults = list(faults)
        self.plc = plc
        self.restart_appliance = restart_appliance
        self.interval_s = interval_s
        # Faults on the appliance's side of the cables: camera-drop, corrupt-recognition, slow-match.
        self.hooks = dict(hooks or {})
        self.injected: Counter[str] = Counter()
        self.status_seen: set[str] = set()
        self.faults_seen: set[str] = set()
        self._stop = threading.Event()
        self._threads = [sim_cpu.thread(self._schedule, "demo-faults"), sim_cpu.thread(self._watch, "demo-watch")]

    def start(self) -> None:
        for th in self._threads if self.faults else self._threads[1:]:
            th.start()

    def stop(self) -> None:
        self._stop.set()
        for th in self._threads:
            if th.is_alive():
                th.join(timeout=30)

    def _schedule(self) -> None:
        for name in itertools.cycle(self.faults):
            if self._stop.wait(self.interval_s):
                return
            log.warning("injecting fault %s", name)
            try:
                self._inject(name)
            except Exception:  # the demo goes on; the summary shows what was injected
                log.exception("fault %s could not be injected", name)
                continue
            self.injected[name] += 1
            self._stop.wait(0.2)
            self.pulse_reset()

    def _inject(self, name: str) -> None:
        plc = self.plc
        if name == "plc-restart":
            plc.restart()
        elif name == "plc-drop":
            plc.drop_connections()
        elif name == "plc-refuse":
            plc.refuse_connections(1.0)
        elif name == "slow-ack":
            plc.ack_delay_s = 0.3
            self._stop.wait(3.0)
            plc.ack_delay_s = 0.0
        elif name == "no-ack-burst":
            plc.ack_enabled = False
            self._stop.wait(1.5)
            plc.ack_enabled = True
        elif name == "appliance-restart":
            with sim_cpu.appliance_work():  # stopping and starting a service is the appliance's CPU
                self.restart_appliance()
        elif name in self.hooks:
            self.hooks[name]()
        else:  # parse_faults refuses unknown names earlier
            raise ValueError(name)

    def pulse_reset(self) -> None:
        """The operator acknowledges the alarm: plc_command.reset_faults high for a moment, then low."""
        cmd = self.plc.map.register("plc_command")
        try:
            self.plc.write_register("plc_command", cmd.mask("enable") | cmd.mask("reset_faults"))
            time.sleep(RESET_PULSE_S)
            self.plc.write_register("plc_command", cmd.mask("enable"))
        except RuntimeError:  # the PLC is restarting: it comes back with reset_faults low
            pass

    def read_faults(self) -> set[str] | None:
        reg = self.plc.map.register("appliance_faults")
        try:
            word = self.plc.read_register("appliance_faults")
        except RuntimeError:
            return None
        return {b.name for b in reg.bits if word & (1 << b.bit)}

    def _watch(self) -> None:
        status = self.plc.map.register("appliance_status")
        while not self._stop.wait(0.1):
            try:
                word = self.plc.read_register("appliance_status")
            except RuntimeError:
                continue
            self.status_seen |= {b.name for b in status.bits if word & (1 << b.bit)}
            self.faults_seen |= self.read_faults() or set()


class ServiceUnderFaults:
    """The running service, the faults on the appliance's side of the cables, and the injector.

    ``make_service(generation)`` builds a service: generation 0 at the start, 1, 2, ... after each
    ``appliance-restart``. ``service`` is the current one (read it under ``lock``).
    """

    def __init__(
        self,
        make_service: Callable[[int], Service],
        spool: Path,
        fault_names: Sequence[str],
        plc: RobotPlc,
        interval_s: float,
    ) -> None:
        self.lock = threading.Lock()
        self._make_service = make_service
        self.service = make_service(0)
        self.restarts = 0
        self.corrupt = CorruptRecognition(spool)
        self.dropped_frames = 0
        self.fault_names = list(fault_names)
        hooks: dict[str, Callable[[], None]] = {
            "camera-drop": self._camera_drop,
            "corrupt-recognition": self.corrupt.inject,
            "slow-match": lambda: slow_match(self.service),
        }
        self.injector = FaultInjector(fault_names, plc, self.restart_appliance, interval_s, hooks)

    def restart_appliance(self) -> None:
        """The appliance-restart fault: a stop without drain, a torn journal line, a new service."""
        with self.lock:
            old = self.service
            old.stop(drain_timeout_s=0.0)  # no drain: what the link holds stays in the journal
            journal = old.journal_path()
            if journal is not None and journal.exists():
                with open(journal, "a", encoding="utf-8") as f:
                    f.write('{"op":"ack","id":"t0')  # torn by the "crash": no newline, half a record
            self.restarts += 1
            del old
            gc.collect()  # in-process "crash": free the old service's frames before the new one runs
            self.service = self._make_service(self.restarts)
            self.service.start()

    def _camera_drop(self) -> None:
        with self.lock:
            cam = self.service.camera
        assert isinstance(cam, SimCamera)
        before = cam.dropped_frames
        cam.drop_frames(CAMERA_DROP_S)
        time.sleep(CAMERA_DROP_S)
        self.dropped_frames += cam.dropped_frames - before

    def finish(self, drain_timeout_s: float) -> set[str] | None:
        """After the injector stopped: the final fault reset, then the service stopped with a drain.

        Returns the fault bits left after the reset (None without faults)."""
        faults_left = _final_reset(self.injector) if self.fault_names else None
        with self.lock:
            self.service.stop(drain_timeout_s=drain_timeout_s)
        return faults_left

    def summary(self, faults_left: set[str] | None) -> dict[str, Any]:
        """What was injected and what the PLC saw (empty without faults)."""
        if not self.fault_names:
            return {}
        inj = self.injector
        return {
            "faults_injected": dict(inj.injected),
            "appliance_restarts": self.restarts,
            "corrupt_injected": len(self.corrupt.ids),
            "corrupt_moved_aside": self.corrupt.moved_aside(),
            "camera_frames_dropped": self.dropped_frames,
            "status_bits_seen": sorted(inj.status_seen),
            "fault_bits_seen": sorted(inj.faults_seen),
            "fault_bits_after_reset": sorted(faults_left) if faults_left is not None else None,
        }


@dataclass
class SorterSetup:
    """The simulated sorter wired to an appliance: its PLC listening, the calibration saved in the state
    directory, the configuration for both, and the service under faults (built, not started)."""

    sorter: SimulatedSorter
    config: ApplianceConfig
    run: ServiceUnderFaults
    state_dir: Path
    tmp: tempfile.TemporaryDirectory[str] | None  # the state directory when the caller gave none
    live: LiveView | None = None  # the live view every service generation feeds (live_view=True)

    def cleanup(self) -> None:
        """Remove the temporary state directory, if one was made."""
        if self.tmp is not None:
            self.tmp.cleanup()


def set_up_sorter(
    sorter: SimulatedSorter,
    state_dir: Path | None,
    seed: int,
    log_level: str,
    locator: str | None,
    fault_names: Sequence[str],
    fault_interval_s: float,
    settings: dict[str, Any] | None,
    listener: Callable[[TargetEvent], None],
    tmp_prefix: str,
    live_view: bool = False,
) -> SorterSetup:
    """Start the sorter's PLC and build the appliance against it (``gangue demo`` and its soak): each service
    generation gets its own simulated sorting camera (seed ``seed + generation``) and ``listener``."""
    tmp = None
    if state_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix=tmp_prefix)
        state_dir = Path(tmp.name)
    state_dir.mkdir(parents=True, exist_ok=True)
    sorter.plc.start()
    save_calibration(sorter.calibration, state_dir / "calibration.yaml")
    config = demo_config(
        state_dir, sorter.plc.port, log_level, locator, slow_match="slow-match" in fault_names, settings=settings
    )

    serve = live_view and config.service.http.enabled and config.service.live_view.enabled
    live = LiveView(config.service.live_view, config.state_dir) if serve else None

    def new_service(generation: int) -> Service:
        cam = SimCamera(config.camera, sorter.world, sorter.sorting_hw, seed=seed + generation)
        svc = Service(config, calibration=sorter.calibration, camera=cam)
        svc.add_listener(listener)
        if live is not None:
            live.attach(svc)
        return svc

    run = ServiceUnderFaults(new_service, config.spool.directory, fault_names, sorter.plc, fault_interval_s)
    return SorterSetup(sorter, config, run, state_dir, tmp, live)


def run_demo(
    targets: int = 50,
    seed: int = 1,
    state_dir: Path | None = None,
    quiet: bool = False,
    log_level: str = "WARNING",
    timeout_s: float | None = None,
    locator: str | None = None,
    faults: str | Sequence[str] | None = None,
    fault_interval_s: float = 4.0,
    settings: dict[str, Any] | None = None,
    plc_role: str | None = None,
) -> dict[str, Any]:
    """``plc_role``: client (the simulated PLC hosts the mailbox) or server (the appliance does); None: as
    ``settings`` say (``plc.modbus.role``), client by default."""
    fault_names = parse_faults(faults)
    logging.getLogger().setLevel(log_level)
    if plc_role is not None:
        settings = deep_merge(settings or {}, {"plc": {"modbus": {"role": plc_role}}})
    sorter = SimulatedSorter.build(seed, t0=time.monotonic(), plc_role=plc_role_of(settings))
    first_u = -RECOGNITION_OFFSET_MM - 150.0
    sim_targets = [sorter.world.add_group(first_u - i * GROUP_SPACING_MM, f"t{i:05d}") for i in range(targets)]
    sorter.announce(sorter.world.rocks)
    # Building the rocks takes a while; the belt's clock starts once they lie ready, both cameras serve and
    # the service has started (its models loaded), so that the first target finds the appliance warm.
    sorter.wait_ready()

    events: dict[str, list[TargetEvent]] = defaultdict(list)
    expected = {t.target_id for t in sim_targets}
    terminal: set[str] = set()
    lock = threading.Lock()
    bar = tqdm(total=targets, desc="targets", unit="tgt", disable=quiet, leave=False)

    def on_event(ev: TargetEvent) -> None:
        with lock:
            events[ev.target_id].append(ev)
            if ev.kind in TERMINAL and ev.target_id in expected and ev.target_id not in terminal:
                terminal.add(ev.target_id)
                bar.update(1)

    setup = set_up_sorter(
        sorter,
        state_dir,
        seed,
        log_level,
        locator,
        fault_names,
        fault_interval_s,
        settings,
        on_event,
        "gangue-demo-",
        True,
    )
    run, injector = setup.run, setup.run.injector
    recognition = SimRecognitionSystem(
        sorter.world, sorter.recognition_hw, setup.config.spool.directory, sim_targets, seed
    )
    t_start = time.monotonic()
    cpu = sim_cpu.ApplianceCpu()
    web = None
    try:
        if setup.live is not None:
            http = setup.config.service.http
            web = WebServer(http, lambda: run.service.metrics.render(), lambda: run.service.health(), setup.live)
            web.start()
            print(f"live view: {web.url}/", file=sys.stderr, flush=True)
        run.service.start()
        sorter.belt.t0 = time.monotonic() + 1.5
        cpu.start()
        cameras0 = sorter.camera_cpu_s()
        recognition.start()
        injector.start()
        limit = timeout_s if timeout_s is not None else 60.0 + targets * 2.0
        while time.monotonic() - t_start < limit:
            with lock:
                if len(terminal) >= targets:
                    break
            time.sleep(0.05)
        cpu.main_done()
        injector.stop()
        recognition.stop()
        faults_left = run.finish(drain_timeout_s=5.0)
        cpu.stop()
        cameras1 = sorter.camera_cpu_s()
    finally:
        injector.stop()
        recognition.stop()
        sorter.plc.stop()
        sorter.stop_cameras()
        bar.close()
        if web is not None:
            web.stop()
    summary = summarise(targets, {k: v for k, v in events.items() if k in expected}, sorter, time.monotonic() - t_start)
    summary.update(cpu_summary(cpu, targets, int(summary["located"]), cameras0, cameras1))
    summary.update(run.summary(faults_left))
    setup.cleanup()
    return summary


def cpu_summary(
    cpu: sim_cpu.ApplianceCpu, targets: int, located: int, cameras0: float | None, cameras1: float | None
) -> dict[str, Any]:
    """The run's CPU seconds: the appliance's per target (and per located target: all of it over those
    located, an upper bound of what locating one costs), the simulator's and the camera processes' totals."""
    cameras = None if cameras0 is None or cameras1 is None else round(cameras1 - cameras0, 2)
    return {
        "cpu_s_per_target": round(cpu.appliance_s / targets, 4) if targets else None,
        "cpu_s_per_located": round(cpu.appliance_s / located, 4) if located else None,
        "cpu_s_appliance": round(cpu.appliance_s, 2),
        "cpu_s_simulator": round(cpu.simulator_s, 2),
        "cpu_s_cameras": cameras,
    }


def slow_match(service: Service) -> None:
    """The slow-match fault: the delayed locator backend turned up for a while, then back to 0."""
    locator = service.locator
    if not isinstance(locator, DelayedLocator):
        raise GangueError("slow-match needs the delayed locator backend (demo_config(slow_match=True))")
    locator.set_delay(SLOW_MATCH_DELAY_S)
    time.sleep(SLOW_MATCH_FOR_S)
    locator.set_delay(0.0)


def _final_reset(injector: FaultInjector) -> set[str] | None:
    """Pulse reset_faults (again while something stays latched, up to 3 times); the fault bits left."""
    left = injector.read_faults()
    for _ in range(3):
        injector.pulse_reset()
        time.sleep(0.3)  # a status period or two for the appliance to clear and write
        left = injector.read_faults()
        if not left:
            break
    return left


def refusal_kind(kind: str, reason: str) -> str:
    """The key of ``refused`` for a target's failed or not_found event: the failure's class (camera, expired,
    overload, stale_encoder, bad_input, ...; ``failure_kind``), or ``not_found:`` and the locator's reason."""
    return f"not_found:{reason}" if kind == "not_found" else failure_kind(reason)


def refusal(events: Sequence[TargetEvent]) -> str | None:
    """Why the target went to the spool's failed/ (its last failed or not_found event), or None."""
    for e in reversed(events):
        if e.kind in ("not_found", "failed"):
            return refusal_kind(e.kind, str(e.data.get("reason", "")))
        if e.kind in ("located", "written", "acked"):
            return None
    return None


def summarise(
    targets: int, events: dict[str, list[TargetEvent]], sorter: SimulatedSorter, elapsed_s: float
) -> dict[str, Any]:
    kinds: dict[str, Counter[str]] = {tid: Counter(e.kind for e in evs) for tid, evs in events.items()}
    located = {tid for tid, c in kinds.items() if c["located"]}
    seq_to_id = {e.data["seq"]: tid for tid, evs in events.items() for e in evs if e.kind == "written"}
    received: Counter[str] = Counter()
    errors: list[float] = []
    angle_errors: list[float] = []
    unknown = 0
    written_counts: list[int] = []
    for r in sorter.plc.receipts:
        tid = seq_to_id.get(r.seq)
        if tid is None:
            unknown += 1
            continue
        received[tid] += 1
        if received[tid] > 1:
            continue
        written_counts.append(r.target.encoder_count)
        truth = sorter.world.truth(tid, r.target.encoder_count, r.host_time)
        errors.append(float(np.hypot(r.target.x_mm - truth.x_mm, r.target.y_mm - truth.y_mm)))
        d = (r.target.angle_deg - truth.angle_deg + 90.0) % 180.0 - 90.0  # a rectangle is symmetric by 180
        angle_errors.append(abs(d))
    latencies = [
        e.data["latency_ms"] for evs in events.values() for e in evs if e.kind == "written" and "latency_ms" in e.data
    ]
    match_ms = [e.data["timings_ms"]["total"] for evs in events.values() for e in evs if e.kind == "located"]
    refused = Counter(kind for kind in map(refusal, events.values()) if kind is not None)
    return {
        "targets": targets,
        "claimed": sum(1 for c in kinds.values() if c["claimed"]),
        "located": len(located),
        "not_found": sum(1 for c in kinds.values() if c["not_found"]),
        "refused": dict(refused),
        "written": sum(1 for c in kinds.values() if c["written"]),
        "acked": sum(1 for c in kinds.values() if c["acked"]),
        "received_by_plc": len(received),
        "lost": len([tid for tid in located if received[tid] == 0]),
        "duplicated": sum(1 for n in received.values() if n > 1) + unknown,
        "dropped": sum(1 for c in kinds.values() if c["dropped"]),
        "median_error_mm": round(statistics.median(errors), 2) if errors else None,
        "p95_error_mm": _percentile(errors, 95),
        "max_error_mm": round(max(errors), 2) if errors else None,
        "median_angle_error_deg": round(statistics.median(angle_errors), 2) if angle_errors else None,
        "p50_latency_ms": _percentile(latencies, 50),
        "p99_latency_ms": _percentile(latencies, 99),
        "p50_match_ms": _percentile(match_ms, 50),
        "elapsed_s": round(elapsed_s, 1),
        "written_encoder_counts": written_counts,
        "errors_mm": [round(e, 3) for e in errors],
    }
