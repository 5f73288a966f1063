"""MQTT telemetry without a broker: the bounded buffer, the configuration's refusals, the target message."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from appliance.base.errors import ConfigError
from appliance.config import deep_merge, load_config
from appliance.service.pipeline import TargetEvent
from appliance.service.telemetry import target_payload
from drivers.plc import GraspTarget
from drivers.telemetry.mqtt import INTAKE_LIMIT, Message, MessageBuffer, MqttPublisher, encode
from drivers.telemetry.settings import MqttSettings, is_loopback, parse_broker_url

MINIMAL = {"spool": {"directory": "/srv/spool"}, "calibration": {"file": "/srv/cal.yaml"}}


def minimal_config(tmp_path: Path) -> Path:
    path = tmp_path / "appliance.yaml"
    path.write_text(yaml.safe_dump(MINIMAL), encoding="utf-8")
    return path


# -- the bounded buffer ---------------------------------------------------------------------------


def test_buffer_keeps_order_and_takes_in_batches() -> None:
    buf = MessageBuffer(5)
    for i in range(4):
        assert buf.put(Message("t", i)) is None
    assert len(buf) == 4
    assert [m.payload for m in buf.take(3)] == [0, 1, 2]
    assert [m.payload for m in buf.take(10)] == [3]
    assert buf.take(1) == []
    assert buf.dropped == 0


def test_full_buffer_drops_the_oldest_and_counts_every_one() -> None:
    buf = MessageBuffer(3)
    lost = [buf.put(Message("t", i)) for i in range(10)]
    assert [m.payload for m in lost if m is not None] == [0, 1, 2, 3, 4, 5, 6]
    assert buf.dropped == 7
    assert len(buf) == 3
    assert [m.payload for m in buf.take(3)] == [7, 8, 9]  # the newest kept, in order


def test_buffer_put_never_blocks_when_full() -> None:
    buf = MessageBuffer(100)
    t0 = time.perf_counter()
    for i in range(100_000):
        buf.put(Message("t", i))
    assert time.perf_counter() - t0 < 2.0  # 100k puts: microseconds each, full for 99.9 % of them
    assert buf.dropped == 99_900 and len(buf) == 100


def test_buffer_size_must_be_positive() -> None:
    with pytest.raises(ValueError, match="buffer size"):
        MessageBuffer(0)


def test_payloads_are_compact_json() -> None:
    assert encode({"id": "a", "x": 1.5}) == b'{"id":"a","x":1.5}'
    assert encode(b"raw") == b"raw"


# -- broker URL and loopback ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "host", "port", "tls"),
    [
        ("mqtt://broker.plant:1884", "broker.plant", 1884, False),
        ("mqtt://10.1.2.3", "10.1.2.3", 1883, False),
        ("mqtts://broker.plant", "broker.plant", 8883, True),
        ("mqtt://[::1]:1883", "::1", 1883, False),
    ],
)
def test_broker_url(url: str, host: str, port: int, tls: bool) -> None:
    b = parse_broker_url(url)
    assert (b.host, b.port, b.tls) == (host, port, tls)


@pytest.mark.parametrize(
    ("url", "problem"),
    [
        ("http://broker:1883", "expected mqtt://"),
        ("broker:1883", "expected mqtt://"),
        ("mqtt://:1883", "no host"),
        ("mqtt://broker:99999", "not a broker URL"),
        ("mqtt://user:pw@broker", "credentials go in username/password"),
        ("mqtt://broker/topic", "no path"),
    ],
)
def test_bad_broker_url(url: str, problem: str) -> None:
    with pytest.raises(ValueError, match=problem):
        parse_broker_url(url)


def test_loopback() -> None:
    assert is_loopback("127.0.0.1") and is_loopback("127.8.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("10.0.0.1") and not is_loopback("broker.plant") and not is_loopback("0.0.0.0")


# -- configuration refusals: a ConfigError naming the keys -------------------------------------------


def load_with(tmp_path: Path, mqtt: dict[str, Any]) -> Any:
    return load_config(minimal_config(tmp_path), overrides={"telemetry": {"mqtt": mqtt}})


def refused(tmp_path: Path, mqtt: dict[str, Any]) -> list[ConfigError]:
    with pytest.raises(ConfigError) as info:
        load_with(tmp_path, mqtt)
    return list(info.value.errors)


def test_plaintext_credentials_beyond_loopback_are_refused_naming_the_keys(tmp_path: Path) -> None:
    errors = refused(tmp_path, {"url": "mqtt://10.20.0.5:1883", "username": "sorter", "password": "pw"})
    assert [e.key for e in errors] == ["telemetry.mqtt.url"]
    message = errors[0].message
    for key in ("telemetry.mqtt.username", "telemetry.mqtt.password", "telemetry.mqtt.allow_plaintext_credentials"):
        assert key in message
    assert "10.20.0.5" in message and "mqtts://" in message
    assert "telemetry.mqtt.url" in str(errors[0])  # the file and the key, as every configuration error


def test_plaintext_credentials_when_allowed_over_tls_or_on_loopback(tmp_path: Path) -> None:
    creds = {"username": "sorter", "password": "pw"}
    allowed = load_with(tmp_path, {"url": "mqtt://10.20.0.5", "allow_plaintext_credentials": True, **creds})
    assert allowed.telemetry.mqtt.allow_plaintext_credentials
    assert load_with(tmp_path, {"url": "mqtts://10.20.0.5", **creds}).telemetry.mqtt.username == "sorter"
    assert load_with(tmp_path, {"url": "mqtt://127.0.0.1:1883", **creds}).telemetry.mqtt.password == "pw"
    assert load_with(tmp_path, {"url": "mqtt://10.20.0.5"}).telemetry.mqtt.url  # no credentials: nothing to leak


def test_default_is_no_mqtt(tmp_path: Path) -> None:
    assert load_config(minimal_config(tmp_path)).telemetry.mqtt.url == ""


@pytest.mark.parametrize(
    ("mqtt", "key", "words"),
    [
        ({"url": "http://broker"}, "telemetry.mqtt.url", "expected mqtt://"),
        ({"url": "mqtt://broker", "tls": {"ca_file": "/etc/ca.pem"}}, "telemetry.mqtt.url", "tls.ca_file"),
        ({"url": "mqtts://broker", "tls": {"key_file": "/k.pem"}}, "telemetry.mqtt.tls.key_file", "cert_file"),
        ({"password": "pw"}, "telemetry.mqtt.password", "telemetry.mqtt.username"),
        ({"appliance": "line/3"}, "telemetry.mqtt.appliance", "/"),
        ({"topic_prefix": "plant/#"}, "telemetry.mqtt.topic_prefix", "#"),
        ({"reconnect_delay_s": 10, "reconnect_delay_max_s": 5}, "telemetry.mqtt.reconnect_delay_max_s", ">="),
        ({"buffer_size": 0}, "telemetry.mqtt.buffer_size", ">= 1"),
        ({"protocol": "3"}, "telemetry.mqtt.protocol", "must be one of"),
        ({"qos": 2}, "telemetry.mqtt.qos", "unknown key"),
    ],
)
def test_bad_mqtt_settings_name_their_key(tmp_path: Path, mqtt: dict[str, Any], key: str, words: str) -> None:
    errors = refused(tmp_path, deep_merge({"url": "mqtt://127.0.0.1"}, mqtt))
    assert [e.key for e in errors] == [key]
    assert words in errors[0].message


def test_every_mqtt_error_at_once(tmp_path: Path) -> None:
    errors = refused(tmp_path, {"url": "mqtt://10.0.0.9", "username": "u", "appliance": "a+b", "buffer_size": -1})
    assert sorted(e.key for e in errors) == [
        "telemetry.mqtt.appliance",
        "telemetry.mqtt.buffer_size",
        "telemetry.mqtt.url",
    ]


# -- the target message -------------------------------------------------------------------------------


def test_target_message_of_a_located_and_acknowledged_target() -> None:
    grasp = GraspTarget("t7", 10.123, -4.5, 33.3, 120.0, 80.0, 1, 4242, 1.0e9)
    t = time.monotonic()
    events = [
        TargetEvent("claimed", "t7", t),
        TargetEvent("triggered", "t7", t + 2.0, {"frame_id": 3}),
        TargetEvent("located", "t7", t + 2.08, {"grasp": grasp, "inliers": 90, "timings_ms": {"total": 70.0}}),
        TargetEvent("written", "t7", t + 2.1, {"seq": 5, "latency_ms": 100.0}),
        TargetEvent("acked", "t7", t + 2.12, {"seq": 5, "latency_ms": 120.0}),
    ]
    msg = target_payload(events)
    assert msg["id"] == "t7" and msg["result"] == "acked" and msg["seq"] == 5
    assert msg["pose"] == {
        "x_mm": 10.12,
        "y_mm": -4.5,
        "angle_deg": 33.3,
        "length_mm": 120.0,
        "width_mm": 80.0,
        "encoder_count": 4242,
        "class_code": 1,
    }
    assert msg["inliers"] == 90 and msg["second_opinion"] is False
    tm = msg["timings_ms"]
    assert tm["claimed_to_triggered"] == pytest.approx(2000.0, abs=0.2)
    assert tm["triggered_to_located"] == pytest.approx(80.0, abs=0.2)
    assert tm["triggered_to_acked"] == 120.0 and tm["written_to_acked"] == pytest.approx(20.0, abs=0.2)
    assert tm["match"] == {"total": 70.0}
    assert abs(msg["time"] - time.time()) < 5.0  # wall clock, for subscribers on other machines
    assert "reason" not in msg


def test_target_message_of_a_refused_target() -> None:
    t = time.monotonic()
    events = [
        TargetEvent("claimed", "t8", t),
        TargetEvent("failed", "t8", t + 1.0, {"reason": "overload", "detail": "4 captures already wait"}),
    ]
    msg = target_payload(events)
    assert (msg["result"], msg["reason"], msg["kind"], msg["detail"]) == (
        "failed",
        "overload",
        "overload",
        "4 captures already wait",
    )
    assert "pose" not in msg and "seq" not in msg
    not_found = target_payload([TargetEvent("not_found", "t9", t, {"reason": "few_inliers", "inliers": 3})])
    assert (not_found["result"], not_found["reason"], not_found["inliers"]) == ("not_found", "few_inliers", 3)


def test_publish_is_quick_and_bounded_when_the_publisher_thread_is_not_running() -> None:
    pub = MqttPublisher(MqttSettings(url="mqtt://127.0.0.1:1", appliance="a", buffer_size=50))  # never started
    t0 = time.perf_counter()
    for i in range(5000):
        pub.publish("target", {"id": i})
    assert time.perf_counter() - t0 < 1.0  # no encoding, no network on the caller's thread
    stats = pub.stats()
    assert stats["dropped"] == 5000 - INTAKE_LIMIT and pub.pending() == INTAKE_LIMIT  # what did not fit: counted


def test_target_message_of_a_target_replayed_from_the_journal_carries_its_pose() -> None:
    # Located before a restart of the appliance: this run sees only its delivery, with the grasp it carries.
    t = time.monotonic()
    grasp = GraspTarget("t7", 410.0, -52.5, 12.0, 180.0, 95.0, 1, 123456)
    events = [
        TargetEvent("written", "t7", t, {"seq": 5, "replayed": True, "grasp": grasp}),
        TargetEvent("acked", "t7", t + 0.02, {"seq": 5, "replayed": True, "grasp": grasp}),
    ]
    msg = target_payload(events)
    assert msg["result"] == "acked" and msg["replayed"] is True and msg["seq"] == 5
    assert msg["pose"]["x_mm"] == 410.0 and msg["pose"]["encoder_count"] == 123456
