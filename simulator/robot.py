"""What both simulated robot PLCs (Modbus, CAN) share: the receipts, the counters, the lifecycle.

A simulated PLC latches each target it takes into a ``Receipt`` and counts, in its retentive
memory, the targets it was offered again (``redelivered``: acknowledged again, never received
twice). Tests and the demo read these to prove "nothing lost, nothing twice".
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass
from types import TracebackType
from typing import Self

from drivers.plc.register_map import DecodedTarget


@dataclass(frozen=True)
class Receipt:
    """One target the simulated robot latched (``slot`` 0 on CAN)."""

    seq: int
    slot: int
    target: DecodedTarget
    host_time: float


class SimulatedRobot(ABC):
    """Receipts and counters under one lock; ``start``/``stop`` by the transport, ``restart`` counted."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._receipts: list[Receipt] = []
        self._redelivered = 0
        self._restarts = 0

    @abstractmethod
    def start(self) -> None: ...

    @abstractmethod
    def stop(self) -> None:
        """Close the server or bus. Safe to call twice."""

    def _count_restart(self) -> None:
        with self._lock:
            self._restarts += 1

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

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
    def redelivered(self) -> int:
        """Targets offered again after they were consumed (re-acknowledged, not received again)."""
        with self._lock:
            return self._redelivered

    @property
    def restarts(self) -> int:
        with self._lock:
            return self._restarts
