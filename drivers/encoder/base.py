"""Encoder source base class (python-can ``BusABC`` style: public methods here, ``_read`` per backend)."""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass

from appliance.base.errors import EncoderError, GangueError
from appliance.base.registry import BackendRegistry
from drivers.encoder.settings import EncoderSettings


@dataclass(frozen=True)
class EncoderSample:
    """A raw encoder count and the host monotonic time at which it was valid."""

    host_time: float
    count: int
    # Half the request round trip for a polled source: how far off host_time may be. Samples above the
    # configured bound are not used (an overloaded host must not turn into a wrong grasp position).
    uncertainty_s: float = 0.0


class EncoderSource(ABC):
    """Reads the belt encoder. ``read`` returns one sample; ``shutdown`` is safe to call twice."""

    backend_name = "abstract"
    # True where the source keeps the pace itself (a poller process): the caller reads as fast as samples come.
    self_paced = False

    def __init__(self, settings: EncoderSettings) -> None:
        self.settings = settings
        self._closed = False
        self._lock = threading.Lock()

    def read(self) -> EncoderSample:
        if self._closed:
            raise EncoderError("encoder source is shut down", backend=self.backend_name)
        try:
            return self._read()
        except GangueError:
            raise
        except OSError as exc:
            raise EncoderError(f"read failed: {exc}", backend=self.backend_name, errno=exc.errno) from exc

    def shutdown(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._shutdown()

    def counters(self) -> dict[str, int]:
        """Health counters of the source (e.g. CAN: frames, malformed, bus_errors, reopens); {} if none."""
        return {}

    @abstractmethod
    def _read(self) -> EncoderSample: ...

    def _shutdown(self) -> None:  # noqa: B027 - optional hook
        pass


registry: BackendRegistry[EncoderSource] = BackendRegistry(
    "encoder",
    {
        "modbus": "drivers.encoder.modbus:ModbusEncoder",
        "can": "drivers.encoder.can:CanEncoder",
        "plc_server": "drivers.encoder.plc_server:PlcServerEncoder",
    },
)


def open_encoder(settings: EncoderSettings) -> EncoderSource:
    if settings.own_process and settings.backend == "modbus":
        from drivers.encoder.poller import ProcessPolledEncoder

        return ProcessPolledEncoder(settings)
    return registry.load(settings.backend)(settings)
