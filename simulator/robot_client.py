"""Simulated robot PLC as a Modbus TCP client of the appliance's server (``plc.modbus.role: server``).

A PLC without a Modbus server (a Rockwell Logix controller with a Modbus client instruction, say) works
this way: every scan (``poll_s``, 5 ms) it writes its registers into the appliance, in one write request
per run of consecutive addresses (``protocol_version``, ``plc_heartbeat``, ``plc_command`` and
``encoder_count`` are one run in the built-in map), reads the whole mailbox in one request, and runs the
robot program of ``simulator.robot.MailboxRobot`` on it, writing each ``ack`` it owes. The appliance's
registers are the appliance's: this client never writes them.

It connects to ``host:port`` and keeps trying (every ``reconnect_s``) until the appliance listens, and
again after any failure. Faults, named as those of ``simulator.plc.SimulatedPlc`` so that the demo's
fault injector drives both: ``drop_connections()`` (the connection closed; it reconnects at once),
``refuse_connections(d)`` (the PLC goes silent for ``d`` seconds: disconnected, nothing written),
``restart()`` (a power cycle: volatile state and heartbeat lost, retentive memory of consumed seqs
kept), ``ack_enabled`` and ``ack_delay_s``.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

from pymodbus.client import ModbusTcpClient
from pymodbus.exceptions import ModbusException

from drivers.plc.modbus import register_runs
from drivers.plc.modbus_transport import connect_client
from drivers.plc.register_map import RegisterMap, SlotState, from_registers, load_register_map, to_registers
from drivers.plc.settings import BUILTIN_REGISTER_MAP, WordOrder
from simulator.robot import MailboxRobot

_MAX_READ = 125
_WRITES_KEPT = 10_000  # the record of encoder writes: 50 s at the default scan


class ClientDown(Exception):
    """Internal: the connection has to be closed and opened again."""


class SimulatedRobotClient(MailboxRobot):
    """The robot PLC polling the appliance's mailbox server at ``host:port``."""

    thread_name = "sim-robot-client"
    title = "simulated robot client"
    start_timeout_s = 5.0
    stop_timeout_s = 5.0

    def __init__(
        self,
        register_map: str | Path | RegisterMap = BUILTIN_REGISTER_MAP,
        *,
        port: int,
        host: str = "127.0.0.1",
        word_order: WordOrder = "ABCD",
        encoder: Callable[[], int] | None = None,
        ack_delay_s: float = 0.0,
        poll_s: float = 0.005,
        heartbeat_period_s: float = 0.5,
        protocol_version: int | None = None,
        reconnect_s: float = 0.05,
        device_id: int = 1,
    ) -> None:
        super().__init__(encoder=encoder, ack_delay_s=ack_delay_s, heartbeat_period_s=heartbeat_period_s)
        self.map = register_map if isinstance(register_map, RegisterMap) else load_register_map(register_map)
        self.word_order: WordOrder = word_order
        self.host = host
        self.port = port
        self.poll_s = poll_s
        self.reconnect_s = reconnect_s
        self.device_id = device_id
        version = self.map.version if protocol_version is None else protocol_version
        # What the PLC program writes besides its heartbeat and the encoder (write_register changes them).
        self.words: dict[str, int] = {
            "protocol_version": version,
            "plc_command": self.map.register("plc_command").mask("enable"),
        }
        self._io = threading.Lock()  # the pymodbus client, shared with read_register() callers
        self._client: ModbusTcpClient | None = None
        self._drop = threading.Event()
        self._away_until = 0.0
        self._connects = 0
        # The robot's own record of each encoder_count it wrote, the latest _WRITES_KEPT: (host monotonic time it read
        # its encoder, host monotonic time the write was answered, the count).
        self.encoder_writes: deque[tuple[float, float, int]] = deque(maxlen=_WRITES_KEPT)

    # -------------------------------------------------------------------------------- faults

    def drop_connections(self) -> int:
        """Close the connection; the client reconnects at once. Returns 1 when it was connected."""
        was = self._client is not None and self._client.connected
        self._drop.set()
        return int(was)

    def refuse_connections(self, duration_s: float) -> None:
        """Go silent for ``duration_s``: disconnected, nothing written (blocks, as SimulatedPlc's does)."""
        self._away_until = time.monotonic() + duration_s
        self._drop.set()
        time.sleep(duration_s)

    # --------------------------------------------------------------------------- observation

    @property
    def connects(self) -> int:
        """Connections made so far (the first one included)."""
        with self._lock:
            return self._connects

    def write_register(self, name: str, value: int) -> None:
        """Set a register the PLC program writes (``plc_command``, ``protocol_version``): sent from the next scan."""
        if name not in self.words:
            raise KeyError(f"the simulated robot writes {', '.join(self.words)}; not {name!r}")
        self.words[name] = value

    def read_register(self, name: str) -> int:
        """A register of the appliance's server, read now (``RuntimeError`` while not connected)."""
        reg = self.map.register(name)
        return from_registers(self._read_now(reg.address, reg.width), reg.type, self.word_order)

    def read_slot(self, slot: int) -> SlotState:
        box = self.map.mailbox
        return box.decode_slot(self._read_now(box.slot_address(slot), box.stride), self.word_order)

    def _read_now(self, address: int, count: int) -> list[int]:
        with self._io:
            client = self._client
            if client is None or not client.connected:
                raise RuntimeError("simulated robot client is not connected")
            try:
                return self._read(client, address, count)
            except (ClientDown, ModbusException, OSError) as exc:
                raise RuntimeError(f"simulated robot client: read failed: {exc}") from exc

    # ------------------------------------------------------------------------------- thread

    def _thread_main(self) -> None:
        self._ready.set()  # serving starts with the connection, whenever the appliance listens
        pending: dict[int, tuple[int, float]] = {}  # slot -> (seq, ack due): volatile, lost on restart()
        heartbeat, next_heartbeat = 0, 0.0
        try:
            while not self._stopping.is_set():
                if self._drop.is_set():
                    self._drop.clear()
                    self._disconnect()
                if time.monotonic() < self._away_until:
                    self._stopping.wait(0.01)
                    continue
                client = self._client
                if client is None or not client.connected:
                    if not self._connect():
                        self._stopping.wait(self.reconnect_s)
                        continue
                    client = self._client
                    assert client is not None
                now = time.monotonic()
                if now >= next_heartbeat:
                    heartbeat = (heartbeat + 1) & 0xFFFF
                    next_heartbeat = now + self.heartbeat_period_s
                try:
                    with self._io:
                        self._scan(client, heartbeat, pending, now)
                except (ClientDown, ModbusException, OSError):
                    self._disconnect()
                    self._stopping.wait(self.reconnect_s)
                    continue
                self._stopping.wait(self.poll_s)
        finally:
            self._disconnect()

    def _connect(self) -> bool:
        client = ModbusTcpClient(self.host, port=self.port, timeout=1.0, retries=0, name="sim-robot")
        try:
            connect_client(client, self.host, self.port, 1.0)
        except OSError:
            client.close()
            return False
        with self._io:
            self._client = client
        with self._lock:
            self._connects += 1
        return True

    def _disconnect(self) -> None:
        with self._io:
            client, self._client = self._client, None
        if client is not None:
            client.close()

    def _scan(self, client: ModbusTcpClient, heartbeat: int, pending: dict[int, tuple[int, float]], now: float) -> None:
        """One PLC scan: its registers out, the mailbox in, the robot program, the acks out."""
        values = dict(self.words)
        values["plc_heartbeat"] = heartbeat
        read_at = None
        if self.encoder is not None:
            enc = self.map.register("encoder_count")
            read_at = time.monotonic()
            values["encoder_count"] = int(self.encoder()) & ((1 << (16 * enc.width)) - 1)  # a counter wraps
        image: dict[int, int] = {}
        for name, value in values.items():
            reg = self.map.register(name)
            regs = to_registers(value, reg.type, self.word_order, field=name)
            image.update(zip(range(reg.address, reg.address + reg.width), regs, strict=True))
        for address, run in register_runs(image):
            self._write(client, address, run)
        if read_at is not None:
            self.encoder_writes.append((read_at, time.monotonic(), values["encoder_count"]))
        box = self.map.mailbox
        regs = self._read(client, box.base_address, box.slots * box.stride)
        for slot in range(box.slots):
            st = box.decode_slot(regs[slot * box.stride : (slot + 1) * box.stride], self.word_order)
            ack = self._serve_slot(slot, st, pending, now)
            if ack is not None:
                self._write(client, box.address(slot, "ack"), [ack])

    def _read(self, client: ModbusTcpClient, address: int, count: int) -> list[int]:
        out: list[int] = []
        for first in range(address, address + count, _MAX_READ):
            n = min(_MAX_READ, address + count - first)
            rr = client.read_holding_registers(first, count=n, device_id=self.device_id)
            if rr.isError() or len(rr.registers) < n:
                raise ClientDown(f"read of {n} register(s) at {first} refused: {rr}")
            out.extend(int(v) for v in rr.registers[:n])
        return out

    def _write(self, client: ModbusTcpClient, address: int, values: list[int]) -> None:
        rr = client.write_registers(address, values, device_id=self.device_id)
        if rr.isError():
            raise ClientDown(f"write of {len(values)} register(s) at {address} refused: {rr}")
