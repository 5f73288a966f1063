"""PLC link base class.

A link owns an outbox of grasp targets. ``submit`` never blocks the vision pipeline: it queues the
target, and the link's own thread writes it into a free mailbox slot (payload first, data-valid
last), waits for the PLC to acknowledge its sequence number, and only then reuses the slot. While
the PLC is unreachable targets stay queued; when the outbox is full the oldest is dropped and
counted (never silently).
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from appliance.config import PlcSettings
from drivers.registry import BackendRegistry


@dataclass(frozen=True)
class GraspTarget:
    """What the robot needs to pick one rock. Belt frame of the sorting camera, millimetres.

    ``encoder_count`` is the raw counter value at the sorting image capture: the robot tracks the
    target from there with its own encoder reading.
    """

    target_id: str
    x_mm: float
    y_mm: float
    angle_deg: float
    length_mm: float
    width_mm: float
    class_code: int
    encoder_count: int


@dataclass(frozen=True)
class DeliveryEvent:
    """``kind``: written (data-valid set), acked (PLC acknowledged), dropped (outbox overflow)."""

    kind: Literal["written", "acked", "dropped"]
    target: GraspTarget
    seq: int
    host_time: float


@dataclass(frozen=True)
class PlcLinkStats:
    connected: bool
    queued: int
    in_flight: int
    written: int
    acked: int
    dropped: int
    reconnects: int


EventCallback = Callable[[DeliveryEvent], None]


class PlcLink(ABC):
    backend_name = "abstract"

    def __init__(self, settings: PlcSettings) -> None:
        self.settings = settings
        self._callbacks: list[EventCallback] = []
        self._closed = False
        self._close_lock = threading.Lock()

    def add_listener(self, callback: EventCallback) -> None:
        """Called from the link thread on every delivery event; keep it short."""
        self._callbacks.append(callback)

    def _emit(self, event: DeliveryEvent) -> None:
        for cb in self._callbacks:
            cb(event)

    @abstractmethod
    def start(self) -> None:
        """Start the link thread; connecting happens there (an unreachable PLC does not raise here)."""

    @abstractmethod
    def submit(self, target: GraspTarget) -> None:
        """Queue a target for delivery. Never blocks on the network."""

    @abstractmethod
    def stats(self) -> PlcLinkStats: ...

    @abstractmethod
    def wait_idle(self, timeout_s: float) -> bool:
        """True once the outbox is empty and every written target is acknowledged."""

    def shutdown(self) -> None:
        """Stop the link thread and close the connection. Safe to call twice."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self._shutdown()

    @abstractmethod
    def _shutdown(self) -> None: ...


registry: BackendRegistry[PlcLink] = BackendRegistry("plc", {"modbus": "drivers.plc.modbus:ModbusPlcLink"})


def open_plc_link(settings: PlcSettings) -> PlcLink:
    return registry.load(settings.backend)(settings)
