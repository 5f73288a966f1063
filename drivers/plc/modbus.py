"""Modbus TCP PLC link: grasp targets through the mailbox of ``config/modbus_map.yaml``.

One background thread owns the transport (``drivers.plc.modbus_transport``, chosen by
``plc.modbus.role``): the appliance as the Modbus client of the PLC's server (``client``), or as the
server the PLC polls (``server``). Everything below is the same code for both. Each cycle the thread
writes the heartbeat when due, reads every mailbox slot, completes slots whose ack matches, and
writes queued targets into free slots: seq + payload in one request, then valid = 1 in a second one
(data-valid last). ``submit`` only touches the outbox under a lock.

Delivery is at-most-once per sequence number: a target keeps its seq for life, and after a
reconnect (or, as the server, when the PLC comes back after ``plc.modbus.plc_timeout_s`` without a
write) an unacknowledged slot is rewritten with that same seq, so a PLC that de-duplicates by seq
never sees a duplicate. Nothing is dropped while the PLC is unreachable, except by outbox overflow
(oldest first) or age (``plc.max_target_age_s``: it has passed the robot), each counted, logged and
reported with a "dropped" event (``drivers.plc.outbox``).

With a journal (``journal_path``) the seq and slot of a target are on disk before its first write;
after an appliance restart the link puts every journalled target back into the same slot with the
same seq, reads the slot first, and completes a target the PLC acknowledged meanwhile without
sending it again. A target whose seq cannot be journalled (the journal is failing) is not written:
it stays queued until the journal is writable again (``drivers.plc.outbox``).

``plc_command.enable`` = 0 holds delivery: nothing new is written into a slot (targets in flight
still complete their handshake) until enable returns; queued targets keep aging meanwhile.

Protocol version: the heartbeat reads the PLC's ``protocol_version`` with ``plc_heartbeat`` and
``plc_command``, the first time right after each connect, before any mailbox access. While it differs
from the map's ``version`` the link leaves the mailbox alone (no write, no release; the heartbeat, the
status words, the error code and the counters still go out, so the PLC sees why), logs both versions
once per connection and per change, and reports ``protocol_mismatch`` once it has lasted
``delivery.PROTOCOL_GRACE_S`` (the service raises the ``protocol`` fault bit). When they agree again the slots
in flight are rewritten with their seqs, as after a reconnect.

The appliance's registers go out in as few requests as they allow: each run of consecutive addresses
in one write (the heartbeat, status and fault words together), the error code and counters only
when one of them changed since the last write on this connection.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from pymodbus.exceptions import ModbusException

from appliance.base.backoff import Backoff
from appliance.base.errors import PlcProtocolError
from drivers.plc.base import DeliveryEvent, GraspTarget, PlcLinkStats
from drivers.plc.delivery import DeliveryLink, ProtocolCheck, next_seq
from drivers.plc.modbus_transport import ModbusTransport, connect_client, open_transport
from drivers.plc.outbox import OutboxEntry, Replay
from drivers.plc.register_map import (
    MAX_READ_REGISTERS,
    MAX_WRITE_REGISTERS,
    RegisterDef,
    RegisterMap,
    SlotState,
    load_register_map,
    to_registers,
)
from drivers.plc.settings import PlcSettings

log = logging.getLogger("drivers.plc.modbus")
# The PLC's registers read with every heartbeat (in one request where they lie close together).
PLC_WORDS = ("protocol_version", "plc_heartbeat", "plc_command")


def register_runs(values: dict[int, int], limit: int = MAX_WRITE_REGISTERS) -> list[tuple[int, list[int]]]:
    """Address -> value as runs of consecutive addresses, each at most ``limit`` long: (first address, values)."""
    runs: list[tuple[int, list[int]]] = []
    for address in sorted(values):
        if runs and runs[-1][0] + len(runs[-1][1]) == address and len(runs[-1][1]) < limit:
            runs[-1][1].append(values[address])
        else:
            runs.append((address, [values[address]]))
    return runs


@dataclass
class _InFlight:
    """A target that owns a slot (mutable; link thread only, slot list guarded by the lock)."""

    entry: OutboxEntry
    seq: int
    published: bool = False  # seq + payload and valid = 1 written on the current connection
    written_emitted: bool = False
    acked: bool = False  # ack seen and reported; only valid = 0 is left to write

    @property
    def target(self) -> GraspTarget:
        return self.entry.target


def bit_mask(register: RegisterDef, name: str) -> int:
    """Mask of a named bit of a register-map word, 0 when the map does not define it."""
    for b in register.bits:
        if b.name == name:
            return 1 << b.bit
    return 0


__all__ = ["ModbusPlcLink", "connect_client", "next_seq", "register_runs"]


class ModbusPlcLink(DeliveryLink):
    """``PlcLink`` over Modbus TCP. ``register_map`` overrides the map named in the settings."""

    backend_name = "modbus"

    def __init__(
        self, settings: PlcSettings, *, register_map: RegisterMap | None = None, journal_path: Path | None = None
    ) -> None:
        super().__init__(settings, journal_path=journal_path)
        self._mb = settings.modbus
        self._map = register_map if register_map is not None else load_register_map(self._mb.register_map)
        self._box = self._map.mailbox
        self._wo = self._mb.word_order
        self._wake = threading.Event()
        self._enable_mask = bit_mask(self._map.register("plc_command"), "enable")
        self._status = self._map.register("appliance_status").mask("running")
        self._transport: ModbusTransport = open_transport(self._mb, self._map)
        # Guarded by _lock:
        self._slots: list[_InFlight | None] = [None] * self._box.slots
        self._connected = False  # the transport is open (connected; or serving)
        self._present = False  # and the PLC is there
        # Link thread only:
        self._seq = 0  # last seq handed out
        self._seq_seeded = False
        self._resync = False
        self._heartbeat = 0
        self._next_heartbeat = 0.0
        self._sent: dict[int, int] = {}  # address -> value of the error code and counters written on this connection
        self._protocol = ProtocolCheck(self._map.version, self._map.file, self._transport.where, log)
        with self._lock:
            self._adopt(self._outbox.load())

    def _adopt(self, replay: Replay) -> None:
        """Under the lock: take over the journal of an earlier run: journalled slots first, same slot, same seq."""
        for entry in replay.in_flight:
            assert entry.seq is not None
            slot = entry.slot
            if slot is not None and 0 <= slot < self._box.slots and self._slots[slot] is None:
                self._slots[slot] = _InFlight(entry, entry.seq)
                log.warning(
                    "replaying target_id=%s seq=%d slot=%d from the journal", entry.target.target_id, entry.seq, slot
                )
            else:  # the map changed under it: any free slot, still the same seq
                log.warning(
                    "replaying target_id=%s seq=%d from the journal in a new slot (journalled slot %s unusable)",
                    entry.target.target_id,
                    entry.seq,
                    slot,
                )
                self._outbox.push_front(entry)
        if replay.last_seq is not None:
            self._seq, self._seq_seeded = replay.last_seq, True

    # ---------------------------------------------------------------------------------------- API

    def start(self) -> None:
        """As the server, listen before returning (a Modbus encoder of this appliance reads the same server); a
        port that cannot be had yet is retried by the link thread, logged, as an unreachable PLC is."""
        if self._transport.role == "server" and self._thread is None and not self._closed:
            with contextlib.suppress(OSError):
                self._transport.open()
        super().start()

    def _check_target(self, target: GraspTarget) -> None:
        """``RegisterRangeError`` at once if a field does not fit its register."""
        self._box.encode_block(target, 1, self._wo)

    def _wake_thread(self) -> None:
        self._wake.set()

    def _in_flight_locked(self) -> int:
        return sum(1 for s in self._slots if s is not None)

    def _join_timeout_s(self) -> float:
        return 10 + 2 * self._mb.timeout_s * (self._mb.retries + 1)

    def _stop_transport(self) -> None:
        with self._lock:
            self._connected = self._present = False
        self._transport.shutdown()

    @property
    def transport(self) -> ModbusTransport:
        return self._transport

    def stats(self) -> PlcLinkStats:
        with self._lock:
            up = self._connected and self._present
            return self._stats_locked(
                connected=up,
                protocol_version=self._protocol.version,
                protocol_mismatch=self._protocol.mismatch(up),
            )

    # --------------------------------------------------------------------------------- link thread

    def _run(self) -> None:
        mb, transport = self._mb, self._transport
        # Backoff doubles on every failed connect or failed cycle and resets only after a good cycle,
        # so a PLC that accepts connections but refuses requests is not hammered either. One warning
        # per outage (the first failure); further retries only at debug level.
        backoff = Backoff(mb.reconnect_delay_s, mb.reconnect_delay_max_s)
        ever_connected = False
        try:
            while not self._stop_requested:
                self._expire()
                self._flush_events()
                if not self._connected:
                    try:
                        transport.open()
                    except OSError as exc:
                        level = logging.DEBUG if backoff.failures else logging.WARNING
                        delay = backoff.next_wait()
                        log.log(level, "%s unreachable: %s; retry in %.2fs", transport.where, exc, delay)
                        self._sleep(delay, wake_early=False)
                        continue
                    with self._lock:
                        self._connected = True
                        self._present = False  # the first cycle sees the PLC (again) and starts afresh
                        if ever_connected:
                            self._reconnects += 1
                    if transport.role == "client":
                        log.info("connected to %s", transport.where)
                    ever_connected = True
                try:
                    self._cycle()
                except (ModbusException, OSError, PlcProtocolError) as exc:
                    level = logging.DEBUG if backoff.failures else logging.WARNING
                    delay = backoff.next_wait()
                    log.log(level, "PLC link down: %s; reconnect in %.2fs", exc, delay)
                    transport.close()
                    with self._lock:
                        self._connected = self._present = False
                    self._sleep(delay, wake_early=False)
                    continue
                backoff.reset()
                self._sleep(mb.ack_poll_s, wake_early=True)
        except Exception:  # a bug: log it rather than die silently in a daemon thread
            log.exception("PLC link thread failed")
            raise
        finally:
            transport.close()
            with self._lock:
                self._connected = self._present = False
                self._changed.notify_all()
            self._flush_events()

    def _peer(self, now: float) -> bool:
        """Whether the PLC is there; when it comes (after a connect, or back after an absence) the link starts
        afresh: heartbeat and version read first, the slots in flight written again with their seqs."""
        present = self._transport.present(now)
        if present == self._present:
            return present
        with self._lock:
            self._present = present
        if present:
            if self._transport.role != "client":
                log.info("PLC writing to the %s", self._transport.where)
            self._resync = True
            self._next_heartbeat = 0.0
            self._sent = {}
            self._protocol.reset(now)
        else:
            log.warning(
                "PLC away: no write to the %s for %.2fs; no target is written until it is back",
                self._transport.where,
                self._mb.plc_timeout_s,
            )
        return present

    def _sleep(self, duration_s: float, *, wake_early: bool) -> None:
        """Wait, emitting queued events; ``wake_early``: return as soon as a target is submitted."""
        end = time.monotonic() + duration_s
        while not self._stop_requested:
            self._flush_events()
            remaining = end - time.monotonic()
            if remaining <= 0:
                return
            woken = self._wake.wait(min(remaining, 0.25))
            if not woken:
                self._expire()  # a target passing the robot is reported even while the PLC is away
                continue
            self._wake.clear()
            if woken and wake_early:
                self._flush_events()
                return

    def _cycle(self) -> None:
        now = time.monotonic()
        present = self._peer(now)
        if now >= self._next_heartbeat:
            version = self._write_heartbeat()
            if present and self._protocol.check(version, now):
                self._resync = True  # the slots in flight are rewritten with their seqs
            self._next_heartbeat = now + self._mb.heartbeat_period_s
        if not present or not self._protocol.ok:
            return  # the PLC is away, or holds another protocol version: the mailbox is left alone
        states = self._read_slots()
        if not self._seq_seeded:
            # Carry on after the highest seq left in the mailbox, so seqs keep rising across restarts.
            self._seq = max(s.seq for s in states)
            self._seq_seeded = True
        for i, st in enumerate(states):
            inf = self._slots[i]
            if inf is None:
                if st.valid and st.seq != 0 and st.ack == st.seq:
                    # Left valid by an earlier run (or a failed release): acked now, so release it.
                    self._write(self._box.address(i, "valid"), [0])
                    log.info("released slot=%d seq=%d left valid by an earlier run", i, st.seq)
                continue
            if inf.acked:
                self._release(i, inf)
            elif st.ack == inf.seq:
                self._complete(i, inf)
            elif self._resync or not inf.published:
                self._publish(i, inf)
            elif st.seq != inf.seq or not st.valid:
                # The PLC lost our data without dropping the connection (e.g. a warm restart).
                log.warning(
                    "slot lost target_id=%s seq=%d slot=%d plc_seq=%d valid=%d",
                    inf.target.target_id,
                    inf.seq,
                    i,
                    st.seq,
                    st.valid,
                )
                self._publish(i, inf)
        self._resync = False
        if self._held():
            return  # enable = 0: nothing new goes out; the targets in flight finish above
        for i, st in enumerate(states):
            # Free: nothing of ours pending, and the PLC has nothing unconsumed here (an earlier run's
            # unacked target keeps the slot busy until its ack arrives).
            if self._slots[i] is not None or not (st.seq == 0 or st.ack == st.seq or not st.valid):
                continue
            with self._lock:
                entry, dropped = self._outbox.take()
                self._queue_drops(dropped)
                if entry is None:
                    break
                if entry.seq is not None:
                    seq = entry.seq  # replayed from the journal: its seq for life
                else:
                    seq = next_seq(self._seq)
                    if seq == st.ack:  # never hand out a seq the slot already shows as acknowledged
                        seq = next_seq(seq)
                if not self._outbox.assign(entry, seq, i):  # on disk before the PLC can see it
                    self._outbox.push_front(entry)  # the journal is failing: written once it works again
                    break
                self._seq = seq
                inf = _InFlight(entry, seq)
                self._slots[i] = inf
            self._publish(i, inf)

    def _publish(self, slot: int, inf: _InFlight) -> None:
        rewrite = inf.written_emitted
        block = self._box.encode_block(inf.target, inf.seq, self._wo)
        self._write(self._box.slot_address(slot) + self._box.block_offset, block)
        self._write(self._box.address(slot, "valid"), [1])
        inf.published = True
        if rewrite:
            log.warning("rewritten target_id=%s seq=%d slot=%d (same seq)", inf.target.target_id, inf.seq, slot)
            return
        inf.written_emitted = True
        with self._lock:
            self._written += 1
        log.info("written target_id=%s seq=%d slot=%d", inf.target.target_id, inf.seq, slot)
        self._notify(DeliveryEvent("written", inf.target, inf.seq, time.monotonic(), replayed=inf.entry.replayed))

    def _complete(self, slot: int, inf: _InFlight) -> None:
        inf.acked = True
        with self._lock:
            self._acked += 1
            self._outbox.finish(inf.entry)
        log.info("acked target_id=%s seq=%d slot=%d", inf.target.target_id, inf.seq, slot)
        self._notify(DeliveryEvent("acked", inf.target, inf.seq, time.monotonic(), replayed=inf.entry.replayed))
        self._release(slot, inf)

    def _release(self, slot: int, inf: _InFlight) -> None:
        self._write(self._box.address(slot, "valid"), [0])
        with self._lock:
            self._slots[slot] = None
            self._changed.notify_all()

    def _write_heartbeat(self) -> int:
        """Write the appliance's registers, read the PLC's; returns the PLC's protocol_version."""
        self._heartbeat = (self._heartbeat + 1) & 0xFFFF
        with self._lock:
            words = {"appliance_heartbeat": self._heartbeat, "appliance_status": self._status}
            words["appliance_faults"] = self._faults
            report = {f"count_{name}": value for name, value in self._counters.items()}
            report["appliance_error"] = self._error_code
        heartbeat = self._encode(words)
        changed = {a: v for a, v in self._encode(report).items() if self._sent.get(a) != v}
        for address, run in register_runs(heartbeat):
            self._write(address, run)
        for address, run in register_runs(changed):  # the error code and counters, when one changed
            self._write(address, run)
            self._sent.update(zip(range(address, address + len(run)), run, strict=True))
        regs = [self._map.register(n) for n in PLC_WORDS]
        lo, hi = min(r.address for r in regs), max(r.address + r.width for r in regs)
        if hi - lo <= MAX_READ_REGISTERS:
            block = self._read(lo, hi - lo)
            values = {r.name: block[r.address - lo] for r in regs}
        else:
            values = {r.name: self._read(r.address, 1)[0] for r in regs}
        with self._lock:
            self._plc_heartbeat = values["plc_heartbeat"]
            self._plc_command = values["plc_command"]
        return values["protocol_version"]

    def _encode(self, values: dict[str, int]) -> dict[int, int]:
        """Register name -> value as address -> register value, for the names the map has."""
        out: dict[int, int] = {}
        for name, value in values.items():
            if not self._map.has(name):
                continue
            reg = self._map.register(name)
            regs = to_registers(value, reg.type, self._wo, field=name)
            out.update(zip(range(reg.address, reg.address + reg.width), regs, strict=True))
        return out

    def _read_slots(self) -> list[SlotState]:
        box = self._box
        per_read = max(1, MAX_READ_REGISTERS // box.stride)
        states: list[SlotState] = []
        for first in range(0, box.slots, per_read):
            n = min(per_read, box.slots - first)
            regs = self._read(box.slot_address(first), n * box.stride)
            for k in range(n):
                states.append(box.decode_slot(regs[k * box.stride : (k + 1) * box.stride], self._wo))
        return states

    def _read(self, address: int, count: int) -> list[int]:
        return self._transport.read(address, count)

    def _write(self, address: int, values: list[int]) -> None:
        self._transport.write(address, values)
