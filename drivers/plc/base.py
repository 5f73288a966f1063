"""PLC link base class.

A link owns an outbox of grasp targets. ``submit`` never blocks the vision pipeline: it queues the
target, and the link's own thread writes it into a free mailbox slot (payload first, data-valid
last), waits for the PLC to acknowledge its sequence number, and only then reuses the slot. While
the PLC is unreachable targets stay queued; when the outbox is full the oldest is dropped and
counted (never silently), and so is a queued target older than ``max_target_age_s`` (it has passed
the robot). With a journal (``drivers.plc.journal``) every target not yet acknowledged survives an
appliance restart and is replayed with its sequence number.

Status words: ``set_status`` takes the ``appliance_status`` / ``appliance_faults`` words,
``set_counters`` the ``appliance_error`` code and the target counters, and ``plc_command`` returns the
PLC's command word, all with the meanings of the register map (``config/modbus_map.yaml``) whatever the
transport. A link that hears the PLC's ``protocol_version`` writes no target while it differs from the
map's version (``PlcLinkStats.protocol_mismatch``).
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from appliance.base.registry import BackendRegistry
from drivers.plc.settings import PlcSettings

if TYPE_CHECKING:
    from drivers.plc.modbus_transport import ModbusTransport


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
    # Wall-clock time (time.time(), comparable across restarts) of the sorting image; None: unknown,
    # the target never ages out of the outbox.
    captured_at: float | None = None


DropReason = Literal["", "outbox_full", "too_old"]


@dataclass(frozen=True)
class DeliveryEvent:
    """``kind``: written (data-valid set), acked (PLC acknowledged), dropped (see ``reason``).

    ``replayed``: the target came from the journal of an earlier run of the appliance.
    """

    kind: Literal["written", "acked", "dropped"]
    target: GraspTarget
    seq: int
    host_time: float
    reason: DropReason = ""
    replayed: bool = False


@dataclass(frozen=True)
class PlcLinkStats:
    connected: bool
    queued: int
    in_flight: int
    written: int
    acked: int
    dropped: int
    reconnects: int
    expired: int = 0  # of ``dropped``: too old (passed the robot) rather than outbox overflow
    held: bool = False  # delivery held: the PLC's enable bit is 0
    duplicates_ignored: int = 0  # submits of a target id already queued or delivered
    replayed: int = 0  # targets taken over from the journal of an earlier run
    journal_ok: bool = True  # False: journal could not be opened, or its last write failed
    journal_errors: int = 0  # journal writes that failed + corrupt lines found at start
    bus_errors: int = 0  # CAN error frames and bus-off events (CAN links only)
    malformed: int = 0  # frames / answers that could not be decoded (counted, logged, ignored)
    protocol_version: int | None = None  # the PLC's protocol_version as last heard; None before
    protocol_mismatch: bool = False  # it differs from the map's version while the PLC is there: nothing is written


EventCallback = Callable[[DeliveryEvent], None]


class PlcLink(ABC):
    backend_name = "abstract"

    def __init__(self, settings: PlcSettings, *, journal_path: Path | None = None) -> None:
        self.settings = settings
        self.journal_path = journal_path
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
    def submit(self, target: GraspTarget, *, recovered: bool = False) -> bool:
        """Queue a target for delivery. Never blocks on the network.

        False (logged, counted) when a target of that id is already queued or in flight, or, with
        ``recovered`` (the spool handed the pair back after a crash), when the journal shows it was
        delivered or dropped within the last hour: its grasp had reached the link before the crash.
        """

    @abstractmethod
    def stats(self) -> PlcLinkStats: ...

    @abstractmethod
    def wait_idle(self, timeout_s: float) -> bool:
        """True once the outbox is empty and every written target is acknowledged."""

    @abstractmethod
    def set_status(self, status: int, faults: int) -> None:
        """``appliance_status`` and ``appliance_faults`` words (register-map bits), sent with the heartbeat."""

    def set_counters(self, error_code: int, counters: Mapping[str, int]) -> None:
        """The ``appliance_error`` code and the target counters (``Service.counters`` names, the map's
        ``count_<name>`` registers), sent with the heartbeat where the transport carries them."""
        return None

    @property
    @abstractmethod
    def plc_command(self) -> int | None:
        """The PLC's command word (register-map bits of ``plc_command``); None until first heard."""

    def thread_age_s(self, now: float | None = None) -> float | None:
        """Seconds since the link's own thread last came round its loop, ``math.inf`` once it has died,
        None when there is no thread to watch (not started, shut down, or a link without one)."""
        return None

    def shutdown(self) -> None:
        """Stop the link thread and close the connection. Safe to call twice."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self._shutdown()

    @abstractmethod
    def _shutdown(self) -> None: ...


registry: BackendRegistry[PlcLink] = BackendRegistry(
    "plc", {"modbus": "drivers.plc.modbus:ModbusPlcLink", "can": "drivers.plc.can:CanPlcLink"}
)
# Where the Modbus link's registers live (plc.modbus.role): the PLC's server, or the appliance's own.
transports: BackendRegistry[ModbusTransport] = BackendRegistry(
    "plc.modbus.role",
    {
        "client": "drivers.plc.modbus_transport:ModbusClientTransport",
        "server": "drivers.plc.modbus_server:ModbusServerTransport",
    },
)


def open_plc_link(settings: PlcSettings, *, journal_path: Path | None = None) -> PlcLink:
    """The link named by ``settings.backend``; ``journal_path``: where it journals (None: no journal)."""
    return registry.load(settings.backend)(settings, journal_path=journal_path)
