"""Simulated robot PLC: a real pymodbus Modbus TCP server on 127.0.0.1 plus a robot task.

The server thread runs its own asyncio loop (``drivers.plc.modbus_server.ServerLoop``, the appliance's own
server in ``plc.modbus.role: server`` runs on it too). Its holding registers follow the shared register map
(``config/modbus_map.yaml``), addressed with 0-based protocol addresses through pymodbus 3.16's
``SimDevice``/``SimData`` (the deprecated ``ModbusSequentialDataBlock`` shifts addresses by one).

- Its PLC program holds ``protocol_version`` = the map's version (``protocol_version`` overrides it, for
  a PLC programmed for another version) and sets ``plc_command.enable`` at every start.
- The encoder register is computed from the ``encoder`` callable at the moment of each read (a
  ``SimDevice`` action fills it in before the response is built).
- The robot task polls the mailbox every ``poll_s`` (5 ms, a PLC's scan cycle) and runs the robot program of
  ``simulator.robot.MailboxRobot``: latch, acknowledge, re-acknowledge a consumed seq (retentive memory).

Faults for tests and ``gangue demo --faults``: ``ack_enabled = False`` (the robot takes no targets),
``ack_delay_s`` (slow robot), ``restart()`` (registers reset as after a power cycle, same port; the
encoder keeps counting), ``drop_connections()`` (every open connection closed, still listening) and
``refuse_connections(d)`` (the port closed for ``d`` seconds, so connects are refused, then open
again with the registers as they were: a PLC whose Modbus server task was stopped, not a power cycle).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any, TypeVar

from pymodbus.constants import ExcCodes

from drivers.plc.modbus_server import Access, ServerLoop
from drivers.plc.register_map import (
    RegisterMap,
    SlotState,
    from_registers,
    load_register_map,
    to_registers,
)
from drivers.plc.settings import BUILTIN_REGISTER_MAP, WordOrder
from simulator.robot import MailboxRobot

T = TypeVar("T")

_READ_CODES = frozenset({3, 4})  # read holding / input registers (one shared block here)


class SimulatedPlc(MailboxRobot):
    """Robot PLC on ``host``; ``port=0`` picks a free port (read ``.port`` after ``start``)."""

    thread_name = "sim-plc"
    title = "simulated PLC"
    start_timeout_s = 10.0
    stop_timeout_s = 10.0

    def __init__(
        self,
        register_map: str | Path | RegisterMap = BUILTIN_REGISTER_MAP,
        *,
        word_order: WordOrder = "ABCD",
        encoder: Callable[[], int] | None = None,
        ack_delay_s: float = 0.0,
        host: str = "127.0.0.1",
        port: int = 0,
        poll_s: float = 0.005,
        heartbeat_period_s: float = 0.5,
        protocol_version: int | None = None,
    ) -> None:
        super().__init__(encoder=encoder, ack_delay_s=ack_delay_s, heartbeat_period_s=heartbeat_period_s)
        self.map = register_map if isinstance(register_map, RegisterMap) else load_register_map(register_map)
        self.protocol_version = self.map.version if protocol_version is None else protocol_version
        self.word_order: WordOrder = word_order
        self.host = host
        self.port = port
        self.poll_s = poll_s
        self._refusals = 0
        self._restore: list[int] | None = None  # registers to load at the next start (refuse_connections)
        self._srv: ServerLoop | None = None  # the server of the current start

    # -------------------------------------------------------------------------------- faults

    def refuse_connections(self, duration_s: float) -> None:
        """Stop listening for ``duration_s`` (connections refused), then listen again, registers kept.

        Blocks for ``duration_s``. The robot's retained memory of consumed seqs survives, as in restart().
        """
        snapshot = self._call(self._get(0, self.map.size))
        self.stop()
        with self._lock:
            self._refusals += 1
        time.sleep(duration_s)
        self._restore = snapshot
        self.start()

    def drop_connections(self) -> int:
        """Close every client connection (the server keeps listening); returns how many."""

        async def drop() -> int:
            server = self._require_server().server
            assert server is not None
            conns = list(server.active_connections.values())
            for conn in conns:
                conn.close()
            return len(conns)

        return self._call(drop())

    # ----------------------------------------------------------------------------- observation

    @property
    def refusals(self) -> int:
        with self._lock:
            return self._refusals

    @property
    def appliance_heartbeat(self) -> int:
        return self.read_register("appliance_heartbeat")

    def read_register(self, name: str) -> int:
        """Current value of a named register (decoded with its type and the word order, unscaled)."""
        reg = self.map.register(name)
        regs = self._call(self._get(reg.address, reg.width))
        return from_registers(regs, reg.type, self.word_order)

    def write_register(self, name: str, value: int) -> None:
        """Set a named register as the PLC program would (e.g. ``plc_command``)."""
        reg = self.map.register(name)
        regs = to_registers(value, reg.type, self.word_order, field=name)
        self._call(self._set(reg.address, regs))

    def read_slot(self, slot: int) -> SlotState:
        box = self.map.mailbox
        regs = self._call(self._get(box.slot_address(slot), box.stride))
        return box.decode_slot(regs, self.word_order)

    # ----------------------------------------------------------------------------- server thread

    def _halt(self) -> None:
        if self._srv is not None:
            self._srv.halt()

    def _start_failure(self) -> str:
        return f"simulated PLC could not listen on {self.host}:{self.port}"

    def _thread_main(self) -> None:
        # A fresh image per start: a restart resets every register, as a power cycle would.
        srv = self._srv = ServerLoop(self.host, self.port, self.map.size, self._action)
        try:
            srv.run(self._ready.set, self._power_on, self._robot)
        except BaseException as exc:  # reported by start() when it happens before listening
            if not self._ready.is_set():
                self._start_error = exc
        finally:
            self._ready.set()

    async def _power_on(self) -> None:
        """Before the first request: the registers kept by refuse_connections, or the PLC program's start values."""
        assert self._srv is not None
        self.port = self._srv.port
        restore, self._restore = self._restore, None
        if restore is not None:
            await self._set(0, restore)
        else:
            cmd = self.map.register("plc_command")
            await self._set(cmd.address, [cmd.mask("enable")])
            await self._set(self.map.register("protocol_version").address, [self.protocol_version])

    async def _action(self, a: Access) -> ExcCodes | None:
        """Called by pymodbus on every access, before the response is built: fill in the encoder."""
        enc = self.map.register("encoder_count")
        if (
            self.encoder is None
            or a.values is not None
            or a.function_code not in _READ_CODES
            or a.address >= enc.address + enc.width
            or a.address + a.count <= enc.address
        ):
            return None
        try:
            value = int(self.encoder()) & ((1 << (16 * enc.width)) - 1)  # a hardware counter wraps
        except Exception:
            return ExcCodes.DEVICE_FAILURE
        at = enc.address - a.start_address
        a.registers[at : at + enc.width] = to_registers(value, enc.type, self.word_order, field="encoder_count")
        return None

    async def _robot(self) -> None:
        box = self.map.mailbox
        hb = self.map.register("plc_heartbeat")
        heartbeat, next_heartbeat = 0, 0.0
        pending: dict[int, tuple[int, float]] = {}  # slot -> (seq, ack due); volatile, lost on restart
        seen: tuple[list[int], bool] | None = None  # the mailbox and ack_enabled at the last full scan
        while True:
            now = time.monotonic()
            if now >= next_heartbeat:
                heartbeat = (heartbeat + 1) & 0xFFFF
                await self._set(hb.address, [heartbeat])
                next_heartbeat = now + self.heartbeat_period_s
            regs = await self._get(box.base_address, box.slots * box.stride)
            # The robot program reacts to a change of the mailbox (or of its own switch) and to its own timers:
            # an unchanged mailbox with nothing pending gives the same decisions, so it is not decoded again
            # (at a 2 ms scan, decoding every slot each time is most of the simulated sorter's CPU).
            if not pending and seen == (regs, self.ack_enabled):
                await asyncio.sleep(self.poll_s)
                continue
            seen = (regs, self.ack_enabled)
            for slot in range(box.slots):
                st = box.decode_slot(regs[slot * box.stride : (slot + 1) * box.stride], self.word_order)
                ack = self._serve_slot(slot, st, pending, now)
                if ack is not None:
                    await self._set(box.address(slot, "ack"), [ack])
            await asyncio.sleep(self.poll_s)

    # ------------------------------------------------------------------------------- helpers

    def _require_server(self) -> ServerLoop:
        srv = self._srv
        if srv is None or not srv.running:
            raise RuntimeError("simulated PLC is not running")
        return srv

    async def _get(self, address: int, count: int) -> list[int]:
        return await self._require_server().get(address, count)

    async def _set(self, address: int, values: list[int]) -> None:
        await self._require_server().set(address, values)

    def _call(self, coro: Coroutine[Any, Any, T]) -> T:
        """Run a coroutine on the server loop from another thread."""
        srv = self._srv
        if srv is None:
            coro.close()
            raise RuntimeError("simulated PLC is not running")
        return srv.call(coro, 5.0)  # RuntimeError while it is not running
