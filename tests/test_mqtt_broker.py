"""MQTT telemetry against a real Mosquitto broker on 127.0.0.1 (started here, its configuration in tmp_path).

A subscriber (paho, QoS 1, persistent session) sees every target of a demo run as one event, also when
the broker restarts in the middle of the run: what the appliance published while it was down is buffered
and arrives once it is back. A buffer too small for an outage drops its oldest messages, counted and
reported in the status. Skips without mosquitto, except under CI, where it fails (mqtt_support).
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from mqtt_support import Broker, Subscriber, require_mosquitto, wait_until

from appliance.cli import main
from drivers.telemetry.mqtt import MqttPublisher
from drivers.telemetry.settings import MqttSettings

pytestmark = pytest.mark.slow

FAST = ["--set", "telemetry.mqtt.status_period_s=0.5", "--set", "telemetry.mqtt.reconnect_delay_max_s=1"]


@pytest.fixture
def broker(tmp_path: Path) -> Any:
    b = Broker(require_mosquitto(), tmp_path / "broker")
    b.start()
    yield b
    b.stop()


@pytest.fixture
def subscriber(broker: Broker) -> Any:
    s = Subscriber(broker.port, "gangue/demo/#")
    s.start()
    yield s
    s.stop()


def demo(broker: Broker, targets: int, capsys: pytest.CaptureFixture[str]) -> dict[str, Any]:
    """``gangue demo --mqtt``: its summary (the last line printed)."""
    rc = main(["demo", "--targets", str(targets), "--seed", "2", "--quiet", "--mqtt", broker.url, *FAST])
    out = capsys.readouterr().out
    assert rc == 0, out
    summary: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    return summary


def test_demo_publishes_every_target_and_its_status(
    broker: Broker, subscriber: Subscriber, capsys: pytest.CaptureFixture[str]
) -> None:
    summary = demo(broker, 5, capsys)
    ids = [f"t{i:05d}" for i in range(5)]
    wait_until(lambda: {p["id"] for p in subscriber.payloads("target")} >= set(ids), 10, "every target event")
    events = {p["id"]: p for p in subscriber.payloads("target")}
    assert sorted(events) == ids  # one topic, nothing else on it
    # As the demo counted them (a busy machine refuses some as overload: those arrive with their reason).
    results = [ev["result"] for ev in events.values()]
    assert results.count("acked") == summary["acked"] and results.count("not_found") == summary["not_found"]
    assert results.count("failed") == sum(summary["refused"].values()) - summary["not_found"]
    assert results.count("dropped") == summary["dropped"]
    assert summary["acked"] >= 1, summary
    for ev in events.values():
        if ev["result"] == "acked":
            pose = set(ev["pose"])
            assert pose == {"x_mm", "y_mm", "angle_deg", "length_mm", "width_mm", "encoder_count", "class_code"}
            assert ev["timings_ms"]["triggered_to_acked"] > 0 and ev["timings_ms"]["match"]["total"] > 0
            assert isinstance(ev["seq"], int)
        else:
            assert ev["reason"] and "pose" not in ev, ev
    statuses = subscriber.payloads("status")
    assert len(statuses) >= 2  # periodic, and a last one at stop
    last = statuses[-1]
    assert last["appliance"] == "demo" and last["status"] in ("ok", "degraded")
    assert last["counters"].get("acked", 0) == summary["acked"]
    tel = last["telemetry"]
    assert (tel["dropped"], tel["connects"], tel["target_events"]) == (0, 1, 5)
    assert subscriber.payloads("online")[-1] == {"online": False}  # said at stop, retained


def test_broker_restart_mid_run_loses_nothing(
    broker: Broker, subscriber: Subscriber, capsys: pytest.CaptureFixture[str]
) -> None:
    window: dict[str, float] = {}
    demo_over = threading.Event()  # the demo ended (or failed): never restart a broker after the test

    def restart_after_two_events() -> None:
        while len(subscriber.payloads("target")) < 2:
            if demo_over.wait(0.02):
                return
        window["down"] = time.time()
        broker.stop()
        time.sleep(4.0)  # a few targets finish while the broker is away
        window["up"] = time.time()
        broker.start()

    th = threading.Thread(target=restart_after_two_events, daemon=True)
    th.start()
    try:
        demo(broker, 10, capsys)
    finally:
        demo_over.set()
        th.join(timeout=30)
    assert "up" in window, "the broker was not restarted during the run"
    ids = {f"t{i:05d}" for i in range(10)}
    wait_until(lambda: {p["id"] for p in subscriber.payloads("target")} >= ids, 15, "every target event")
    events = subscriber.payloads("target")
    assert {p["id"] for p in events} == ids
    during = [p["id"] for p in events if window["down"] < p["time"] < window["up"]]
    assert during, "no target finished while the broker was down: the outage tested nothing"
    assert subscriber.connects >= 2  # the subscriber's session resumed after the restart
    tel = subscriber.payloads("status")[-1]["telemetry"]
    assert tel["dropped"] == 0 and tel["unsent_at_stop"] == 0
    assert tel["connects"] >= 2 and tel["disconnects"] >= 1


def test_overflow_while_the_broker_is_away_is_counted_and_reported(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    broker = Broker(require_mosquitto(), tmp_path / "broker")
    sub = Subscriber(broker.port, "gangue/line1/#", client_id="gangue-test-overflow")
    broker.start()
    sub.start()  # its persistent session and subscription, kept by the broker across its restart
    sub.stop()
    broker.stop()  # the broker is away when the appliance starts
    settings = MqttSettings(url=broker.url, appliance="line1", buffer_size=5, status_period_s=0.2)
    pub = MqttPublisher(settings, status=lambda: {"telemetry": pub.stats()})
    pub.start()
    try:
        for i in range(12):
            pub.publish("target", {"id": f"e{i}"})
        wait_until(lambda: (pub.stats()["buffered"], pub.stats()["dropped"]) == (5, 7), 5, "5 buffered, 7 dropped")
        assert "MQTT buffer full (5 messages, telemetry.mqtt.buffer_size)" in caplog.text
        broker.start()
        wait_until(lambda: pub.stats()["connected"] and pub.pending() == 0, 15, "the buffer to drain")
        assert "7 messages dropped while the broker was away" in caplog.text
        sub.start()
        wait_until(lambda: len(sub.payloads("target")) >= 5, 10, "the buffered events")
        assert [p["id"] for p in sub.payloads("target")] == [f"e{i}" for i in range(7, 12)]  # the newest, in order
        wait_until(lambda: bool(sub.payloads("status")), 5, "a status")
        assert sub.payloads("status")[-1]["telemetry"]["dropped"] == 7  # reported to the plant, not only logged
    finally:
        pub.stop()
        sub.stop()
        broker.stop()
