"""Settings of the telemetry to the plant's MQTT broker, and the checks across their keys."""

from __future__ import annotations

import socket
from dataclasses import dataclass, field
from typing import Literal
from urllib.parse import urlsplit

from appliance.base.errors import ConfigError
from appliance.base.net import is_loopback
from appliance.base.settings import setting

MqttProtocol = Literal["5", "3.1.1"]
SCHEMES = {"mqtt": 1883, "mqtts": 8883}  # scheme -> default port (mqtts: TLS)
TOPIC_FORBIDDEN = "+#/"  # wildcards and the level separator cannot be part of one topic level


@dataclass(frozen=True)
class MqttTlsSettings:
    ca_file: str = setting("", doc="CA certificates (PEM) the broker's certificate must chain to; empty = the system's")
    cert_file: str = setting("", doc="Client certificate (PEM) for brokers that authenticate clients by certificate")
    key_file: str = setting("", doc="The client certificate's private key (PEM); empty = inside cert_file")


@dataclass(frozen=True)
class MqttSettings:
    url: str = setting(
        "",
        doc="The plant's broker: mqtt://HOST[:PORT] (1883) or mqtts://HOST[:PORT] (TLS, 8883); empty = no MQTT",
    )
    appliance: str = setting(
        "", doc="This appliance's name in the topics (gangue/<appliance>/...) and client id; empty = the host name"
    )
    topic_prefix: str = setting("gangue", doc="First topic level of every topic this appliance publishes")
    client_id: str = setting(
        "", doc="MQTT client id, the key of the broker's persistent session; empty = gangue-<appliance>"
    )
    protocol: MqttProtocol = setting(
        "5", doc="MQTT protocol version: 5 (session expiry interval) or 3.1.1 (clean session off)"
    )
    username: str = setting("", doc="User name for the broker; empty = none")
    password: str = setting("", doc="Password for the broker (needs username)")
    allow_plaintext_credentials: bool = setting(
        False,
        doc="Send username/password over mqtt:// (no TLS) to a broker beyond loopback: refused unless true",
    )
    tls: MqttTlsSettings = field(default_factory=MqttTlsSettings)
    session_expiry_s: int = setting(
        86400,
        doc="How long the broker keeps this appliance's session (and its unacknowledged messages) after a "
        "disconnect (MQTT 5)",
        min=0,
        max=0xFFFFFFFF,
    )
    keepalive_s: int = setting(30, doc="MQTT keepalive: a dead connection is noticed after about 1.5 times this", min=5)
    buffer_size: int = setting(
        10000,
        doc="Target events held while the broker is away; beyond, the oldest is dropped and counted",
        min=1,
        max=10_000_000,
    )
    max_inflight: int = setting(
        20, doc="QoS 1 messages sent and not yet acknowledged by the broker at a time", min=1, max=65535
    )
    status_period_s: float = setting(5.0, doc="Period of the status message", min=0.1, max=3600)
    reconnect_delay_s: int = setting(1, doc="First wait in seconds before reconnecting to the broker", min=1)
    reconnect_delay_max_s: int = setting(30, doc="The reconnect wait doubles up to this many seconds", min=1)
    stop_flush_s: float = setting(
        2.0,
        doc="At service stop, wait up to this long for the broker to acknowledge what is buffered; the rest "
        "is counted as unsent and logged",
        min=0,
    )


@dataclass(frozen=True)
class TelemetrySettings:
    mqtt: MqttSettings = field(default_factory=MqttSettings)


@dataclass(frozen=True)
class BrokerAddress:
    host: str
    port: int
    tls: bool


def parse_broker_url(url: str) -> BrokerAddress:
    """``mqtt://HOST[:PORT]`` / ``mqtts://HOST[:PORT]`` -> address; ValueError naming what is wrong."""
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise ValueError(f"not a broker URL ({exc}): {url!r}") from None
    if parts.scheme not in SCHEMES:
        raise ValueError(f"expected mqtt://HOST[:PORT] or mqtts://HOST[:PORT], got {url!r}")
    if not parts.hostname:
        raise ValueError(f"no host in {url!r}")
    if parts.username is not None or parts.password is not None:
        raise ValueError("credentials go in username/password, not in the URL")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise ValueError(f"a broker URL has no path or query, got {url!r}")
    return BrokerAddress(parts.hostname, port if port is not None else SCHEMES[parts.scheme], parts.scheme == "mqtts")


def appliance_name(mqtt: MqttSettings) -> str:
    """The name in the topics: ``mqtt.appliance``, else the host name's first label."""
    return mqtt.appliance or socket.gethostname().split(".")[0] or "appliance"


def mqtt_settings_errors(mqtt: MqttSettings, file: str, key: str = "telemetry.mqtt") -> list[tuple[str, ConfigError]]:
    """(key, error) for each relation between MQTT keys that single-key bounds cannot express."""
    out: list[tuple[str, ConfigError]] = []

    def error(name: str, message: str) -> None:
        out.append((f"{key}.{name}", ConfigError(file, f"{key}.{name}", message)))

    for name, value in (("appliance", mqtt.appliance), ("topic_prefix", mqtt.topic_prefix)):
        bad = sorted({c for c in value if c in TOPIC_FORBIDDEN})
        if bad:
            error(name, f"one topic level cannot hold {' '.join(bad)}, got {value!r}")
    if not mqtt.topic_prefix:
        error("topic_prefix", "must not be empty")
    if mqtt.reconnect_delay_max_s < mqtt.reconnect_delay_s:
        error("reconnect_delay_max_s", f"must be >= {key}.reconnect_delay_s")
    if mqtt.password and not mqtt.username:
        error("password", f"a password needs {key}.username")
    if not mqtt.url:
        return out
    try:
        broker = parse_broker_url(mqtt.url)
    except ValueError as exc:
        error("url", str(exc))
        return out
    tls_keys = [n for n in ("ca_file", "cert_file", "key_file") if getattr(mqtt.tls, n)]
    if tls_keys and not broker.tls:
        names = ", ".join(f"{key}.tls.{n}" for n in tls_keys)
        error("url", f"{names} set but the URL is mqtt:// (no TLS): use mqtts://")
    if mqtt.tls.key_file and not mqtt.tls.cert_file:
        error("tls.key_file", f"a key file needs {key}.tls.cert_file")
    if mqtt.username and not broker.tls and not is_loopback(broker.host) and not mqtt.allow_plaintext_credentials:
        error(
            "url",
            f"{key}.username/{key}.password would travel in plain text to {broker.host} (mqtt://, not loopback): "
            f"use mqtts://, or set {key}.allow_plaintext_credentials: true",
        )
    return out
