"""Settings of the PLC link: the Modbus TCP endpoint and mailbox, the CAN bus and its frames."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from appliance.base.paths import CONFIG_DIR
from appliance.base.settings import setting
from appliance.base.storage import StorageSettings

BUILTIN_REGISTER_MAP = CONFIG_DIR / "modbus_map.yaml"
BUILTIN_DBC = CONFIG_DIR / "gangue.dbc"

WordOrder = Literal["ABCD", "CDAB"]


@dataclass(frozen=True)
class ModbusEndpoint:
    host: str = setting("127.0.0.1", doc="PLC address")
    port: int = setting(502, doc="Modbus TCP port", min=1, max=65535)
    device_id: int = setting(1, doc="Modbus unit / device id", min=0, max=255)
    timeout_s: float = setting(0.5, doc="Timeout of one Modbus request", min=0.01, max=30)
    word_order: WordOrder = setting("ABCD", doc="Order of the two 16-bit words of 32-bit values")
    register_map: Path = setting(BUILTIN_REGISTER_MAP, doc="Register map YAML shared with the PLC program")


@dataclass(frozen=True)
class CanBusSettings:
    interface: str = setting("socketcan", doc="python-can interface: socketcan in production, virtual in tests")
    channel: str = setting("can0", doc="CAN channel (socketcan: the network interface; virtual: any name)")
    bitrate: int = setting(
        0, doc="Bit rate passed to the interface; 0 = leave it as configured (socketcan: ip link)", min=0
    )
    dbc: Path = setting(BUILTIN_DBC, doc="DBC file describing the frames, shared with the PLC program")
    reopen_delay_s: float = setting(0.2, doc="First delay before re-opening the bus after bus-off", min=0.01)
    reopen_delay_max_s: float = setting(5.0, doc="Re-open delay cap (exponential backoff)", min=0.01)


@dataclass(frozen=True)
class ModbusPlcSettings(ModbusEndpoint):
    host: str = setting(
        "127.0.0.1",
        doc="role client: the PLC's address; role server: the address the appliance listens on (0.0.0.0: all)",
    )
    port: int = setting(502, doc="Modbus TCP port (of the PLC, or the one the appliance listens on)", min=1, max=65535)
    role: str = setting(
        "client",
        doc="client: the PLC hosts the registers (its Modbus server), the appliance connects; server: the appliance "
        "hosts them and the PLC is the Modbus client (a PLC without a Modbus server)",
    )
    # Role server: the PLC is there while it writes; encoder_count read alone and unwritten for encoder_timeout_s is
    # answered with a device failure, so a Modbus encoder reading it reports a dead link, not a stopped belt.
    plc_timeout_s: float = setting(1.0, doc="role server: a PLC silent this long is away (nothing written)", min=0.05)
    encoder_timeout_s: float = setting(0.25, doc="role server: encoder_count older is a device failure", min=0.01)
    retries: int = setting(2, doc="Retries of one request before the link counts as down", min=0, max=20)
    reconnect_delay_s: float = setting(0.2, doc="First reconnect delay", min=0.01)
    reconnect_delay_max_s: float = setting(5.0, doc="Reconnect delay cap (exponential backoff)", min=0.01)
    heartbeat_period_s: float = setting(0.5, doc="Heartbeat register increment period", min=0.05, max=60)
    ack_poll_s: float = setting(0.01, doc="How often mailbox acknowledgements are read", min=0.001, max=5)


@dataclass(frozen=True)
class CanPlcSettings(CanBusSettings):
    window: int = setting(4, doc="Targets sent and not yet acknowledged at a time", min=1, max=64)
    ack_timeout_s: float = setting(0.25, doc="A target not acknowledged after this long is sent again", min=0.001)
    heartbeat_period_s: float = setting(0.1, doc="Appliance heartbeat frame period", min=0.01, max=60)
    plc_timeout_s: float = setting(
        1.0, doc="No PLC heartbeat frame for this long: the link counts as down", min=0.05, max=60
    )


@dataclass(frozen=True)
class PlcSettings:
    backend: str = setting("modbus", doc="PLC link backend: modbus (TCP mailbox) or can (DBC frames)")
    outbox_limit: int = setting(256, doc="Targets queued for the PLC; beyond this the oldest is dropped", min=1)
    max_target_age_s: float = setting(
        5.0,
        doc="A queued target older than this (since its sorting image) has passed the robot: dropped, with the "
        "targets_dropped fault bit and a counter",
        min=0.05,
    )
    journal: bool = setting(
        True,
        doc="Journal unacknowledged targets under state_dir and replay them after a restart; a target is "
        "written to the PLC only once its journal record is on disk",
    )
    # A full disk is freed by retention or an operator within seconds to minutes: retry soon, then every 5 s.
    journal_retry_s: float = setting(
        0.1, doc="First wait before a failed journal write is retried (reopen and compaction)", min=0.001, max=60
    )
    journal_retry_max_s: float = setting(
        5.0, doc="Cap of the journal retry wait (exponential backoff)", min=0.001, max=600
    )
    journal_storage: StorageSettings = field(default_factory=StorageSettings)
    modbus: ModbusPlcSettings = field(default_factory=ModbusPlcSettings)
    can: CanPlcSettings = field(default_factory=CanPlcSettings)
