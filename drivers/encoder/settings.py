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
    max_sample_uncertainty_mm: float = setting(
        2.5,
        doc="A frame's count comes only from samples whose timestamp uncertainty x the belt speed is at most "
        "this much belt travel (else stale_encoder)",
        min=0,
    )
    own_process: bool = setting(
        False,
        doc="Poll the Modbus encoder in a process of its own, whose timestamps never wait for the interpreter "
        "lock that the matching threads hold (CAN frames carry the kernel's timestamps). Off: after a restart "
        "of the service a target was found about 110 mm from its prediction in 2 of 5 runs with it, refused "
        "as far_from_prediction (cause not yet found)",
    )
    modbus: ModbusEndpoint = field(default_factory=ModbusEndpoint)
    can: CanEncoderSettings = field(default_factory=CanEncoderSettings)
