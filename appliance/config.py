"""The appliance configuration: one frozen dataclass per section, loaded from YAML at one boundary.

``config/appliance.example.yaml`` documents every key; a test checks that each key here appears
there, so the two cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import yaml

from appliance.base.errors import ConfigError, LocatorError
from appliance.base.net import is_loopback
from appliance.base.settings import closest, collect, setting
from appliance.base.textfile import read_problem, yaml_problem
from appliance.locator.backends import registry as locator_registry
from appliance.locator.settings import LocatorSettings
from appliance.models.runtime import OnnxSettings, matcher_name, read_manifest
from appliance.spool import SpoolSettings
from appliance.tracker import TrackingSettings
from drivers.camera.base import registry as camera_registry
from drivers.camera.settings import CameraSettings, camera_settings_errors
from drivers.encoder.base import registry as encoder_registry
from drivers.encoder.plc_server import BACKEND as PLC_SERVER_ENCODER
from drivers.encoder.plc_server import own_server
from drivers.encoder.settings import EncoderSettings
from drivers.opcua.settings import OpcUaSettings
from drivers.plc.base import registry as plc_registry
from drivers.plc.base import transports as modbus_roles
from drivers.plc.settings import PlcSettings
from drivers.telemetry.settings import TelemetrySettings, mqtt_settings_errors

DEFAULT_STATE_DIR = Path("/var/lib/gangue/state")
# Registered by the commands that offer it (simulator.delayed_locator): tests and soaks only.
DELAYED_BACKEND = "delayed"


@dataclass(frozen=True)
class CalibrationSettings:
    file: Path = setting(doc="Sorting calibration YAML (homography, intrinsics, encoder scale, camera offset)")


@dataclass(frozen=True)
class HttpAuthSettings:
    token_file: Path | None = setting(
        None,
        doc="File whose first line is the access token: a client sends 'Authorization: Bearer TOKEN', a browser "
        "opens /?token=TOKEN once (a cookie keeps it); null: no token",
    )
    basic_user: str = setting("", doc="User of HTTP basic authentication (needs service.http.tls); empty: none")
    basic_password_file: Path | None = setting(
        None, doc="File whose first line is the basic-authentication password (with basic_user)"
    )

    @property
    def configured(self) -> bool:
        return self.token_file is not None or bool(self.basic_user)

    def __post_init__(self) -> None:
        if bool(self.basic_user) != (self.basic_password_file is not None):
            raise ValueError("basic_user and basic_password_file go together: set both or neither")


@dataclass(frozen=True)
class HttpTlsSettings:
    cert_file: Path | None = setting(None, doc="PEM certificate (chain) the endpoint serves HTTPS with; null: HTTP")
    key_file: Path | None = setting(None, doc="PEM private key of cert_file")

    @property
    def configured(self) -> bool:
        return self.cert_file is not None

    def __post_init__(self) -> None:
        if (self.cert_file is None) != (self.key_file is None):
            raise ValueError("cert_file and key_file go together: set both or neither")


AUTH_KEYS = (
    "service.http.auth.token_file, or service.http.auth.basic_user and basic_password_file with "
    "service.http.tls.cert_file and key_file"
)


@dataclass(frozen=True)
class HttpSettings:
    enabled: bool = setting(True, doc="Serve /metrics (Prometheus text), /health (JSON) and the live view over HTTP")
    host: str = setting(
        "127.0.0.1", doc="Address the endpoint binds to (loopback by default; beyond it only with auth configured)"
    )
    port: int = setting(9310, doc="Port of the endpoint (0: any free port, logged)", min=0, max=65535)
    auth: HttpAuthSettings = field(default_factory=HttpAuthSettings)
    tls: HttpTlsSettings = field(default_factory=HttpTlsSettings)

    def __post_init__(self) -> None:
        if self.auth.basic_user and not self.tls.configured:
            raise ValueError(
                "auth.basic_user: basic authentication sends the password as it is: it needs "
                "service.http.tls.cert_file and key_file"
            )
        if not is_loopback(self.host) and not self.auth.configured:
            raise ValueError(
                f"host {self.host!r} is beyond loopback and the endpoint serves what the cameras see: set {AUTH_KEYS}"
            )


@dataclass(frozen=True)
class LiveViewSettings:
    enabled: bool = setting(True, doc="Serve the live view at / on the HTTP endpoint: status, rates, the last targets")
    targets: int = setting(
        20, doc="Targets the live view keeps in memory with their images, newest first", min=1, max=500
    )
    max_mb: float = setting(
        64.0, doc="Memory for the images the live view keeps: beyond it the oldest targets go first", min=1
    )
    save_images: Literal["none", "failed", "all"] = setting(
        "none", doc="Images written to save_dir: none, those of targets not located (failed), or all"
    )
    save_dir: Path | None = setting(None, doc="Where saved images go; null: <state_dir>/images")
    save_max_mb: float = setting(500.0, doc="Retention of save_dir: the oldest files go beyond this size", min=1)
    save_max_age_days: float = setting(7.0, doc="Retention of save_dir: files older than this go", min=0.001)


@dataclass(frozen=True)
class ServiceSettings:
    http: HttpSettings = field(default_factory=HttpSettings)
    live_view: LiveViewSettings = field(default_factory=LiveViewSettings)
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
    # One: a second worker locates beside the first on two cores, but starves the encoder and grab threads of the
    # interpreter lock (stale_encoder refusals); on a machine with cores to spare, more.
    locate_workers: int = setting(
        1,
        doc="Threads locating captures side by side (each one target at a time); the targets of one capture "
        "can go to two workers",
        min=1,
        max=16,
    )
    prepare_thread_locates: bool = setting(
        True,
        doc="The preparation thread locates a capture that waits for a locate worker before it prepares the next "
        "target (a target it leaves unprepared is prepared by its capture): with one core per locator call, "
        "both cores serve the sorting-time path when that is behind",
    )
    # The interpreter's 5 ms default lets a thread busy in Python hold the encoder and grab threads off that long.
    gil_switch_interval_ms: float = setting(
        1.0,
        doc="How long a Python thread may run before one waiting for the interpreter lock gets it "
        "(sys.setswitchinterval, process-wide, set at start): shorter keeps encoder samples and triggers on "
        "time beside the matching threads, at a little more switching",
        min=0.05,
        max=100.0,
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
    telemetry: TelemetrySettings = field(default_factory=TelemetrySettings)
    opcua: OpcUaSettings = field(default_factory=OpcUaSettings)
    state_dir: Path = setting(
        DEFAULT_STATE_DIR, doc="Persistent state of the appliance (the PLC delivery journal); must be writable"
    )
    classes: dict[str, int] = setting(
        factory=lambda: {"gangue": 1, "coal": 2}, doc="Class name -> class code written to the PLC"
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = setting("INFO", doc="Log level")
    log_target: Literal["auto", "journal", "stderr"] = setting(
        "auto",
        doc="auto: journal entries with fields (TARGET_ID, REASON) when stderr is systemd's journal, else plain "
        "lines on stderr; journal or stderr: always that",
    )
    log_journal_socket: Path = setting(
        Path("/run/systemd/journal/socket"), doc="journald's native socket (a journal namespace has its own)"
    )


def load_config(path: str | Path, overrides: dict[str, Any] | None = None) -> ApplianceConfig:
    """Load and validate a configuration file. ``overrides`` is merged over the file (deep).

    Every error of the file is found before raising: the ConfigError lists them all (``errors``)."""
    path = Path(path)
    return config_from_dict(read_config_file(path), file=str(path), base_dir=path.parent, overrides=overrides)


def read_config_file(path: Path) -> Any:
    """The parsed YAML of ``path`` (not yet validated); ConfigError if unreadable or not YAML."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:  # a binary/corrupt file is unreadable too
        raise ConfigError(str(path), "", f"cannot read: {read_problem(exc)}") from exc
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(str(path), "", f"not valid YAML: {yaml_problem(exc)}") from exc
    except (ValueError, RecursionError) as exc:  # an integer beyond Python's digit limit, nesting beyond the stack
        raise ConfigError(str(path), "", f"not a usable YAML document: {str(exc) or type(exc).__name__}") from exc


def config_from_dict(
    data: Any, *, file: str, base_dir: Path | None = None, overrides: dict[str, Any] | None = None
) -> ApplianceConfig:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(file, "", f"top level must be a mapping, got {type(data).__name__}")
    if overrides:
        data = deep_merge(data, overrides)
    errors: list[ConfigError] = []
    config = collect(ApplianceConfig, data, file=file, base_dir=base_dir, errors=errors)
    checked = _Checked.of(config, data, file, base_dir)
    # A check across keys is left out where one of its keys is bad already (it would judge a default).
    bad = {e.key for e in errors}
    for keys, error in [*_cross_check(checked, file), *_name_check(checked, file)]:
        if not any(_overlaps(k, b) for k in keys for b in bad):
            errors.append(error)
    if errors or config is None:
        raise ConfigError.combine(errors)
    if own_server(config.encoder, config.plc):  # the count is the PLC's writes into this server: stamp them
        config = replace(config, encoder=replace(config.encoder, backend=PLC_SERVER_ENCODER))
    return config


Check = tuple[tuple[str, ...], ConfigError]  # the keys a check reads, and its error


@dataclass(frozen=True)
class _Checked:
    """The sections the checks across keys and the name checks read: those of the configuration, or, when
    it could not be built (a required key missing), each section built alone, so its checks still run."""

    camera: CameraSettings
    encoder: EncoderSettings
    locator: LocatorSettings
    plc: PlcSettings
    telemetry: TelemetrySettings
    classes: dict[str, int]

    @classmethod
    def of(cls, config: ApplianceConfig | None, data: dict[str, Any], file: str, base_dir: Path | None) -> _Checked:
        if config is not None:
            return cls(config.camera, config.encoder, config.locator, config.plc, config.telemetry, config.classes)
        scratch: list[ConfigError] = []  # these errors are reported already, by the whole file's build

        def section(name: str, section_cls: type[Any]) -> Any:
            built = collect(section_cls, data.get(name), file=file, key=name, base_dir=base_dir, errors=scratch)
            return built if built is not None else section_cls()  # its errors name the section: checks left out

        return cls(
            section("camera", CameraSettings),
            section("encoder", EncoderSettings),
            section("locator", LocatorSettings),
            section("plc", PlcSettings),
            section("telemetry", TelemetrySettings),
            {},  # classes are checked with the configuration only
        )


def _overlaps(key: str, bad: str) -> bool:
    """``key`` and the bad key ``bad`` are the same setting, or one holds the other."""
    return any(a == b or a.startswith((f"{b}.", f"{b}[")) for a, b in ((key, bad), (bad, key)))


def _cross_check(config: _Checked, file: str) -> list[Check]:
    camera_keys = ("reconnect_delay_s", "reconnect_delay_max_s", "width", "height", "offset_x", "offset_y")
    cam = tuple(f"camera.{k}" for k in camera_keys)
    out: list[Check] = [(cam, e) for e in camera_settings_errors(config.camera, file)]
    if config.plc.modbus.reconnect_delay_max_s < config.plc.modbus.reconnect_delay_s:
        keys = ("plc.modbus.reconnect_delay_s", "plc.modbus.reconnect_delay_max_s")
        out.append((keys, ConfigError(file, keys[1], "must be >= plc.modbus.reconnect_delay_s")))
    for section, bus in (("plc.can", config.plc.can), ("encoder.can", config.encoder.can)):
        if bus.reopen_delay_max_s < bus.reopen_delay_s:
            keys = (f"{section}.reopen_delay_s", f"{section}.reopen_delay_max_s")
            out.append((keys, ConfigError(file, keys[1], f"must be >= {section}.reopen_delay_s")))
    if config.plc.backend == "modbus" and config.plc.modbus.role == "server" and not config.plc.journal:
        keys = ("plc.modbus.role", "plc.journal")
        why = (
            "role server needs plc.journal: true (the mailbox lives in the appliance: after a restart only the "
            "journal carries the seq numbering on, and a PLC that retains each slot's last seq would skip a target "
            "whose seq repeats it)"
        )
        out.append((keys, ConfigError(file, keys[0], why)))
    out.extend(_plc_server_encoder_check(config.encoder, config.plc, file))
    out.extend(((k,), e) for k, e in mqtt_settings_errors(config.telemetry.mqtt, file))
    lo, hi = config.locator.geometry.scale_range
    if not 0 < lo < hi:
        key = "locator.geometry.scale_range"
        out.append(((key,), ConfigError(file, key, f"need 0 < low < high, got [{lo}, {hi}]")))
    for name, code in config.classes.items():
        if not 0 <= code <= 0xFFFF:
            error = ConfigError(file, f"classes.{name}", f"class code must fit 16 bits, got {code}")
            out.append(((f"classes.{name}",), error))
    return out


def _plc_server_encoder_check(enc: EncoderSettings, plc: PlcSettings, file: str) -> list[Check]:
    """The ``plc_server`` encoder: named, it needs role server; in use (named, or ``modbus`` at the appliance's own
    server), it runs in the service's process, its latency bound passes the sample filter, and an encoder that
    names the server reads the map and word order the PLC writes with."""
    out: list[Check] = []
    keys: tuple[str, ...]
    role = plc.modbus.role if plc.backend == "modbus" else None
    if enc.backend == PLC_SERVER_ENCODER and role != "server":
        keys = ("encoder.backend", "plc.backend", "plc.modbus.role")
        now = f"plc.modbus.role {role}" if role else f"plc.backend {plc.backend}"
        why = (
            "plc_server takes the count the PLC writes into the appliance's Modbus server: it needs plc.backend "
            f"modbus and plc.modbus.role server ({now} here)"
        )
        out.append((keys, ConfigError(file, keys[0], why)))
        return out
    named = own_server(enc, plc)
    if enc.backend != PLC_SERVER_ENCODER and not named:
        return out
    what = (
        f"encoder.modbus {enc.modbus.host}:{enc.modbus.port} is the appliance's own Modbus server (plc.modbus.role "
        "server): the samples are the PLC's writes into it (plc_server)"
        if named
        else "encoder.backend plc_server: the samples are the PLC's writes into the appliance's Modbus server"
    )
    if enc.own_process:
        keys = ("encoder.own_process", "encoder.backend")
        why = f"must be false: {what}, stamped in the service's process, where that server runs"
        out.append((keys, ConfigError(file, keys[0], why)))
    if enc.plc_write_latency_s > enc.max_sample_uncertainty_s:
        keys = ("encoder.plc_write_latency_s", "encoder.max_sample_uncertainty_s", "encoder.backend")
        why = (
            f"{enc.plc_write_latency_s:g} s exceeds encoder.max_sample_uncertainty_s ({enc.max_sample_uncertainty_s:g}"
            f" s), and no sample less certain is used: {what}, each at least as uncertain as "
            "encoder.plc_write_latency_s"
        )
        out.append((keys, ConfigError(file, keys[0], why)))
    if named:
        differ = {
            "word_order": enc.modbus.word_order != plc.modbus.word_order,
            "register_map": enc.modbus.register_map.resolve() != plc.modbus.register_map.resolve(),
        }
        for key in (k for k, d in differ.items() if d):
            mine, theirs = getattr(enc.modbus, key), getattr(plc.modbus, key)
            keys = (f"encoder.modbus.{key}", f"plc.modbus.{key}")
            why = f"{mine} differs from plc.modbus.{key} {theirs}: {what}, which it writes by plc.modbus.{key}"
            out.append((keys, ConfigError(file, keys[0], why)))
    return out


def _name_check(config: _Checked, file: str) -> list[Check]:
    """Backend names against their registries, and the locator's model names against the manifest of the
    backend in use: a misspelt name is refused at load, with the valid names, not once start-up has begun."""
    out: list[Check] = []

    def name(key: str, kind: str, value: str, valid: list[str]) -> None:
        if value not in valid:
            out.append(((key,), ConfigError(file, key, unknown_name(kind, value, valid))))

    name("camera.backend", "camera backend", config.camera.backend, camera_registry.names())
    name("encoder.backend", "encoder backend", config.encoder.backend, encoder_registry.names())
    name("plc.backend", "PLC backend", config.plc.backend, plc_registry.names())
    name("plc.modbus.role", "Modbus role", config.plc.modbus.role, modbus_roles.names())
    loc = config.locator
    locators = locator_registry.names()
    name("locator.backend", "locator backend", loc.backend, locators)
    inner = [n for n in locators if n != DELAYED_BACKEND]
    name("locator.delayed.inner", "locator backend", loc.delayed.inner, inner)
    used = loc.delayed.inner if loc.backend == DELAYED_BACKEND else loc.backend
    models = {"imssp": ("locator.imssp.onnx", loc.imssp.onnx)}
    models["superpoint+superglue"] = ("locator.superpoint_superglue.onnx", loc.superpoint_superglue.onnx)
    if used in models:
        out.extend(_model_check(*models[used], file))
    return out


def _model_check(prefix: str, onnx: OnnxSettings, file: str) -> list[Check]:
    """The matcher names of ``onnx`` against the matchers its manifest lists (the files are verified at start)."""
    dir_key = f"{prefix}.models_dir"
    try:
        manifest = read_manifest(onnx.models_dir)
    except LocatorError as exc:
        return [((dir_key,), ConfigError(file, dir_key, str(exc)))]
    matchers = sorted(n for n, e in manifest["models"].items() if isinstance(e, dict) and e.get("role") == "matcher")
    out: list[Check] = []
    for key, wanted in (("matcher", onnx.matcher), ("fallback_matcher", onnx.fallback_matcher)):
        if key == "fallback_matcher" and not wanted:
            continue  # empty: no fallback matcher
        try:
            matcher_name(onnx.models_dir, manifest, wanted)
        except LocatorError:
            where = f"{prefix}.{key}"
            out.append(((where, dir_key), ConfigError(file, where, unknown_name("matcher model", wanted, matchers))))
    if onnx.fallback_matcher and onnx.fallback_matcher == onnx.matcher:
        where = f"{prefix}.fallback_matcher"
        out.append(((where,), ConfigError(file, where, f'is the matcher itself ({onnx.matcher!r}); "" runs none')))
    return out


def unknown_name(kind: str, value: str, valid: list[str]) -> str:
    """``unknown <kind> 'x' (did you mean 'y'? valid names: ...)`` for a name that is not among ``valid``."""
    close = closest(value, valid)
    hint = f"did you mean {close!r}? " if close else ""
    return f"unknown {kind} {value!r} ({hint}valid names: {', '.join(sorted(valid)) or 'none'})"


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = v
    return out
