"""What both simulated robot PLCs (Modbus, CAN) share: the robot program's bookkeeping, its fault switches
and the lifecycle of the thread that serves the transport.

A simulated PLC latches each target it takes into a ``Receipt`` and remembers, in its retentive memory,
the seqs it consumed: a target offered again with such a seq is counted (``redelivered``: acknowledged
again, never received twice). Tests and the demo read these to prove "nothing lost, nothing twice".
With ``record_offers`` on, it also keeps every offer it saw (``offers``), before any de-duplication:
resends included, so a test can tell a resend the robot only re-acknowledged from a target taken twice.
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import ClassVar, Self

from drivers.plc.register_map import DecodedTarget, SlotState
from simulator import sim_cpu


@dataclass(frozen=True)
class Offer:
    """One target the robot saw offered (a Modbus slot showing valid with an unacknowledged seq, a committed
    CAN target), resends included; ``taken``: True a receipt, False a consumed seq re-acknowledged, None
    incomplete (``target`` None)."""

    seq: int
    slot: int
    target: DecodedTarget | None
    host_time: float
    taken: bool | None


@dataclass(frozen=True)
class Receipt:
    """One target the simulated robot latched (``slot`` 0 on CAN)."""

    seq: int
    slot: int
    target: DecodedTarget
    host_time: float


class SimulatedRobot(ABC):
    """Receipts and counters under one lock, the robot's fault switches, and one serving thread.

    Faults both transports take: ``ack_enabled = False`` (the robot takes no targets), ``ack_delay_s``
    (slow robot) and ``restart()`` (a power cycle: volatile state lost, retentive memory kept).
    A transport implements ``_thread_main`` (serve until ``_stopping`` is set, ``_ready`` set once serving)
    and the retentive memory (``_seen``, ``_retain``).
    """

    thread_name: ClassVar[str]
    title: ClassVar[str]  # names the PLC in errors
    start_timeout_s: ClassVar[float]
    stop_timeout_s: ClassVar[float]

    def __init__(self, *, encoder: Callable[[], int] | None, ack_delay_s: float, heartbeat_period_s: float) -> None:
        self.encoder = encoder
        self.ack_enabled = True
        self.ack_delay_s = ack_delay_s
        self.heartbeat_period_s = heartbeat_period_s
        self._lock = threading.Lock()
        self._receipts: list[Receipt] = []
        self.record_offers = False  # off by default: a soak would keep every offer for its whole run
        self._offers: list[Offer] = []
        self._redelivered = 0
        self._incomplete = 0
        self._restarts = 0
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._ready = threading.Event()
        self._start_error: BaseException | None = None  # set by _thread_main when it fails before serving

    # ------------------------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Start serving (returns once the server or bus is open). No-op when already running."""
        if self._thread is not None:
            return
        self._stopping.clear()
        self._ready.clear()
        self._start_error = None
        thread = sim_cpu.thread(self._thread_main, self.thread_name)
        self._thread = thread
        thread.start()
        if not self._ready.wait(self.start_timeout_s):
            raise RuntimeError(f"{self.title} did not start within {self.start_timeout_s:g} s")
        if self._start_error is not None:
            thread.join(5)
            self._thread = None
            raise RuntimeError(self._start_failure()) from self._start_error

    def stop(self) -> None:
        """Close the server or bus and every connection. Safe to call twice."""
        thread = self._thread
        if thread is None:
            return
        self._stopping.set()
        self._halt()
        thread.join(self.stop_timeout_s)
        self._thread = None

    def restart(self, down_s: float = 0.0) -> None:
        """Power cycle: volatile state lost, retentive memory of consumed seqs kept; silent for ``down_s``."""
        self.stop()
        with self._lock:
            self._restarts += 1
        if down_s:
            time.sleep(down_s)
        self.start()

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    @abstractmethod
    def _thread_main(self) -> None:
        """Serve the transport until ``_stopping`` is set; set ``_ready`` once serving (or failed)."""

    def _halt(self) -> None:
        """Wake the serving thread so that it sees ``_stopping`` (a transport waiting on more than that)."""
        return None

    def _start_failure(self) -> str:
        return f"{self.title} could not start"

    # --------------------------------------------------------------------------- robot program

    @abstractmethod
    def _seen(self, slot: int, seq: int) -> bool:
        """Whether the retentive memory holds ``seq`` as consumed (on ``slot``). Called under the lock."""

    @abstractmethod
    def _retain(self, slot: int, seq: int) -> None:
        """Remember ``seq`` as consumed (on ``slot``). Called under the lock."""

    def _latch(self, slot: int, seq: int, target: DecodedTarget | None, now: float) -> bool | None:
        """The robot offered a target: True when it takes it (a receipt), False for a seq it consumed before
        (counted in ``redelivered``), None when the target came incomplete (``target`` None, counted)."""
        with self._lock:
            taken: bool | None
            if self._seen(slot, seq):
                self._redelivered += 1
                taken = False
            elif target is None:
                self._incomplete += 1
                taken = None
            else:
                self._retain(slot, seq)
                self._receipts.append(Receipt(seq, slot, target, now))
                taken = True
            if self.record_offers:
                self._offers.append(Offer(seq, slot, target, now, taken))
            return taken

    # ----------------------------------------------------------------------------- observation

    @property
    def running(self) -> bool:
        return self._thread is not None

    @property
    def receipts(self) -> list[Receipt]:
        """Copy of every target received so far, in the order the robot latched them."""
        with self._lock:
            return list(self._receipts)

    def take_receipts(self) -> list[Receipt]:
        """The targets received since the last call, handed over and forgotten (long soaks: the list
        would otherwise grow for ever)."""
        with self._lock:
            out, self._receipts = self._receipts, []
        return out

    @property
    def offers(self) -> list[Offer]:
        """Copy of every offer seen while ``record_offers`` is on, in order, resends included."""
        with self._lock:
            return list(self._offers)

    @property
    def redelivered(self) -> int:
        """Targets offered again after they were consumed (re-acknowledged, not received again)."""
        with self._lock:
            return self._redelivered

    @property
    def incomplete(self) -> int:
        """Targets committed with parts missing (on CAN, where a target comes in several frames)."""
        with self._lock:
            return self._incomplete

    @property
    def restarts(self) -> int:
        with self._lock:
            return self._restarts


class MailboxRobot(SimulatedRobot):
    """The robot program of the Modbus mailbox, whichever side hosts the registers (``simulator.plc``: the PLC
    as server; ``simulator.robot_client``: the PLC as client of the appliance's server).

    Each slot with valid == 1 and seq != ack is latched into ``receipts`` and acknowledged (ack = seq) after
    ``ack_delay_s``; the last seq consumed per slot is retentive (survives ``restart()``), so a slot rewritten
    with it is only acknowledged again (``redelivered``), never received twice."""

    def __init__(self, *, encoder: Callable[[], int] | None, ack_delay_s: float, heartbeat_period_s: float) -> None:
        super().__init__(encoder=encoder, ack_delay_s=ack_delay_s, heartbeat_period_s=heartbeat_period_s)
        self._consumed: dict[int, int] = {}  # slot -> last seq consumed (retentive: survives restart())

    def _serve_slot(self, slot: int, st: SlotState, pending: dict[int, tuple[int, float]], now: float) -> int | None:
        """The robot program for one slot; returns the seq to acknowledge now, if any. ``pending``: slot -> (seq,
        ack due), the program's volatile memory."""
        if not self.ack_enabled:
            return None
        if not st.valid or st.seq == 0 or st.seq == st.ack:
            pending.pop(slot, None)
            return None
        if slot not in pending or pending[slot][0] != st.seq:  # else latched, awaiting the robot's reaction time
            self._latch(slot, st.seq, st.target, now)
            pending[slot] = (st.seq, now + self.ack_delay_s)
        seq, due = pending[slot]
        if now < due:
            return None
        del pending[slot]
        return seq

    def _seen(self, slot: int, seq: int) -> bool:
        return self._consumed.get(slot) == seq

    def _retain(self, slot: int, seq: int) -> None:
        self._consumed[slot] = seq
