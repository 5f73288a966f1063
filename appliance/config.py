"""The appliance configuration: one frozen dataclass per section, loaded from YAML at one boundary.

``config/appliance.example.yaml`` documents every key; a test checks that each key here appears
there, so the two cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from appliance.base.errors import ConfigError
from appliance.base.settings import build, setting
from appliance.locator.settings import LocatorSettings
from appliance.spool import SpoolSettings
from appliance.tracker import TrackingSettings
from drivers.camera.settings import CameraSettings, check_camera_settings
from drivers.encoder.settings import EncoderSettings
from drivers.plc.settings import PlcSettings

DEFAULT_STATE_DIR = Path("/var/lib/gangue/state")


@dataclass(frozen=True)
class CalibrationSettings:
    file: Path = setting(doc="Sorting calibration YAML (homography, intrinsics, encoder scale, camera offset)")


@dataclass(frozen=True)
class HttpSettings:
    enabled: bool = setting(True, doc="Serve /metrics (Prometheus text) and /health (JSON) over HTTP")
    host: str = setting("127.0.0.1", doc="Address the health/metrics endpoint binds to (loopback by default)")
    port: int = setting(9310, doc="Port of the health/metrics endpoint (0: any free port, logged)", min=0, max=65535)


@dataclass(frozen=True)
class ServiceSettings:
    http: HttpSettings = field(default_factory=HttpSettings)
    watchdog_stall_s: float = setting(
        10.0,
        doc="A pipeline thread that has not come round its loop for this long counts as hung: the systemd "
        "watchdog pings stop (and systemd restarts the service)",
        min=0.1,
    )
    ready_timeout_s: float = setting(
        10.0,
        doc="At start, wait up to this long for the PLC link before READY=1 (STATUS then says what is degraded)",
        min=0,
    )
    drain_timeout_s: float = setting(
        10.0,
        doc="On SIGTERM: time to finish the targets in flight and flush the PLC outbox; what is left stays "
        "journalled and claimed for the next start",
        min=0,
    )
    max_queued_captures: int = setting(
        4,
        doc="Captures waiting for the locator; a trigger beyond this refuses its targets (overload): each holds "
        "a frame, and a longer queue would only age targets towards the robot",
        min=1,
    )


@dataclass(frozen=True)
class ApplianceConfig:
    spool: SpoolSettings
    calibration: CalibrationSettings
    tracking: TrackingSettings = field(default_factory=TrackingSettings)
    encoder: EncoderSettings = field(default_factory=EncoderSettings)
    camera: CameraSettings = field(default_factory=CameraSettings)
    locator: LocatorSettings = field(default_factory=LocatorSettings)
    plc: PlcSettings = field(default_factory=PlcSettings)
    service: ServiceSettings = field(default_factory=ServiceSettings)
    state_dir: Path = setting(
        DEFAULT_STATE_DIR, doc="Persistent state of the appliance (the PLC delivery journal); must be writable"
    )
    classes: dict[str, int] = setting(
        factory=lambda: {"gangue": 1, "coal": 2}, doc="Class name -> class code written to the PLC"
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = setting("INFO", doc="Log level")


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> ApplianceConfig:
    """Load and validate a configuration file. ``overrides`` is merged over the file (deep)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:  # a binary/corrupt file is unreadable too
        raise ConfigError(str(path), "", f"cannot read: {getattr(exc, 'strerror', None) or exc}") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(str(path), "", f"not valid YAML: {exc}") from exc
    return config_from_dict(data, file=str(path), base_dir=path.parent, overrides=overrides)


def config_from_dict(
    data: Any, *, file: str, base_dir: Path | None = None, overrides: dict[str, Any] | None = None
) -> ApplianceConfig:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(file, "", f"top level must be a mapping, got {type(data).__name__}")
    if overrides:
        data = deep_merge(data, overrides)
    config = build(ApplianceConfig, data, file=file, base_dir=base_dir)
    _cross_check(config, file)
    return config


def _cross_check(config: ApplianceConfig, file: str) -> None:
    check_camera_settings(config.camera, file)
    if config.plc.modbus.reconnect_delay_max_s < config.plc.modbus.reconnect_delay_s:
        raise ConfigError(file, "plc.modbus.reconnect_delay_max_s", "must be >= plc.modbus.reconnect_delay_s")
    for section, bus in (("plc.can", config.plc.can), ("encoder.can", config.encoder.can)):
        if bus.reopen_delay_max_s < bus.reopen_delay_s:
            raise ConfigError(file, f"{section}.reopen_delay_max_s", f"must be >= {section}.reopen_delay_s")
    lo, hi = config.locator.geometry.scale_range
    if not 0 < lo < hi:
        raise ConfigError(file, "locator.geometry.scale_range", f"need 0 < low < high, got [{lo}, {hi}]")
    for name, code in config.classes.items():
        if not 0 <= code <= 0xFFFF:
            raise ConfigError(file, f"classes.{name}", f"class code must fit 16 bits, got {code}")


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out
