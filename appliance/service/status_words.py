"""The appliance status word and latched fault bits the PLC reads (register map: appliance_status,
appliance_faults, plc_command), computed from the service's observations.

Bit meanings come from the register map, for both links (the CAN heartbeat carries the same bits as
signals). ``FaultLatch`` implements the latching rule of the map:

- a fault bit is set as soon as its cause is seen: a *condition* that lasts (encoder link dead,
  camera failing, journal not writable, disk space low, a thread hung or dead) or an *event* (targets
  dropped, a locator failure, CAN bus errors, a spool write that failed);
- it stays set after the cause is gone, until a rising edge of ``plc_command.reset_faults``;
- the reset clears every bit whose condition is gone; a condition still present (or an event in the
  same update) keeps its bit set.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass

from drivers.plc.register_map import RegisterDef, RegisterMap

log = logging.getLogger("appliance.service.status_words")

STATUS_BITS = ("running", "ready", "encoder_ok", "camera_ok", "fault", "belt_moving", "delivery_held", "overload")
FAULT_BITS = (
    "config",
    "camera",
    "encoder",
    "locator",
    "targets_dropped",
    "spool",
    "journal",
    "can_bus",
    "disk",
    "stalled",
)


def _masks(reg: RegisterDef) -> dict[str, int]:
    return {b.name: 1 << b.bit for b in reg.bits}


@dataclass(frozen=True)
class StatusWords:
    status: int
    faults: int
    status_bits: frozenset[str]
    fault_bits: frozenset[str]


class StatusBits:
    """Names <-> words, with the bit positions of the register map (names the map lacks read as 0)."""

    def __init__(self, rmap: RegisterMap) -> None:
        self.status = _masks(rmap.register("appliance_status"))
        self.faults = _masks(rmap.register("appliance_faults"))
        self.command = _masks(rmap.register("plc_command"))

    def words(self, status: Iterable[str], faults: Iterable[str]) -> StatusWords:
        s, f = frozenset(status), frozenset(faults)
        return StatusWords(
            status=sum(self.status.get(n, 0) for n in s),
            faults=sum(self.faults.get(n, 0) for n in f),
            status_bits=s,
            fault_bits=f,
        )

    def command_bit(self, command: int | None, name: str) -> bool:
        return command is not None and bool(command & self.command.get(name, 0))

    @staticmethod
    def names(word: int, masks: dict[str, int]) -> frozenset[str]:
        return frozenset(n for n, m in masks.items() if word & m)


class FaultLatch:
    def __init__(self) -> None:
        self.latched: set[str] = set()

    def update(self, conditions: Iterable[str], events: Iterable[str], reset_edge: bool) -> frozenset[str]:
        active, new = set(conditions), set(events)
        for name in sorted((active | new) - self.latched):
            log.error("fault %s raised", name)
        if reset_edge:
            cleared = self.latched - active - new
            self.latched = set()
            log.info("faults reset by the PLC: cleared %s, still active %s", sorted(cleared) or "none",
                     sorted(active | new) or "none")  # fmt: skip
        self.latched |= active | new
        return frozenset(self.latched)
