"""Helpers shared by the PLC link tests (Modbus, journal, CAN, mbpoll): settings, targets, recorder."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import pytest

from drivers.plc.base import DeliveryEvent, GraspTarget
from drivers.plc.modbus import ModbusPlcLink
from drivers.plc.settings import CanPlcSettings, ModbusPlcSettings, PlcSettings, WordOrder
from simulator.plc import SimulatedPlc
from simulator.robot import Receipt


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(pred: Callable[[], bool], timeout_s: float = 15.0) -> bool:  # generous: CI may be loaded
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


def modbus_settings(
    port: int, *, outbox_limit: int = 256, word_order: WordOrder = "ABCD", max_target_age_s: float = 30.0
) -> PlcSettings:
    mb = ModbusPlcSettings(
        port=port,
        timeout_s=0.3,
        retries=0,
        word_order=word_order,
        reconnect_delay_s=0.02,
        reconnect_delay_max_s=0.1,
        heartbeat_period_s=0.05,
        ack_poll_s=0.005,
    )
    return PlcSettings(outbox_limit=outbox_limit, max_target_age_s=max_target_age_s, modbus=mb)


def can_settings(channel: str, *, window: int = 4, ack_timeout_s: float = 0.1, **kw: Any) -> PlcSettings:
    cs = CanPlcSettings(
        interface="virtual",
        channel=channel,
        window=window,
        ack_timeout_s=ack_timeout_s,
        heartbeat_period_s=0.05,
        plc_timeout_s=0.3,
        reopen_delay_s=0.02,
        reopen_delay_max_s=0.1,
    )
    return PlcSettings(backend="can", can=cs, max_target_age_s=kw.pop("max_target_age_s", 30.0), **kw)


def make_target(i: int, *, captured_at: float | None = None) -> GraspTarget:
    """Distinct, mixed-sign values; ``encoder_count`` (crossing the 32-bit wrap) is the payload identity."""
    return GraspTarget(
        target_id=f"t{i:03d}",
        x_mm=round(-850.0 + 37.3 * i, 1),
        y_mm=round(412.7 - 19.9 * i, 1),
        angle_deg=round((11.37 * i) % 180 - 90, 2),
        length_mm=round(80.0 + 3.1 * i, 1),
        width_mm=round(40.0 + 1.7 * i, 1),
        class_code=1 + i % 2,
        encoder_count=(2**32 - 40 + 7 * i) % 2**32,
        captured_at=captured_at,
    )


class Recorder:
    """Delivery listener: every event, thread-safe."""

    def __init__(self) -> None:
        self.events: list[DeliveryEvent] = []
        self.lock = threading.Lock()

    def __call__(self, event: DeliveryEvent) -> None:
        with self.lock:
            self.events.append(event)

    def of(self, kind: str) -> list[DeliveryEvent]:
        with self.lock:
            return [e for e in self.events if e.kind == kind]

    def ids(self, kind: str) -> list[str]:
        return sorted(e.target.target_id for e in self.of(kind))


def assert_delivered_once(receipts: Sequence[Receipt], targets: Sequence[GraspTarget]) -> None:
    """Each target reached the robot exactly once (by seq and by payload), payload intact to the step."""
    seqs = [r.seq for r in receipts]
    assert len(seqs) == len(set(seqs)), f"a seq was received twice: {sorted(seqs)}"
    by_identity: dict[int, list[Receipt]] = {}
    for r in receipts:
        by_identity.setdefault(r.target.encoder_count, []).append(r)
    assert sorted(by_identity) == sorted(t.encoder_count for t in targets)
    for t in targets:
        (r,) = by_identity[t.encoder_count]
        d = r.target
        assert d.x_mm == pytest.approx(t.x_mm, abs=0.05 + 1e-9)
        assert d.y_mm == pytest.approx(t.y_mm, abs=0.05 + 1e-9)
        assert d.angle_deg == pytest.approx(t.angle_deg, abs=0.005 + 1e-9)
        assert d.length_mm == pytest.approx(t.length_mm, abs=0.05 + 1e-9)
        assert d.width_mm == pytest.approx(t.width_mm, abs=0.05 + 1e-9)
        assert d.class_code == t.class_code


def start_plc(cleanup: list[Any], **kw: Any) -> SimulatedPlc:
    """A simulated Modbus PLC on 127.0.0.1 (free port), stopped at the end of the test."""
    plc = SimulatedPlc(**kw)
    cleanup.append(plc)
    plc.start()
    return plc


def start_link(
    settings: PlcSettings, cleanup: list[Any], journal: Path | None = None
) -> tuple[ModbusPlcLink, Recorder]:
    """A started Modbus link with a ``Recorder`` listening, shut down at the end of the test."""
    link = ModbusPlcLink(settings, journal_path=journal)
    rec = Recorder()
    link.add_listener(rec)
    cleanup.append(link)
    link.start()
    return link, rec
