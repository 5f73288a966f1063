"""The appliance status word and latched fault bits the PLC reads (register map: appliance_status,
appliance_faults, plc_command), the error code (appliance_error) and the target counters (count_*),
computed from the service's observations.

Bit meanings come from the register map, for both links (the CAN heartbeat carries the same bits as
signals). ``FaultLatch`` implements the latching rule of the map:

- a fault bit is set as soon as its cause is seen: a *condition* that lasts (encoder link dead,
  camera failing, journal not writable, disk space low, a thread hung or dead) or an *event* (targets
  dropped, a locator failure, CAN bus errors, a spool write that failed);
- it stays set after the cause is gone, until a rising edge of ``plc_command.reset_faults``;
- the reset clears every bit whose condition is gone; a condition still present (or an event in the
  same update) keeps its bit set.

``LastError`` keeps the ``appliance_error`` code: the latest reason a target was refused, not found or
dropped, or the latest fault bit raised (``fault_<bit>``); the reset edge sets it to 0 (``none``), or to
the code of the first fault bit still latched. ``WIRE_COUNTERS`` are the ``Service.counters`` the map
may put on the wire as ``count_<name>`` registers.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass

from appliance.base.errors import ConfigError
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
    "protocol",
)
# Service.counters the register map may name as count_<name> (u32, wrapping); the map picks which.
WIRE_COUNTERS = (
    "claimed",
    "located",
    "not_found",
    "written",
    "acked",
    "dropped",
    "refused_overload",
    "refused_stale_encoder",
    "dropped_outbox_full",
    "dropped_too_old",
    "failed_camera",
    "failed_expired",
    "failed_bad_input",
    "failed_internal",
    "failed_duplicate_id",
    "not_found_far_from_prediction",
    "not_found_few_matches",
    "not_found_few_inliers",
    "not_found_empty_search_region",
    "not_found_occluded",
)
NOT_FOUND_CODE = "not_found"  # the code of a locator reason the map has no code of its own for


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


def wire_counters(rmap: RegisterMap) -> tuple[str, ...]:
    """The counters the map puts on the wire; ``ConfigError`` for a ``count_*`` the service does not keep."""
    for name in rmap.counters:
        if name not in WIRE_COUNTERS:
            raise ConfigError(
                rmap.file,
                f"registers.count_{name}",
                f"the service keeps no counter {name!r} (known: {', '.join(WIRE_COUNTERS)})",
            )
    return tuple(rmap.counters)


class ErrorCodes:
    """Names -> the codes of the map's ``appliance_error`` (none without that register)."""

    def __init__(self, rmap: RegisterMap) -> None:
        reg = rmap.error_register
        self.codes = {c.name: c.code for c in reg.codes} if reg is not None else {}

    def code(self, name: str) -> int | None:
        return self.codes.get(name)


class LastError:
    """The ``appliance_error`` word: the code of the latest reason seen (see the module docstring)."""

    def __init__(self, codes: ErrorCodes) -> None:
        self.codes = codes
        self.name = "none"
        self.code = codes.code("none") or 0

    def note(self, name: str, *, fallback: str | None = None) -> None:
        """A reason seen now; ``fallback``: the code to use when the map has none for ``name``."""
        code = self.codes.code(name)
        if code is None and fallback is not None:
            name, code = fallback, self.codes.code(fallback)
        if code is not None:
            self.name, self.code = name, code

    def update(self, raised: Iterable[str], reset_edge: bool, latched: Iterable[str]) -> int:
        """After the fault latch's update: faults ``raised`` now (bit order), the reset edge, the bits latched."""
        if reset_edge:
            self.name, self.code = "none", self.codes.code("none") or 0
            still = [b for b in FAULT_BITS if b in set(latched)]
            if still:
                self.note(f"fault_{still[0]}")
        for name in raised:
            self.note(f"fault_{name}")
        return self.code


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

    def raised(self, before: frozenset[str]) -> list[str]:
        """The bits latched now that were not in ``before``, in bit order."""
        return [b for b in FAULT_BITS if b in self.latched and b not in before]
