"""Belt encoder counter read from the PLC over Modbus TCP (register ``encoder_count`` of the map).

A connection of its own, separate from the PLC link's: the encoder is polled at a few hundred hertz
and must not wait behind mailbox traffic. Each sample is timestamped at the midpoint of the request,
the best estimate of when the PLC's server copied the counter. A failed read raises ``EncoderError``;
the next read reconnects. The appliance's own server (``plc.modbus.role: server``) holds a count only as
fresh as the PLC's last write: there the ``plc_server`` backend stamps each write instead
(``drivers.encoder.plc_server``).
"""

from __future__ import annotations

import threading
import time

from pymodbus.client import ModbusTcpClient
from pymodbus.exceptions import ModbusException

from appliance.base.errors import EncoderError
from drivers.encoder.base import EncoderSample, EncoderSource
from drivers.encoder.settings import EncoderSettings
from drivers.plc.modbus import connect_client
from drivers.plc.register_map import from_registers, load_register_map


class ModbusEncoder(EncoderSource):
    backend_name = "modbus"

    def __init__(self, settings: EncoderSettings) -> None:
        super().__init__(settings)
        mb = settings.modbus
        self._reg = load_register_map(mb.register_map).register("encoder_count")
        # No pymodbus retries: a stale retry is worse than a quick error; the poller simply reads again.
        self._client = ModbusTcpClient(mb.host, port=mb.port, timeout=mb.timeout_s, retries=0, name="encoder")
        self._io_lock = threading.Lock()  # read() may be called from more than one thread

    def _read(self) -> EncoderSample:
        mb = self.settings.modbus
        with self._io_lock:
            if not self._client.connected:
                try:
                    connect_client(self._client, mb.host, mb.port, mb.timeout_s)
                except OSError as exc:
                    raise EncoderError(
                        f"cannot connect to {mb.host}:{mb.port}: {exc.strerror or exc}",
                        backend=self.backend_name,
                        errno=exc.errno,
                    ) from exc
            t_before = time.monotonic()
            try:
                rr = self._client.read_holding_registers(
                    self._reg.address, count=self._reg.width, device_id=mb.device_id
                )
            except (ModbusException, OSError) as exc:
                self._client.close()
                errno = exc.errno if isinstance(exc, OSError) else None
                raise EncoderError(
                    f"read of encoder_count at {self._reg.address} failed: {exc}",
                    backend=self.backend_name,
                    errno=errno,
                ) from exc
            t_after = time.monotonic()
            if rr.isError():
                raise EncoderError(
                    f"Modbus server {mb.host}:{mb.port} refused the read of encoder_count at {self._reg.address}: {rr}",
                    backend=self.backend_name,
                )
            regs = list(rr.registers)[: self._reg.width]
            if len(regs) != self._reg.width:
                self._client.close()
                raise EncoderError(f"short answer reading encoder_count: {regs}", backend=self.backend_name)
        count = from_registers(regs, self._reg.type, mb.word_order)
        return EncoderSample(host_time=(t_before + t_after) / 2, count=count, uncertainty_s=(t_after - t_before) / 2)

    def _shutdown(self) -> None:
        with self._io_lock:
            self._client.close()
