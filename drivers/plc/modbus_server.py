"""``plc.modbus.role: server``: the appliance hosts the map's registers in a pymodbus TCP server and the
robot PLC is its Modbus client (functions 3 and 16, as in client mode).

The server runs its own asyncio loop in a thread (``gangue-modbus-server``); the Modbus link reads and
writes the register image through it, so a client's request and the link's writes never interleave:
the seq + payload block is one write here too, and the PLC reads it whole or not at all. Addresses are
0-based protocol addresses (pymodbus 3.16's ``SimDevice``/``SimData``); every device id is answered.

The map's writers are enforced: a client may write only the registers the map gives to the PLC
(``protocol_version``, ``plc_heartbeat``, ``plc_command``, ``encoder_count``, ...) and each slot's
``ack``. Any other write is refused with exception 2 (illegal data address), counted and logged: a
PLC program that writes a slot's seq or an appliance word is wrong, and says so at once. So is a write of
part of a 32-bit register of the PLC's (one word of ``encoder_count``): between its two halves the image
would hold a count that never was.

Each write of the whole ``encoder_count`` goes to the listeners of ``add_encoder_listener`` (the
``plc_server`` encoder, ``drivers.encoder.plc_server``) with the count, decoded in
``plc.modbus.word_order``, and the host monotonic time at which the write arrived, taken before pymodbus
applies it: the count is the PLC's reading of its counter shortly before that time, however long it then
stays in the register.

The PLC is there (``present``) while it writes: a write accepted within ``plc.modbus.plc_timeout_s``.
A connection alone proves nothing (``gangue plc probe`` or any reader is a client too). While the PLC
is away the link writes no target, as when a PLC server is unreachable in client mode. A read of
``encoder_count`` alone when the PLC has not written it for ``plc.modbus.encoder_timeout_s`` is answered
with exception 4 (server device failure): a Modbus encoder polling it from outside then reports the
encoder link dead instead of a belt that stands still. A read of a larger block (the PLC copying the
registers) is answered as it is.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Awaitable, Callable, Coroutine, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from appliance.base.errors import PlcProtocolError
from drivers.plc.modbus_transport import ModbusTransport
from drivers.plc.register_map import RegisterMap, from_registers
from drivers.plc.settings import ModbusPlcSettings

log = logging.getLogger("drivers.plc.modbus_server")

T = TypeVar("T")


@dataclass(frozen=True)
class Access:
    """One access to the image, as pymodbus's SimDevice action sees it before it answers: ``registers`` is the
    image from ``start_address`` (change it to change the answer), ``values`` what a write sets (None: a read)."""

    function_code: int
    start_address: int
    address: int
    count: int
    registers: list[int]
    values: list[int] | list[bool] | None

    @property
    def span(self) -> range:
        return range(self.address, self.address + self.count)


Action = Callable[[Access], Awaitable[ExcCodes | None]]
# A write of the whole encoder_count: (host monotonic time of its arrival, the raw count).
EncoderListener = Callable[[float, int], None]

_READ_CODE = 3
_WRITE_CODE = 16
_START_TIMEOUT_S = 10.0
_LOG_FIRST, _LOG_EVERY = 5, 100  # refused writes: the first few logged, then every hundredth


def plc_addresses(rmap: RegisterMap) -> frozenset[int]:
    """The addresses a PLC client may write: the registers the map gives to the PLC and every slot's ack."""
    out = {a for r in rmap.registers if r.writer == "plc" for a in range(r.address, r.address + r.width)}
    box = rmap.mailbox
    out |= {box.address(slot, "ack") for slot in range(box.slots)}
    return frozenset(out)


class ServerLoop:
    """A pymodbus TCP server of a fresh image of ``size`` holding registers (0-based protocol addresses, every
    device id answered), run by ``run`` on an asyncio loop of the calling thread until ``halt``. Shared by the
    appliance's server and the simulated PLC (``simulator/plc.py``)."""

    def __init__(self, host: str, port: int, size: int, action: Action) -> None:
        self.host = host
        self.port = port  # 0: any free port, known once listening
        self.size = size
        self.action = action
        self.loop: asyncio.AbstractEventLoop | None = None
        self.server: ModbusTcpServer | None = None
        self._stop: asyncio.Event | None = None

    def run(
        self,
        ready: Callable[[], None],
        setup: Callable[[], Awaitable[None]] | None = None,
        task: Callable[[], Coroutine[Any, Any, None]] | None = None,
    ) -> None:
        """Listen, await ``setup``, start ``task``, call ``ready``, then serve until ``halt``. Raises what listening
        raises (pymodbus: RuntimeError when the port cannot be had)."""
        loop = asyncio.new_event_loop()
        self.loop = loop
        try:
            loop.run_until_complete(self._main(ready, setup, task))
        finally:
            pending = [t for t in asyncio.all_tasks(loop) if not t.done()]
            for waiting in pending:
                waiting.cancel()
            if pending:
                loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            loop.run_until_complete(loop.shutdown_asyncgens())
            loop.close()
            self.loop = None
            self.server = None

    async def _main(
        self,
        ready: Callable[[], None],
        setup: Callable[[], Awaitable[None]] | None,
        task: Callable[[], Coroutine[Any, Any, None]] | None,
    ) -> None:
        self._stop = asyncio.Event()
        device = SimDevice(
            id=0,  # answers every device id
            simdata=[SimData(address=0, count=self.size, values=0, datatype=DataType.REGISTERS)],
            action=self._dispatch,
        )
        server = ModbusTcpServer(device, address=(self.host, self.port))
        await server.serve_forever(background=True)  # RuntimeError when it cannot listen
        self.port = server.transport.sockets[0].getsockname()[1]  # type: ignore[attr-defined]
        self.server = server
        running: asyncio.Task[None] | None = None
        try:
            if setup is not None:
                await setup()
            if task is not None:
                running = asyncio.create_task(task())
            ready()
            await self._stop.wait()
        finally:
            if running is not None:
                running.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await running
            self.server = None
            await server.shutdown()

    async def _dispatch(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        return await self.action(Access(function_code, start_address, address, count, registers, set_values))

    def halt(self) -> None:
        """Stop serving (any thread); ``run`` returns."""
        loop, stop = self.loop, self._stop
        if loop is not None and stop is not None:
            with contextlib.suppress(RuntimeError):  # the loop is closed already
                loop.call_soon_threadsafe(stop.set)

    @property
    def running(self) -> bool:
        return self.loop is not None and self.server is not None

    def call(self, coro: Coroutine[Any, Any, T], timeout_s: float) -> T:
        """Run ``coro`` on the server's loop from another thread (``RuntimeError`` when it is not running)."""
        loop = self.loop
        if loop is None or self.server is None:
            coro.close()
            raise RuntimeError("the Modbus server is not running")
        return asyncio.run_coroutine_threadsafe(coro, loop).result(timeout=timeout_s)

    async def get(self, address: int, count: int) -> list[int]:
        server = self._require()
        return [int(v) for v in await server.async_getValues(0, _READ_CODE, address, count)]

    async def set(self, address: int, values: list[int]) -> None:
        await self._require().async_setValues(0, _WRITE_CODE, address, values)

    def _require(self) -> ModbusTcpServer:
        if self.server is None:
            raise RuntimeError("the Modbus server is not running")
        return self.server


class ModbusServerTransport(ModbusTransport):
    role = "server"

    def __init__(self, settings: ModbusPlcSettings, register_map: RegisterMap) -> None:
        super().__init__(settings, register_map)
        self._writable = plc_addresses(register_map)
        enc = register_map.register("encoder_count")
        self._encoder_reg = enc
        self._encoder = range(enc.address, enc.address + enc.width)
        self._names = {a: r.name for r in register_map.registers for a in range(r.address, r.address + r.width)}
        # The PLC's registers of more than one word: written whole, in one request, or not at all.
        self._whole = [
            (r.name, range(r.address, r.address + r.width))
            for r in register_map.registers
            if r.writer == "plc" and r.width > 1
        ]
        self._encoder_listeners: list[EncoderListener] = []
        self._lock = threading.Lock()
        self._plc_wrote_at: float | None = None  # guarded by _lock
        self._encoder_at: float | None = None
        self._refused = 0
        self._own = False  # the link's own access is running on the loop (no client request in between)
        self._srv = ServerLoop(settings.host, settings.port, register_map.size, self._action)
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    @property
    def port(self) -> int:
        return self._srv.port

    @property
    def where(self) -> str:
        return f"Modbus server {self.settings.host}:{self.port} (the PLC is its client)"

    # ------------------------------------------------------------------------------- lifecycle

    def open(self) -> None:
        if self._thread is not None and self._thread.is_alive():
            return
        self._ready.clear()
        self._error = None
        self._thread = threading.Thread(target=self._thread_main, name="gangue-modbus-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(_START_TIMEOUT_S):
            raise OSError(f"the Modbus server did not start within {_START_TIMEOUT_S:g} s")
        if self._error is not None:
            self._thread.join(5)
            self._thread = None
            cause = self._error.__cause__ or self._error
            errno = getattr(cause, "errno", None)
            raise OSError(errno, f"cannot listen on {self.settings.host}:{self.settings.port}: {cause}")
        log.info("serving the mailbox on %s:%d", self.settings.host, self.port)

    def close(self) -> None:
        """After a failed cycle the server keeps serving (its clients stay connected); a dead loop is cleared
        so that ``open`` starts it again."""
        if self._thread is not None and not self._thread.is_alive():
            self._thread = None

    def shutdown(self) -> None:
        self._srv.halt()
        if self._thread is not None:
            self._thread.join(10)
        self._thread = None

    # --------------------------------------------------------------------------------- the PLC

    def present(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        with self._lock:
            at = self._plc_wrote_at
        return at is not None and now - at <= self.settings.plc_timeout_s

    @property
    def refused_writes(self) -> int:
        """Client writes refused: they touched a register the map gives to the appliance, or part of one of the PLC's
        32-bit registers."""
        with self._lock:
            return self._refused

    def add_encoder_listener(self, listener: EncoderListener) -> None:
        """Call ``listener(arrived, count)`` on the server's thread for each write of the whole ``encoder_count``
        (before the write is answered: it must return at once)."""
        self._encoder_listeners.append(listener)

    # ------------------------------------------------------------------------------ the image

    def read(self, address: int, count: int) -> list[int]:
        return self._call(self._get(address, count), f"read of {count} register(s) at {address}")

    def write(self, address: int, values: list[int]) -> None:
        self._call(self._set(address, values), f"write of {len(values)} register(s) at {address}")

    async def _get(self, address: int, count: int) -> list[int]:
        self._own = True
        try:
            return await self._srv.get(address, count)
        finally:
            self._own = False

    async def _set(self, address: int, values: list[int]) -> None:
        self._own = True
        try:
            await self._srv.set(address, values)
        finally:
            self._own = False

    def _call(self, coro: Coroutine[Any, Any, T], what: str) -> T:
        try:
            return self._srv.call(coro, self.settings.timeout_s)
        except RuntimeError as exc:
            raise PlcProtocolError(f"{what}: {exc}", backend="modbus") from exc
        except TimeoutError as exc:
            raise PlcProtocolError(f"{what}: the server's loop did not answer", backend="modbus") from exc
        except TypeError as exc:  # pymodbus: an address outside the image
            raise PlcProtocolError(f"{what}: {exc}", backend="modbus") from exc

    # ---------------------------------------------------------------------------- server thread

    def _thread_main(self) -> None:
        try:
            self._srv.run(self._ready.set)
        except BaseException as exc:  # reported by open() when it happens before listening
            if not self._ready.is_set():
                self._error = exc
            else:
                log.exception("the Modbus server stopped")
        finally:
            self._ready.set()

    async def _action(self, a: Access) -> ExcCodes | None:
        """Every access, before pymodbus answers it: the writers of the map, the PLC's presence, a stale encoder."""
        if self._own:
            return None
        now = time.monotonic()
        if a.values is not None:
            foreign = next((n for n in a.span if n not in self._writable), None)
            if foreign is not None:
                self._refuse(a.address, a.count, foreign)
                return ExcCodes.ILLEGAL_ADDRESS
            torn = next((name for name, regs in self._whole if _partly(regs, a.span)), None)
            if torn is not None:
                self._refuse(a.address, a.count, torn=torn)
                return ExcCodes.ILLEGAL_ADDRESS
            counted = a.span.start <= self._encoder.start and self._encoder.stop <= a.span.stop
            with self._lock:
                self._plc_wrote_at = now
                if counted:
                    self._encoder_at = now
            if counted and self._encoder_listeners:
                self._announce_count(now, a.values[self._encoder.start - a.address : self._encoder.stop - a.address])
            return None
        if a.span and all(n in self._encoder for n in a.span):  # the counter alone: what a Modbus encoder polls
            with self._lock:
                at = self._encoder_at
            if at is None or now - at > self.settings.encoder_timeout_s:
                return ExcCodes.DEVICE_FAILURE  # the PLC does not write the counter: not a stopped belt
        return None

    def _announce_count(self, arrived: float, words: Sequence[int | bool]) -> None:
        reg = self._encoder_reg
        count = from_registers([int(w) for w in words], reg.type, self.settings.word_order)
        for listener in self._encoder_listeners:
            try:
                listener(arrived, count)
            except Exception:  # a listener's bug must not take the server down
                log.exception("encoder_count listener failed")

    def _refuse(self, address: int, count: int, foreign: int | None = None, torn: str | None = None) -> None:
        with self._lock:
            self._refused += 1
            n = self._refused
        if n <= _LOG_FIRST or n % _LOG_EVERY == 0:
            if torn is not None:
                reg = self.map.register(torn)
                why = (
                    f"it writes part of {torn} (registers {reg.address}-{reg.address + reg.width - 1}), which the "
                    "PLC writes whole, in one request"
                )
            else:
                assert foreign is not None
                name = self._names.get(foreign) or self._slot_field(foreign) or "reserved"
                why = f"register {foreign} ({name}) is not the PLC's to write"
            log.warning("PLC write of %d register(s) at %d refused: %s (%d refused so far)", count, address, why, n)

    def _slot_field(self, address: int) -> str | None:
        box = self.map.mailbox
        if not box.base_address <= address < box.end_address:
            return None
        slot, offset = divmod(address - box.base_address, box.stride)
        field = next((f.name for f in box.fields if f.offset <= offset < f.offset + f.width), "spare")
        return f"slot {slot} {field}"


def _partly(regs: range, span: range) -> bool:
    """``span`` holds some of ``regs``, not all."""
    inside = sum(1 for n in regs if n in span)
    return 0 < inside < len(regs)
