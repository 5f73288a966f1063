"""CAN PLC link (python-can): grasp targets as the frames of ``config/gangue.dbc``, via cantools.

The same delivery guarantees as the Modbus mailbox, with frames instead of registers:

- Each target gets a seq for life and goes out as GRASP_POSITION, GRASP_SHAPE, then GRASP_COMMIT
  (data-valid last). Up to ``plc.can.window`` targets are in flight at once (the slots of CAN).
- The PLC answers GRASP_ACK(seq, result). ACCEPTED or DUPLICATE (consumed before: it only re-acks)
  completes the target; INCOMPLETE, or no answer within ``ack_timeout_s``, sends all three frames
  again with the SAME seq, as often as needed: a PLC that remembers the seqs it consumed never
  takes a target twice.
- Nothing is sent before the PLC is heard (PLC_HEARTBEAT within ``plc_timeout_s``): its
  ``last_seq`` seeds the numbering when there is no journal, its ``enable`` bit 0 holds delivery.
  When the PLC comes back after a silence every target in flight is sent again (same seq).
- The outbox (bounded, age-limited, de-duplicated) and the journal are those of the Modbus link
  (``drivers.plc.outbox``): after an appliance restart the journalled targets are resent with their
  seq; the PLC answers DUPLICATE for the ones it had taken.
- APPLIANCE_HEARTBEAT every ``heartbeat_period_s`` carries the status and fault bits and the error
  code (``set_counters``; the counters have no frame on CAN).
- PLC_HEARTBEAT's ``protocol_version`` must hold the register map's version: while it differs no target
  is sent (``drivers.plc.delivery.ProtocolCheck``: logged with both versions, the ``protocol`` fault);
  when it agrees again every target in flight is sent again (same seq).

Bus health: error frames are counted, logged (rate-limited) and raise the ``can_bus`` fault bit in
the service; a bus-off error frame, or a send that fails, closes the bus and re-opens it with
exponential backoff (``reopen_delay_s`` .. ``reopen_delay_max_s``), after which the targets in
flight are sent again. A frame with a known identifier that does not decode (wrong length, value
out of range, unknown ack result) is counted in ``malformed``, logged, and ignored; identifiers the
DBC does not know are other traffic and ignored.

One thread owns the bus (receive and send), so no python-can object is shared between threads.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from appliance.base.backoff import Backoff
from appliance.base.errors import BackendUnavailableError
from drivers.plc.base import DeliveryEvent, GraspTarget, PlcLinkStats
from drivers.plc.dbc import (
    CAN_ERR_BUSOFF,
    GangueDbc,
    GraspAck,
    MalformedFrameError,
    PlcHeartbeat,
    load_dbc,
)
from drivers.plc.delivery import DeliveryLink, ProtocolCheck, next_seq
from drivers.plc.outbox import OutboxEntry, Replay
from drivers.plc.settings import CanBusSettings, PlcSettings

log = logging.getLogger("drivers.plc.can")

BusFactory = Callable[[CanBusSettings], Any]

_ERROR_CLASSES = {
    0x001: "tx_timeout",
    0x002: "lost_arbitration",
    0x004: "controller",
    0x008: "protocol_violation",
    0x010: "transceiver",
    0x020: "no_ack",
    0x040: "bus_off",
    0x080: "bus_error",
    0x100: "restarted",
}
_RECEIVED = frozenset({"PLC_HEARTBEAT", "GRASP_ACK"})  # the frames this link decodes
_RECV_SLICE_S = 0.005  # longest receive wait: bounds the latency from submit() to the first frame


def open_bus(settings: CanBusSettings) -> Any:
    """A python-can bus for ``settings`` (interface, channel, bit rate if non-zero)."""
    kwargs: dict[str, Any] = {"interface": settings.interface, "channel": settings.channel}
    if settings.bitrate:
        kwargs["bitrate"] = settings.bitrate
    return can.Bus(**kwargs)


def shutdown_bus(bus: Any, logger: logging.Logger) -> None:
    """Shut a python-can bus down (None: nothing to do); a broken bus may fail to close, it is dropped either way."""
    if bus is not None:
        try:
            bus.shutdown()
        except Exception as exc:
            logger.debug("closing the CAN bus failed: %s", exc)


def check_interface(settings: CanBusSettings, backend: str) -> None:
    """Refuse an interface name python-can does not know (a configuration error, not a bus fault)."""
    valid = sorted(can.interfaces.VALID_INTERFACES)
    if settings.interface not in valid:
        raise BackendUnavailableError(
            f"python-can has no interface {settings.interface!r}; valid: {', '.join(valid)}", backend=backend
        )


def describe_error_frame(msg: Any) -> str:
    """Names of the error classes set in a (SocketCAN) error frame, e.g. 'bus_off, controller'."""
    names = [name for bit, name in _ERROR_CLASSES.items() if msg.arbitration_id & bit]
    detail = bytes(msg.data).hex() if msg.data else ""
    return (", ".join(names) or f"class 0x{msg.arbitration_id:X}") + (f" data {detail}" if detail else "")


class BusDown(Exception):
    """Internal: the bus has to be closed and re-opened (bus-off, failed send)."""


class RateLimitedLog:
    """Logs the first ``first`` occurrences, then every ``every``-th (counted either way)."""

    def __init__(self, logger: logging.Logger, first: int = 5, every: int = 100) -> None:
        self.logger, self.first, self.every, self.count = logger, first, every, 0

    def __call__(self, level: int, msg: str, *args: object) -> None:
        self.count += 1
        if self.count <= self.first or self.count % self.every == 0:
            self.logger.log(level, msg + " (%d so far)", *args, self.count)


@dataclass
class _Pending:
    entry: OutboxEntry
    seq: int
    sent_at: float | None = None  # monotonic time of the last send; None: send now
    sends: int = 0
    written_emitted: bool = False

    @property
    def target(self) -> GraspTarget:
        return self.entry.target


def seq_ahead(a: int, b: int) -> bool:
    """True when seq ``a`` comes after ``b`` in the 1..65535 wrapping sequence."""
    d = (a - b) % 0xFFFF
    return 0 < d < 0x8000


class CanPlcLink(DeliveryLink):
    """``PlcLink`` over CAN. ``dbc`` overrides the DBC named in the settings; ``bus_factory`` the bus."""

    backend_name = "can"

    def __init__(
        self,
        settings: PlcSettings,
        *,
        journal_path: Path | None = None,
        dbc: GangueDbc | None = None,
        bus_factory: BusFactory | None = None,
    ) -> None:
        super().__init__(settings, journal_path=journal_path)
        self._cs = settings.can
        if bus_factory is None:
            check_interface(self._cs, self.backend_name)
        self._dbc = dbc if dbc is not None else load_dbc(self._cs.dbc, settings.modbus.register_map)
        self._open_bus: BusFactory = bus_factory or open_bus
        cmd_bits = self._dbc.word_bits["plc_command"]
        self._enable_mask = 1 << cmd_bits["enable"] if "enable" in cmd_bits else 0
        self._status = self._dbc.register_map.register("appliance_status").mask("running")
        # Guarded by _lock:
        self._inflight: dict[int, _Pending] = {}
        self._bus_open = False
        self._bus_errors = self._bus_off = self._malformed = self._resent = 0
        self._plc_last_seq: int | None = None
        self._plc_seen_at: float | None = None
        # Link thread only:
        self._bus: Any = None
        self._seq = 0
        self._seq_seeded = False
        self._journal_last_seq: int | None = None
        self._heartbeat = 0
        self._next_heartbeat = 0.0
        self._plc_alive = False
        rmap = self._dbc.register_map
        self._protocol = ProtocolCheck(rmap.version, rmap.file, f"on CAN {self._cs.interface}/{self._cs.channel}", log)
        self._plc_version: int | None = None  # guarded by _lock
        self._log_malformed = RateLimitedLog(log)
        self._log_bus_error = RateLimitedLog(log)
        with self._lock:
            self._adopt(self._outbox.load())

    def _adopt(self, replay: Replay) -> None:
        """Under the lock: the journal's targets in flight keep their seq; numbering goes on after it."""
        for entry in replay.in_flight:
            assert entry.seq is not None
            self._inflight[entry.seq] = _Pending(entry, entry.seq)
            log.warning("replaying target_id=%s seq=%d from the journal", entry.target.target_id, entry.seq)
        if replay.last_seq is not None or replay.in_flight:
            self._journal_last_seq = replay.last_seq
            self._seq_seeded = False  # seed again from the journal and the PLC's last seq

    # ---------------------------------------------------------------------------------------- API

    def _check_target(self, target: GraspTarget) -> None:
        """``FrameRangeError`` at once if a field does not fit its signal."""
        self._dbc.check_target(target)

    def _in_flight_locked(self) -> int:
        return len(self._inflight)

    def _stop_transport(self) -> None:
        self._close_bus()

    def stats(self) -> PlcLinkStats:
        with self._lock:
            connected = self._bus_open and self._plc_alive
            return self._stats_locked(
                connected=connected,
                bus_errors=self._bus_errors,
                malformed=self._malformed,
                protocol_version=self._protocol.version,
                protocol_mismatch=self._protocol.mismatch(connected),
            )

    @property
    def bus_off_count(self) -> int:
        with self._lock:
            return self._bus_off

    @property
    def resent(self) -> int:
        """Target sends beyond the first (ack timeout, INCOMPLETE, PLC back, bus re-opened)."""
        with self._lock:
            return self._resent

    # --------------------------------------------------------------------------------- link thread

    def _run(self) -> None:
        cs = self._cs
        # Resets only once the PLC is heard, so a bus that opens but goes down again backs off too.
        backoff = Backoff(cs.reopen_delay_s, cs.reopen_delay_max_s)
        ever_open = False
        try:
            while not self._stop_requested:
                self._expire()
                self._flush_events()
                if self._bus is None:
                    try:
                        self._bus = self._open_bus(cs)
                    except (can.CanError, OSError, ValueError) as exc:
                        level = logging.DEBUG if backoff.failures else logging.WARNING
                        delay = backoff.next_wait()
                        log.log(level, "CAN bus %s/%s cannot be opened: %s; retry in %.2fs",
                                cs.interface, cs.channel, exc, delay)  # fmt: skip
                        self._sleep(delay)
                        continue
                    with self._lock:
                        self._bus_open = True
                        if ever_open:
                            self._reconnects += 1
                        for p in self._inflight.values():
                            p.sent_at = None  # whatever was on the wire before may be lost
                    log.info("CAN bus %s/%s open", cs.interface, cs.channel)
                    ever_open = True
                    self._next_heartbeat = 0.0
                try:
                    self._cycle()
                except BusDown as exc:
                    delay = backoff.next_wait()
                    log.error("CAN bus %s/%s down: %s; re-open in %.2fs", cs.interface, cs.channel, exc, delay)
                    self._close_bus()
                    self._sleep(delay)
                    continue
                if self._plc_alive:
                    backoff.reset()
        except Exception:  # a bug: log it rather than die silently in a daemon thread
            log.exception("CAN PLC link thread failed")
            raise
        finally:
            self._close_bus()
            with self._lock:
                self._changed.notify_all()
            self._flush_events()

    def _close_bus(self) -> None:
        bus, self._bus = self._bus, None
        with self._lock:
            self._bus_open = False
        shutdown_bus(bus, log)

    def _sleep(self, duration_s: float) -> None:
        end = time.monotonic() + duration_s
        while not self._stop_requested:
            self._flush_events()
            remaining = end - time.monotonic()
            if remaining <= 0:
                return
            time.sleep(min(remaining, 0.05))
            self._expire()

    def _cycle(self) -> None:
        now = time.monotonic()
        if now >= self._next_heartbeat:
            with self._lock:
                status, faults, code = self._status, self._faults, self._error_code
            self._heartbeat = (self._heartbeat + 1) & 0xFFFF
            hb = self._dbc.encode_appliance_heartbeat(self._heartbeat, status, faults, code)
            self._send("APPLIANCE_HEARTBEAT", hb)
            self._next_heartbeat = now + self._cs.heartbeat_period_s
        msg = self._recv(_RECV_SLICE_S)
        for _ in range(256):  # everything waiting, without starving the sends
            if msg is None:
                break
            self._on_frame(msg)
            msg = self._recv(0)
        self._flush_events()
        now = time.monotonic()
        alive = self._plc_seen_at is not None and now - self._plc_seen_at <= self._cs.plc_timeout_s
        if alive != self._plc_alive:
            with self._lock:
                self._plc_alive = alive
                if alive:
                    for p in self._inflight.values():
                        p.sent_at = None  # the PLC may have lost what it had not acknowledged
            if alive:
                log.info("PLC heard on CAN (heartbeat %s)", self._plc_heartbeat)
                self._protocol.reset(now)
            else:
                log.warning("PLC silent on CAN for more than %.2fs: holding targets", self._cs.plc_timeout_s)
        if not alive:
            return
        with self._lock:
            version = self._plc_version
        if self._protocol.check(version, now):
            with self._lock:
                for p in self._inflight.values():
                    p.sent_at = None  # held while the versions differed: send them again now
        if not self._protocol.ok:
            return
        if not self._seq_seeded:
            self._seed_seq()
        for p in list(self._inflight.values()):
            if p.sent_at is None or now - p.sent_at >= self._cs.ack_timeout_s:
                self._send_target(p)
        if self._held():
            return
        while len(self._inflight) < self._cs.window:
            with self._lock:
                entry, dropped = self._outbox.take()
                self._queue_drops(dropped)
                if entry is None:
                    break
                if entry.seq is not None:
                    seq = entry.seq
                else:
                    seq = next_seq(self._seq)
                    while seq in self._inflight:
                        seq = next_seq(seq)
                if not self._outbox.assign(entry, seq, None):  # on disk before the first frame
                    self._outbox.push_front(entry)  # the journal is failing: sent once it works again
                    break
                self._seq = seq
                p = _Pending(entry, seq)
                self._inflight[seq] = p
            self._send_target(p)

    def _seed_seq(self) -> None:
        plc_last = self._plc_last_seq or 0
        mine = self._journal_last_seq
        if mine is not None and (plc_last == 0 or not seq_ahead(plc_last, mine)):
            self._seq = mine
        else:
            self._seq = plc_last
        self._seq_seeded = True
        log.info("numbering targets after seq %d (journal %s, PLC last_seq %d)", self._seq, mine, plc_last)

    def _send_target(self, p: _Pending) -> None:
        for name, data in self._dbc.encode_target(p.target, p.seq):
            self._send(name, data)
        p.sends += 1
        p.sent_at = time.monotonic()
        if p.written_emitted:
            with self._lock:
                self._resent += 1
            level = logging.WARNING if p.sends == 2 else logging.DEBUG
            log.log(level, "resent target_id=%s seq=%d (send %d, same seq)", p.target.target_id, p.seq, p.sends)
            return
        p.written_emitted = True
        with self._lock:
            self._written += 1
        log.info("written target_id=%s seq=%d", p.target.target_id, p.seq)
        self._notify(DeliveryEvent("written", p.target, p.seq, time.monotonic(), replayed=p.entry.replayed))

    def _recv(self, timeout_s: float) -> Any:
        try:
            return self._bus.recv(timeout=timeout_s)
        except (can.CanError, OSError) as exc:
            raise BusDown(f"receive failed: {exc}") from exc

    def _send(self, name: str, data: bytes) -> None:
        msg = can.Message(arbitration_id=self._dbc.ids[name], data=data, is_extended_id=self._dbc.is_extended(name))
        try:
            self._bus.send(msg, timeout=0.2)
        except (can.CanError, OSError) as exc:
            raise BusDown(f"send of {name} failed: {exc}") from exc

    def _on_frame(self, msg: Any) -> None:
        if msg.is_error_frame:
            with self._lock:
                self._bus_errors += 1
            what = describe_error_frame(msg)
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                with self._lock:
                    self._bus_off += 1
                raise BusDown(f"bus-off ({what})")
            self._log_bus_error(logging.WARNING, "CAN error frame: %s", what)
            return
        if msg.is_remote_frame:
            return
        name = self._dbc.name_of(msg.arbitration_id)
        if name not in _RECEIVED or bool(msg.is_extended_id) != self._dbc.is_extended(name):
            return  # other traffic on the bus (encoder frames, our own kind of frames, other nodes)
        try:
            decoded = self._dbc.decode(msg.arbitration_id, bytes(msg.data))
        except MalformedFrameError as exc:
            with self._lock:
                self._malformed += 1
            data = bytes(msg.data).hex()
            self._log_malformed(logging.WARNING, "malformed CAN frame ignored: %s [data %s]", exc, data)
            return
        if isinstance(decoded, PlcHeartbeat):
            with self._lock:
                self._plc_heartbeat = decoded.counter
                self._plc_command = decoded.command
                self._plc_last_seq = decoded.last_seq
                self._plc_version = decoded.protocol_version
                self._plc_seen_at = time.monotonic()
        elif isinstance(decoded, GraspAck):
            self._on_ack(decoded)

    def _on_ack(self, ack: GraspAck) -> None:
        p = self._inflight.get(ack.seq)
        if p is None:
            log.debug("ack for seq %d not in flight (%s): a repeat, ignored", ack.seq, ack.result)
            return
        if ack.result == "INCOMPLETE":
            log.warning("PLC reports target_id=%s seq=%d incomplete: sending it again", p.target.target_id, p.seq)
            p.sent_at = None
            return
        with self._lock:
            del self._inflight[ack.seq]
            self._acked += 1
            self._outbox.finish(p.entry)
            self._changed.notify_all()
        if ack.result == "DUPLICATE":
            log.info("acked target_id=%s seq=%d (the PLC had it already)", p.target.target_id, p.seq)
        else:
            log.info("acked target_id=%s seq=%d", p.target.target_id, p.seq)
        self._notify(DeliveryEvent("acked", p.target, p.seq, time.monotonic(), replayed=p.entry.replayed))
