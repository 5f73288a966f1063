"""Settings of the encoder source (polled Modbus register or CAN node)."""

from __future__ import annotations

from dataclasses import dataclass, field

from appliance.base.settings import setting
from drivers.plc.settings import CanBusSettings, ModbusEndpoint


@dataclass(frozen=True)
class CanEncoderSettings(CanBusSettings):
    timeout_s: float = setting(
        0.2, doc="No encoder frame for this long: read() raises 'stale' (link dead, not a stopped belt)", min=0.001
    )


@dataclass(frozen=True)
class EncoderSettings:
    backend: str = setting("modbus", doc="Encoder source backend: modbus (PLC register, polled) or can (CAN node)")
    poll_hz: float = setting(200.0, doc="Encoder polling rate", min=1, max=5000)
    max_sample_uncertainty_s: float = setting(
        0.0025, doc="Polled samples whose round trip / 2 exceeds this are not used (timestamp too uncertain)", min=0
    )
    # 3 mm of the 5 mm grasp budget (the locator takes about 1): at 1.65 m/s a half round trip of 1.8 ms.
    max_sample_uncertainty_mm: float = setting(
        3.0,
        doc="Samples whose round trip / 2 times the belt's speed exceeds this are not used (their position is "
        "too uncertain on a fast belt); frames without usable samples around them are refused (stale_encoder)",
        min=0,
    )
    modbus: ModbusEndpoint = field(default_factory=ModbusEndpoint)
    can: CanEncoderSettings = field(default_factory=CanEncoderSettings)
