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
    backend: str = setting(
        "modbus",
        doc="Encoder source backend: modbus (PLC register, polled), can (CAN node) or plc_server (the count the PLC "
        "writes into the appliance's Modbus server, plc.modbus.role server; modbus at that server's address means it)",
    )
    poll_hz: float = setting(200.0, doc="Encoder polling rate", min=1, max=5000)
    max_sample_uncertainty_s: float = setting(
        0.0025,
        doc="Samples whose timestamp uncertainty (a polled one's round trip / 2) exceeds this are not used",
        min=0,
    )
    max_sample_uncertainty_mm: float = setting(
        2.5,
        doc="A frame's count comes only from samples whose timestamp uncertainty x the belt speed is at most "
        "this much belt travel (else stale_encoder)",
        min=0,
    )
    plc_write_latency_s: float = setting(
        0.002,
        doc="plc_server: the longest time from the PLC's reading of its counter to its write of encoder_count reaching "
        "the appliance, for a write as quick as the others (one later than the last 0.1 s of writes say adds what "
        "it is late): the samples' timestamp uncertainty; 2 ms, as certain as a polled sample must be "
        "(max_sample_uncertainty_s): set your PLC's scan and send time",
        min=0,
    )
    own_process: bool = setting(
        False,
        doc="Poll the Modbus encoder in a process of its own, whose timestamps never wait for the interpreter "
        "lock that the matching threads hold (CAN frames carry the kernel's timestamps). Off: side by side at 10 "
        "targets a second on two cores it acked no more targets than the in-process poller, and it costs a "
        "process (docs/operations.md, Fast belts)",
    )
    modbus: ModbusEndpoint = field(default_factory=ModbusEndpoint)
    can: CanEncoderSettings = field(default_factory=CanEncoderSettings)
