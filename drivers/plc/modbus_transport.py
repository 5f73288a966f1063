"""Where the Modbus registers of the map live, and how the Modbus link reads and writes them.

``ModbusPlcLink`` (``drivers.plc.modbus``) runs one handshake, one outbox and one journal whatever the
role; only this layer differs, chosen by ``plc.modbus.role`` through ``drivers.plc.base.transports`` (a
registry, like the backends of ``drivers/``):

- ``client`` (``ModbusClientTransport``, here): the PLC hosts the registers in its Modbus TCP server and
  the appliance connects to ``plc.modbus.host:port``. The PLC is there while the connection is up.
- ``server`` (``drivers.plc.modbus_server``): the appliance hosts the registers in a pymodbus TCP
  server listening on ``plc.modbus.host:port``, and the PLC is the Modbus client (a PLC without a
  Modbus server, such as a Rockwell Logix controller). The PLC is there while it writes its registers.

A transport is used from the link thread only (``present`` and the counters from any thread).
"""

from __future__ import annotations

import socket
from abc import ABC, abstractmethod

from pymodbus.client import ModbusTcpClient

from appliance.base.errors import PlcProtocolError
from drivers.plc.base import transports
from drivers.plc.register_map import RegisterMap
from drivers.plc.settings import ModbusPlcSettings


def connect_client(client: ModbusTcpClient, host: str, port: int, timeout_s: float) -> None:
    """Open the client's socket ourselves so the caller gets the OSError (with errno).

    ``ModbusTcpClient.connect`` logs and swallows it; it then reuses an already set ``socket``.
    """
    client.close()
    sock = socket.create_connection((host, port), timeout=timeout_s)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # small request/response frames
    client.socket = sock


class ModbusTransport(ABC):
    """The register image of the map, reachable with ``read`` and ``write``."""

    role = "abstract"

    def __init__(self, settings: ModbusPlcSettings, register_map: RegisterMap) -> None:
        self.settings = settings
        self.map = register_map

    @property
    @abstractmethod
    def where(self) -> str:
        """Names the other side in log lines: ``PLC HOST:PORT`` or the server's address."""

    @abstractmethod
    def open(self) -> None:
        """Connect, or start serving; ``OSError`` when it cannot (the link retries with backoff)."""

    @abstractmethod
    def present(self, now: float | None = None) -> bool:
        """Whether the PLC is there (connected; or, as the server, writing its registers)."""

    @abstractmethod
    def read(self, address: int, count: int) -> list[int]:
        """``count`` holding registers from ``address``; ``PlcProtocolError`` or ``OSError`` on failure."""

    @abstractmethod
    def write(self, address: int, values: list[int]) -> None:
        """The registers from ``address``, in one request (one write to the image)."""

    @abstractmethod
    def close(self) -> None:
        """After a failed cycle: drop what may be broken (``open`` comes next)."""

    def shutdown(self) -> None:
        """At the link's shutdown: close everything."""
        self.close()


class ModbusClientTransport(ModbusTransport):
    """The appliance as Modbus TCP client of the PLC's server (synchronous pymodbus client)."""

    role = "client"

    def __init__(self, settings: ModbusPlcSettings, register_map: RegisterMap) -> None:
        super().__init__(settings, register_map)
        mb = settings
        self._client = ModbusTcpClient(mb.host, port=mb.port, timeout=mb.timeout_s, retries=mb.retries, name="plc")
        self._open = False

    @property
    def where(self) -> str:
        return f"PLC {self.settings.host}:{self.settings.port}"

    def open(self) -> None:
        mb = self.settings
        connect_client(self._client, mb.host, mb.port, mb.timeout_s)
        self._open = True

    def present(self, now: float | None = None) -> bool:
        return self._open

    def read(self, address: int, count: int) -> list[int]:
        rr = self._client.read_holding_registers(address, count=count, device_id=self.settings.device_id)
        if rr.isError():
            raise PlcProtocolError(f"read of {count} register(s) at {address} refused: {rr}", backend="modbus")
        regs = list(rr.registers)
        if len(regs) < count:
            raise PlcProtocolError(f"read at {address}: asked {count} registers, got {len(regs)}", backend="modbus")
        return regs[:count]

    def write(self, address: int, values: list[int]) -> None:
        # Function 16 even for one register: the PLC program then needs only functions 3 and 16.
        rr = self._client.write_registers(address, values, device_id=self.settings.device_id)
        if rr.isError():
            raise PlcProtocolError(f"write of {len(values)} register(s) at {address} refused: {rr}", backend="modbus")

    def close(self) -> None:
        self._open = False
        self._client.close()


def open_transport(settings: ModbusPlcSettings, register_map: RegisterMap) -> ModbusTransport:
    """The transport of ``settings.role`` (not opened yet)."""
    return transports.load(settings.role)(settings, register_map)
