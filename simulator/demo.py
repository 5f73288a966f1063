"""``gangue demo``: the real service against the simulated sorter over loopback Modbus TCP.

The simulated PLC (a pymodbus server) serves the encoder of the simulated belt and acknowledges
grasp targets like a robot; the simulated recognition system feeds the spool; the simulated
sorting camera renders the belt at each trigger. Errors are measured from what the PLC actually
received against the simulator's ground truth at the encoder count written with the target.
"""

from __future__ import annotations

import logging
import statistics
import tempfile
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from appliance.config import REPO_ROOT, ApplianceConfig, load_config
from appliance.service import Service, TargetEvent
from calibration.model import SortingCalibration, save_calibration
from simulator.belt import BeltProfile, SimBelt
from simulator.camera import SimCamera
from simulator.plc import SimulatedPlc
from simulator.recognition import RECOGNITION_MM_PER_PX, SimRecognitionSystem
from simulator.scene import BeltTexture, CameraModel, SceneRenderer
from simulator.world import SimWorld

DEMO_CONFIG = Path(__file__).with_name("demo.yaml")
SORTING_SIZE = (1440, 1080)
SORTING_MM_PER_PX = 0.5
RECOGNITION_OFFSET_MM = 1500.0
GROUP_SPACING_MM = 330.0
TERMINAL = {"acked", "failed", "not_found", "dropped"}


@dataclass
class SimulatedSorter:
    """Everything on the far side of the appliance's cables, built from one seed."""

    belt: SimBelt
    world: SimWorld
    renderer: SceneRenderer
    sorting_camera: CameraModel
    plc: SimulatedPlc
    calibration: SortingCalibration

    @classmethod
    def build(cls, seed: int, t0: float, profile: BeltProfile | None = None) -> SimulatedSorter:
        belt = SimBelt(profile or BeltProfile(), t0)
        world = SimWorld(belt, seed, RECOGNITION_OFFSET_MM)
        renderer = SceneRenderer(BeltTexture(seed))
        cam = CameraModel.looking_down(SORTING_SIZE, (0.0, 0.0), SORTING_MM_PER_PX, tilt_deg=(3.0, 2.0))
        h = np.linalg.inv(cam.homography_img_from_world)
        calibration = SortingCalibration(
            image_size=SORTING_SIZE,
            homography=h / h[2, 2],
            counts_per_mm=belt.profile.counts_per_mm,
            recognition_offset_mm=RECOGNITION_OFFSET_MM,
            recognition_mm_per_px=RECOGNITION_MM_PER_PX,
            metadata={"source": "simulator", "seed": seed},
        )
        plc = SimulatedPlc(
            REPO_ROOT / "config" / "modbus_map.yaml", encoder=lambda: belt.encoder_count(time.monotonic())
        )
        return cls(belt, world, renderer, cam, plc, calibration)


def demo_config(state_dir: Path, plc_port: int, log_level: str, locator: str | None = None) -> ApplianceConfig:
    overrides: dict[str, Any] = {
        "spool": {"directory": str(state_dir / "spool")},
        "calibration": {"file": str(state_dir / "calibration.yaml")},
        "encoder": {"modbus": {"port": plc_port}},
        "plc": {"modbus": {"port": plc_port}},
        "log_level": log_level,
    }
    if locator is not None:
        overrides["locator"] = {"backend": locator}
    return load_config(DEMO_CONFIG, overrides=overrides)


def _percentile(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 2) if values else None


def run_demo(
    targets: int = 50,
    seed: int = 1,
    state_dir: Path | None = None,
    quiet: bool = False,
    log_level: str = "WARNING",
    timeout_s: float | None = None,
    locator: str | None = None,
) -> dict[str, Any]:
    logging.getLogger().setLevel(log_level)
    tmp = None
    if state_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="gangue-demo-")
        state_dir = Path(tmp.name)
    state_dir.mkdir(parents=True, exist_ok=True)
    sorter = SimulatedSorter.build(seed, t0=time.monotonic())
    first_u = -RECOGNITION_OFFSET_MM - 150.0
    sim_targets = [sorter.world.add_group(first_u - i * GROUP_SPACING_MM, f"t{i:05d}") for i in range(targets)]
    # Building the rocks takes a while; the belt's clock starts once they lie ready, a moment ahead of
    # the service so that the first target finds the appliance warm.
    sorter.belt.t0 = time.monotonic() + 1.5
    sorter.plc.start()
    save_calibration(sorter.calibration, state_dir / "calibration.yaml")
    config = demo_config(state_dir, sorter.plc.port, log_level, locator)
    camera = SimCamera(config.camera, sorter.world, sorter.sorting_camera, sorter.renderer, seed=seed)
    recognition = SimRecognitionSystem(sorter.world, sorter.renderer, config.spool.directory, sim_targets, seed)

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

    service = Service(config, calibration=sorter.calibration, camera=camera)
    service.add_listener(on_event)
    t_start = time.monotonic()
    service.start()
    recognition.start()
    limit = timeout_s if timeout_s is not None else 60.0 + targets * 2.0
    try:
        while time.monotonic() - t_start < limit:
            with lock:
                if len(terminal) >= targets:
                    break
            time.sleep(0.05)
    finally:
        recognition.stop()
        service.stop(drain_timeout_s=5.0)
        sorter.plc.stop()
        bar.close()
    summary = summarise(targets, {k: v for k, v in events.items() if k in expected}, sorter, time.monotonic() - t_start)
    if tmp is not None:
        tmp.cleanup()
    return summary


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
    reasons = Counter(
        str(e.data.get("reason")) for evs in events.values() for e in evs if e.kind in ("not_found", "failed")
    )
    return {
        "targets": targets,
        "claimed": sum(1 for c in kinds.values() if c["claimed"]),
        "located": len(located),
        "not_found": sum(1 for c in kinds.values() if c["not_found"]),
        "failed_reasons": dict(reasons),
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
    }
