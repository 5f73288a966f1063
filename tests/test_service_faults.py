"""The service's status word and latched fault bits, its error code and target counters (written through the
PLC link), and the demo with
every fault injected: the real service against the simulated sorter, lost = 0 and duplicated = 0."""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from plc_support import make_target

from appliance.config import config_from_dict
from appliance.service.pipeline import Service
from appliance.service.status_words import FaultLatch
from appliance.spool import RecognitionTarget
from calibration.model import SortingCalibration
from drivers.encoder.base import EncoderSample
from drivers.plc.base import DeliveryEvent, GraspTarget, PlcLink, PlcLinkStats
from drivers.plc.register_map import load_register_map
from drivers.plc.settings import PlcSettings
from simulator.demo import FAULTS, parse_faults, run_demo

RMAP = load_register_map()
STATUS = {b.name: 1 << b.bit for b in RMAP.register("appliance_status").bits}
FAULT = {b.name: 1 << b.bit for b in RMAP.register("appliance_faults").bits}
CMD = {b.name: 1 << b.bit for b in RMAP.register("plc_command").bits}
ERR = {c.name: c.code for c in RMAP.register("appliance_error").codes}


class FakeLink(PlcLink):
    """A PLC link whose stats and command word the test sets, recording set_status calls."""

    backend_name = "fake"

    def __init__(self) -> None:
        super().__init__(PlcSettings())
        self.st = PlcLinkStats(connected=True, queued=0, in_flight=0, written=0, acked=0, dropped=0, reconnects=0)
        self.command: int | None = CMD["enable"]
        self.writes: list[tuple[int, int]] = []
        self.reports: list[tuple[int, dict[str, int]]] = []

    def start(self) -> None:
        pass

    def submit(self, target: GraspTarget, *, recovered: bool = False) -> bool:
        return True

    def stats(self) -> PlcLinkStats:
        return self.st

    def wait_idle(self, timeout_s: float) -> bool:
        return True

    def set_status(self, status: int, faults: int) -> None:
        self.writes.append((status, faults))

    def set_counters(self, error_code: int, counters: Mapping[str, int]) -> None:
        self.reports.append((error_code, dict(counters)))

    @property
    def plc_command(self) -> int | None:
        return self.command

    def _shutdown(self) -> None:
        pass


def make_service(tmp_path: Path, link: FakeLink) -> Service:
    config = config_from_dict(
        {
            "spool": {"directory": str(tmp_path / "spool")},
            "calibration": {"file": str(tmp_path / "unused.yaml")},
            "state_dir": str(tmp_path / "state"),
            "locator": {"backend": "classical"},
        },
        file="test",
    )
    cal = SortingCalibration(image_size=(640, 480), homography=np.eye(3), counts_per_mm=20.0, recognition_offset_mm=0)
    return Service(config, calibration=cal, plc=link)


def feed(service: Service, now: float, counts_per_s: float) -> None:
    """Fresh encoder samples over the last 0.5 s at the given speed (0: a stopped belt)."""
    base = 1_000_000 + int(now * 1000)
    for k in range(50, -1, -1):
        t = now - k * 0.01
        service.track.add(EncoderSample(t, int(base + counts_per_s * (t - now)) % 2**32))


def bits(word: int, table: dict[str, int]) -> set[str]:
    return {n for n, m in table.items() if word & m}


def test_status_and_fault_bits_from_belt_link_and_events(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)
    link = FakeLink()
    svc = make_service(tmp_path, link)
    now = time.monotonic()
    svc._started_at = now - 10  # started a while ago, never an encoder sample: the link is dead

    w = svc.update_status(now)
    assert link.writes[-1] == (w.status, w.faults)
    assert bits(w.faults, FAULT) == {"encoder"}
    assert bits(w.status, STATUS) == {"running", "camera_ok", "fault"}  # not ready: never started

    feed(svc, now, 8000.0)  # 400 mm/s
    w = svc.update_status(now)
    assert {"encoder_ok", "belt_moving"} <= bits(w.status, STATUS)
    assert bits(w.faults, FAULT) == {"encoder"}  # latched after the cause went away
    link.command = CMD["enable"] | CMD["reset_faults"]  # rising edge
    w = svc.update_status(now)
    assert w.faults == 0 and "fault" not in bits(w.status, STATUS)
    assert "faults reset by the PLC" in caplog.text
    w = svc.update_status(now)  # reset still high: no new edge, nothing to clear anyway
    link.command = CMD["enable"]

    now += 1.0
    feed(svc, now, 0.0)  # fresh samples, same count: a stopped belt, not a dead link
    w = svc.update_status(now)
    assert svc.belt_state == "stopped"
    assert "encoder_ok" in bits(w.status, STATUS) and "belt_moving" not in bits(w.status, STATUS)
    assert w.faults == 0
    assert "belt stopped" in caplog.text

    w = svc.update_status(now + 2.0)  # no sample for 2 s: stale
    assert svc.belt_state == "stale"
    assert "encoder_ok" not in bits(w.status, STATUS) and bits(w.faults, FAULT) == {"encoder"}
    assert "encoder link dead" in caplog.text

    t: GraspTarget = make_target(1)
    svc._on_delivery(DeliveryEvent("dropped", t, 0, now, reason="too_old"))
    link.st = PlcLinkStats(
        connected=True, queued=3, in_flight=0, written=0, acked=0, dropped=1, reconnects=0, held=True, bus_errors=2
    )
    w = svc.update_status(now + 2.0)
    assert bits(w.faults, FAULT) == {"encoder", "targets_dropped", "can_bus"}
    assert "delivery_held" in bits(w.status, STATUS)
    assert svc.counters["dropped_too_old"] == 1
    assert "delivery held" in caplog.text

    feed(svc, now + 3.0, 8000.0)  # the encoder is back, the drop and the bus errors are history
    link.command = CMD["enable"] | CMD["reset_faults"]
    w = svc.update_status(now + 3.0)
    assert w.faults == 0


def test_error_code_counters_and_the_protocol_fault(tmp_path: Path) -> None:
    link = FakeLink()
    svc = make_service(tmp_path, link)
    now = time.monotonic()
    feed(svc, now, 8000.0)
    svc.update_status(now)
    assert link.reports[-1] == (ERR["none"], {name: 0 for name in RMAP.counters})
    for i in range(3):
        svc._emit("claimed", f"t{i}")
    svc._emit("located", "t0")
    svc._emit("not_found", "t1", reason="far_from_prediction", inliers=12)
    svc._emit("failed", "t2", reason="camera: grab timed out")
    svc.update_status(now)
    code, counters = link.reports[-1]
    assert code == ERR["camera"]  # the latest reason
    assert (counters["claimed"], counters["located"], counters["not_found"]) == (3, 1, 1)
    assert (counters["not_found_far_from_prediction"], counters["failed_camera"]) == (1, 1)
    svc._emit("not_found", "t3", reason="outside_view", inliers=30)  # no code of its own in the map
    svc.update_status(now)
    assert link.reports[-1][0] == ERR["not_found"]
    svc._on_delivery(DeliveryEvent("dropped", make_target(4), 0, now, reason="outbox_full"))
    svc.update_status(now)
    assert link.reports[-1][0] == ERR["fault_targets_dropped"]  # the fault bit it raised comes after the reason

    link.st = replace(link.st, protocol_version=1, protocol_mismatch=True)
    w = svc.update_status(now)
    assert "protocol" in bits(w.faults, FAULT)
    assert link.reports[-1][0] == ERR["fault_protocol"]
    svc._ready = True  # as after start: degraded() names what is wrong
    assert any(f"PLC holds protocol_version 1, the register map is version {RMAP.version}" in d for d in svc.degraded())
    link.command = CMD["enable"] | CMD["reset_faults"]  # still mismatched: the reset leaves its code
    w = svc.update_status(now)
    assert bits(w.faults, FAULT) == {"protocol"} and link.reports[-1][0] == ERR["fault_protocol"]
    link.command = CMD["enable"]
    link.st = replace(link.st, protocol_version=RMAP.version, protocol_mismatch=False)
    svc.update_status(now)
    link.command = CMD["enable"] | CMD["reset_faults"]
    w = svc.update_status(now)
    assert w.faults == 0 and link.reports[-1][0] == ERR["none"]
    assert svc.health()[1]["error"] == {"code": 0, "name": "none"}


def test_fault_latch_keeps_what_is_still_active() -> None:
    latch = FaultLatch()
    assert latch.update({"camera"}, {"targets_dropped"}, False) == {"camera", "targets_dropped"}
    assert latch.update(set(), set(), False) == {"camera", "targets_dropped"}
    assert latch.update({"camera"}, set(), True) == {"camera"}  # the cause is still there
    assert latch.update(set(), {"locator"}, True) == {"locator"}  # a new event in the same update stays
    assert latch.update(set(), set(), True) == set()


def test_fault_names_are_checked() -> None:
    assert parse_faults("all") == list(FAULTS)
    assert parse_faults("plc-restart, slow-ack") == ["plc-restart", "slow-ack"]
    assert parse_faults(None) == []
    with pytest.raises(Exception, match="unknown fault 'melt'"):
        parse_faults("plc-drop,melt")


@pytest.mark.slow
def test_demo_with_every_fault_loses_and_duplicates_nothing(tmp_path: Path) -> None:
    # appliance-restart in the middle, while targets are claimed, located and in flight.
    order = "plc-drop,plc-restart,appliance-restart,no-ack-burst,plc-refuse,slow-ack"
    summary: dict[str, Any] = run_demo(
        targets=16, seed=4, state_dir=tmp_path, quiet=True, locator="classical", faults=order, fault_interval_s=0.5
    )
    assert summary["lost"] == 0, summary
    assert summary["duplicated"] == 0, summary
    assert summary["located"] >= 8, summary  # restarts cost targets that passed the camera meanwhile
    assert summary["acked"] == summary["located"] == summary["received_by_plc"]
    assert set(summary["faults_injected"]) == set(order.split(",")), summary["faults_injected"]
    assert {"running", "ready", "encoder_ok", "camera_ok", "belt_moving", "fault"} <= set(summary["status_bits_seen"])
    assert {"encoder", "journal"} <= set(summary["fault_bits_seen"])  # encoder: plc-refuse; journal: torn line
    assert summary["fault_bits_after_reset"] == []
    journal = tmp_path / "state" / "plc-modbus-journal.jsonl"
    assert journal.exists()


def test_recognition_features_are_prepared_for_the_scale_at_the_trigger_line(tmp_path: Path) -> None:
    """The prepare thread has no capture count yet: it asks for the scale hint where the target will be
    captured, its predicted centre on the trigger line, which is what locating at that count uses."""
    config = config_from_dict(
        {
            "spool": {"directory": str(tmp_path / "spool")},
            "calibration": {"file": str(tmp_path / "unused.yaml")},
            "state_dir": str(tmp_path / "state"),
            "locator": {"backend": "classical"},
            "tracking": {"trigger_line_mm": 120.0},
        },
        file="test",
    )
    # A tilted camera: the belt's scale in the image changes along the belt, so the position matters.
    tilt = np.array([[0.5, 0.0, -160.0], [0.0, 0.5, -120.0], [0.0004, 0.0, 1.0]])
    cal = SortingCalibration(
        image_size=(640, 480),
        homography=tilt,
        counts_per_mm=20.0,
        recognition_offset_mm=1500.0,
        recognition_mm_per_px=0.8,
    )
    svc = Service(config, calibration=cal, plc=FakeLink())
    target = RecognitionTarget("r1", "gangue", 1, 5000, (900.0, 35.0), np.zeros((4, 2)), np.zeros((8, 8, 3)), 0.0)
    svc.track.add(EncoderSample(time.monotonic(), 4000))
    tracked = svc.tracker.add(target, time.monotonic())
    at_trigger = tracked.recognition_count + (120.0 - (900.0 - 1500.0)) * 20.0
    assert svc.tracker.predicted_xy(tracked, at_trigger) == pytest.approx((120.0, 35.0))
    hint = svc.capture_scale_hint(tracked)
    assert hint == pytest.approx(svc.scale_hint(tracked, at_trigger))
    assert hint == pytest.approx(0.8 / svc.geometry.mm_per_px_at((120.0, 35.0)))
    assert abs(hint - svc.scale_hint(tracked, at_trigger - 20.0 * 200)) > 0.01  # 200 mm earlier: another scale
