"""MQTT telemetry for the plant: one JSON event per target and a periodic status (docs/integrator.md).

``MqttTelemetry.on_event`` is a listener of the service (``Service.add_listener``): it runs on the pipeline's
threads, so it only gathers the target's events in a dict and, at the target's last event, queues them for
the publisher (``drivers/telemetry/mqtt.py``); building the message, encoding it, the bounded buffer and
the network work happen on the publisher's threads. Topics under ``<topic_prefix>/<appliance>/``:

- ``target``: one event per target at its end (acked, dropped, not_found or failed), QoS 1, not retained;
- ``status``: the health document every ``status_period_s``, QoS 1, retained (the newest only);
- ``online``: ``{"online": true}`` while connected, ``false`` at stop and as the broker's will, retained.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from functools import partial
from typing import Any

from appliance.service.metrics import CallbackCounter, GaugeMetric, MetricsRegistry
from appliance.service.pipeline import TargetEvent, failure_kind
from drivers.plc import GraspTarget
from drivers.telemetry.mqtt import MqttPublisher
from drivers.telemetry.settings import MqttSettings

TERMINAL = ("acked", "dropped", "not_found", "failed")  # a target's last event: its result
MAX_OPEN_TARGETS = 10000  # targets between their first and last event, far above what the belt holds
PAYLOAD_VERSION = 1  # "v" of every message: a subscriber can tell a later layout


def wall_time(host_time: float) -> float:
    """Wall-clock seconds (epoch) of a monotonic ``host_time`` of this process."""
    return round(time.time() - (time.monotonic() - host_time), 3)


def _ms(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else round((b - a) * 1000.0, 1)


def target_payload(events: list[TargetEvent]) -> dict[str, Any]:
    """The ``target`` message of one target from its events (the last one gives the result)."""
    last = events[-1]
    at = {e.kind: e.host_time for e in events}
    data: dict[str, Any] = {}
    for e in events:
        data.update({f"{e.kind}.{k}": v for k, v in e.data.items()})
    out: dict[str, Any] = {"v": PAYLOAD_VERSION, "id": last.target_id, "result": last.kind}
    out["time"] = wall_time(last.host_time)
    # A target replayed from the journal was located before the restart: its pose comes with its delivery.
    grasp = next((data[k] for k in ("located.grasp", "written.grasp", "acked.grasp") if k in data), None)
    if isinstance(grasp, GraspTarget):
        out["pose"] = {
            "x_mm": round(grasp.x_mm, 2),
            "y_mm": round(grasp.y_mm, 2),
            "angle_deg": round(grasp.angle_deg, 2),
            "length_mm": round(grasp.length_mm, 2),
            "width_mm": round(grasp.width_mm, 2),
            "encoder_count": grasp.encoder_count,
            "class_code": grasp.class_code,
        }
        out["inliers"] = data.get("located.inliers")
        out["second_opinion"] = bool(data.get("located.second_opinion"))
    if last.kind in ("failed", "not_found", "dropped"):
        out["reason"] = str(last.data.get("reason", ""))
        if last.kind == "failed":
            out["kind"] = failure_kind(out["reason"])
            if "detail" in last.data:
                out["detail"] = str(last.data["detail"])
        if last.kind == "not_found":
            out["inliers"] = last.data.get("inliers")
    seq = data.get("acked.seq", data.get("written.seq", data.get("dropped.seq")))
    if seq is not None:
        out["seq"] = seq
    if any(e.data.get("replayed") for e in events):
        out["replayed"] = True  # delivered from the journal after a restart of the appliance
    timings: dict[str, Any] = {
        "claimed_to_triggered": _ms(at.get("claimed"), at.get("triggered")),
        "triggered_to_located": _ms(at.get("triggered"), at.get("located")),
        "triggered_to_written": _rounded(data.get("written.latency_ms")),
        "triggered_to_acked": _rounded(data.get("acked.latency_ms")),
        "written_to_acked": _ms(at.get("written"), at.get("acked")),
    }
    match = data.get("located.timings_ms")
    if isinstance(match, dict):
        timings["match"] = {str(k): _rounded(v) for k, v in match.items()}
    out["timings_ms"] = {k: v for k, v in timings.items() if v is not None}
    return out


def _rounded(value: Any) -> float | None:
    return round(float(value), 2) if isinstance(value, int | float) else None


class MqttTelemetry:
    """The service's MQTT telemetry: a listener of its target events and its status, started and stopped with it."""

    def __init__(self, settings: MqttSettings, status: Callable[[], dict[str, Any]]) -> None:
        self._service_status = status
        self.publisher = MqttPublisher(settings, status=self._status)
        self._open: dict[str, list[TargetEvent]] = {}  # target id -> its events so far (insertion order: oldest first)
        self._lock = threading.Lock()
        self.events_sent = 0  # target messages buffered
        self.incomplete = 0  # targets whose first events were dropped from _open to bound it (never in a sane run)

    def on_event(self, event: TargetEvent) -> None:
        """Listener (pipeline threads): gathers a target's events, buffers its message at the last one."""
        with self._lock:
            events = self._open.setdefault(event.target_id, [])
            events.append(event)
            if event.kind not in TERMINAL:
                if len(self._open) > MAX_OPEN_TARGETS:
                    self._open.pop(next(iter(self._open)))
                    self.incomplete += 1
                return
            del self._open[event.target_id]
            self.events_sent += 1
        self.publisher.publish("target", partial(target_payload, events))  # built on the publisher's thread

    def _status(self) -> dict[str, Any]:
        doc = {"v": PAYLOAD_VERSION, "time": round(time.time(), 3), "appliance": self.publisher.appliance}
        doc.update(self._service_status())
        doc["telemetry"] = self.stats()
        return doc

    def stats(self) -> dict[str, Any]:
        """The health document's ``telemetry`` section."""
        with self._lock:
            open_targets = len(self._open)
        return {**self.publisher.stats(), "target_events": self.events_sent, "open_targets": open_targets}

    def add_metrics(self, metrics: MetricsRegistry) -> None:
        p = self.publisher
        metrics.add(GaugeMetric("gangue_mqtt_connected", "1 while the MQTT broker is connected", self._connected))
        metrics.add(
            GaugeMetric(
                "gangue_mqtt_buffered", "Target events waiting for the MQTT broker", lambda: float(len(p.buffer))
            )
        )
        metrics.add(
            CallbackCounter(
                "gangue_mqtt_dropped_total",
                "MQTT messages dropped because the buffer was full (telemetry.mqtt.buffer_size)",
                lambda: float(p.stats()["dropped"]),
            )
        )
        metrics.add(
            CallbackCounter(
                "gangue_mqtt_published_total",
                "MQTT messages acknowledged by the broker",
                lambda: float(p.stats()["published"]),
            )
        )

    def _connected(self) -> float:
        return float(self.publisher.stats()["connected"])

    def start(self) -> None:
        self.publisher.start()

    def stop(self) -> None:
        self.publisher.stop()
        with self._lock:
            self._open.clear()
