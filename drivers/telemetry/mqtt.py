"""Publishing to the plant's MQTT broker (paho-mqtt): QoS 1, a persistent session, a bounded buffer.

``MqttPublisher.publish`` never blocks and does neither encoding nor network work: it queues the message
for the publisher's own thread (``gangue-mqtt``), which builds and encodes it into a ``MessageBuffer`` of
at most ``buffer_size`` messages; a full buffer drops its oldest (counted, logged, in ``stats``). The
same thread hands buffered messages to paho while the broker is connected, at
most ``max_inflight`` of them unacknowledged; paho's network thread keeps what was sent and not yet
acknowledged (PUBACK) and sends it again after a reconnect. So a broker that goes away loses nothing of
the buffer: what was published meanwhile goes out once it is back.

Besides the buffered messages there are "latest" messages (``publish_latest``: the status, the online
flag), one per topic, each replaced by the next: a status that could not be sent while the broker was away
is out of date once it is back, and must not push target events out of the buffer.
"""

from __future__ import annotations

import json
import logging
import ssl
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import paho.mqtt.client as paho
from paho.mqtt.enums import CallbackAPIVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties
from paho.mqtt.reasoncodes import ReasonCode

from appliance.base.errors import DriverError
from drivers.telemetry.settings import MqttSettings, appliance_name, parse_broker_url

log = logging.getLogger("drivers.telemetry.mqtt")

QOS = 1  # at least once: every event reaches the broker; a subscriber may see one twice after a reconnect
IDLE_WAKE_S = 0.2  # the publisher thread looks at the buffer and the status clock at least this often
INTAKE_LIMIT = 1000  # messages queued for the publisher's thread: only reached if it stalls (100 s of a busy belt)
ONLINE = "online"  # topic level of the retained online flag (the broker's will sets it false)


@dataclass(frozen=True)
class Message:
    topic: str
    payload: Any  # JSON-serialisable; encoded on the publisher's thread
    retain: bool = False


class MessageBuffer:
    """A bounded FIFO of messages: ``put`` never blocks; when full, the oldest message is dropped and counted."""

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"buffer size must be >= 1, got {size}")
        self.size = size
        self._items: deque[Message] = deque()
        self._lock = threading.Lock()
        self.dropped = 0  # messages dropped to make room since start

    def put(self, message: Message) -> Message | None:
        """Append ``message``; returns the oldest message dropped to make room for it, None when there was room."""
        with self._lock:
            lost = None
            if len(self._items) >= self.size:
                lost = self._items.popleft()
                self.dropped += 1
            self._items.append(message)
            return lost

    def take(self, n: int) -> list[Message]:
        """Remove and return up to ``n`` of the oldest messages, in order."""
        with self._lock:
            return [self._items.popleft() for _ in range(min(n, len(self._items)))]

    def clear(self) -> int:
        """Remove every message; how many there were."""
        with self._lock:
            n = len(self._items)
            self._items.clear()
            return n

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)


def encode(payload: Any) -> bytes:
    """A message payload: bytes as they are, anything else as compact JSON."""
    if isinstance(payload, bytes):
        return payload
    return json.dumps(payload, separators=(",", ":"), default=str).encode()


class MqttPublisher:
    """One connection to the broker under ``<topic_prefix>/<appliance>/``; ``start`` connects in the background."""

    def __init__(self, settings: MqttSettings, status: Callable[[], Any] | None = None) -> None:
        self.settings = settings
        self.broker = parse_broker_url(settings.url)
        self.appliance = appliance_name(settings)
        self.base = f"{settings.topic_prefix}/{self.appliance}"
        self.client_id = settings.client_id or f"gangue-{self.appliance}"
        self.buffer = MessageBuffer(settings.buffer_size)
        self._status = status
        self._latest: dict[str, Message] = {}  # topic -> the newest message of a latest-wins topic (under _wake)
        self._wake = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._counts_lock = threading.Lock()  # never held while calling into paho (its callbacks take it)
        self._handed = 0  # messages passed to paho
        self._acked = 0  # of those, acknowledged by the broker (PUBACK)
        self._intake: deque[Message] = deque()  # published, not yet built and buffered (appends are thread-safe)
        self._intake_dropped = 0  # lost because the publisher's thread did not keep up (never in a sane run)
        self._connected = False
        self.connects = 0
        self.disconnects = 0
        self.unsent_at_stop = 0
        self._dropped_reported = 0
        self._client = self._make_client()

    def topic(self, *levels: str) -> str:
        return "/".join((self.base, *levels))

    # -- the client -------------------------------------------------------------------------------
    def _make_client(self) -> paho.Client:
        s = self.settings
        v5 = s.protocol == "5"
        client = paho.Client(
            CallbackAPIVersion.VERSION2,
            client_id=self.client_id,
            protocol=paho.MQTTv5 if v5 else paho.MQTTv311,
            clean_session=None if v5 else False,
        )
        client.max_inflight_messages_set(s.max_inflight)
        client.reconnect_delay_set(s.reconnect_delay_s, s.reconnect_delay_max_s)
        if s.username:
            client.username_pw_set(s.username, s.password or None)
        if self.broker.tls:
            tls = s.tls
            try:
                client.tls_set(
                    ca_certs=tls.ca_file or None,
                    certfile=tls.cert_file or None,
                    keyfile=tls.key_file or None,
                    cert_reqs=ssl.CERT_REQUIRED,
                    tls_version=ssl.PROTOCOL_TLS_CLIENT,
                )
            except (OSError, ssl.SSLError, ValueError) as exc:
                files = ", ".join(f"{k}={v}" for k, v in vars(tls).items() if v) or "the system's CA certificates"
                raise DriverError(f"telemetry.mqtt.tls: cannot load {files}: {exc}", backend="mqtt") from None
        will = json.dumps({"online": False}).encode()
        client.will_set(self.topic(ONLINE), will, qos=QOS, retain=True)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_publish = self._on_publish
        return client

    def _connect_properties(self) -> Properties | None:
        if self.settings.protocol != "5":
            return None
        props = Properties(PacketTypes.CONNECT)
        props.SessionExpiryInterval = self.settings.session_expiry_s
        return props

    def _on_connect(self, client: paho.Client, userdata: Any, flags: Any, reason: ReasonCode, props: Any) -> None:
        if reason.is_failure:
            log.error("MQTT broker %s:%d refused the connection: %s", self.broker.host, self.broker.port, reason)
            return
        self.connects += 1
        self._connected = True
        held = len(self.buffer)
        log.info(
            "MQTT broker %s:%d connected (session %s); %d target events buffered",
            self.broker.host,
            self.broker.port,
            "resumed" if flags.session_present else "new",
            held,
        )
        self.publish_latest(ONLINE, {"online": True}, retain=True)
        self._report_dropped()

    def _on_disconnect(self, client: paho.Client, userdata: Any, flags: Any, reason: ReasonCode, props: Any) -> None:
        was, self._connected = self._connected, False
        if was:
            self.disconnects += 1
            if not self._stop.is_set():
                log.warning(
                    "MQTT broker %s:%d lost (%s): buffering up to %d target events",
                    self.broker.host,
                    self.broker.port,
                    reason,
                    self.settings.buffer_size,
                )

    def _on_publish(self, client: paho.Client, userdata: Any, mid: int, reason: ReasonCode, props: Any) -> None:
        with self._counts_lock:
            self._acked += 1
        with self._wake:
            self._wake.notify()

    # -- publishing -------------------------------------------------------------------------------
    def publish(self, suffix: str, payload: Any, retain: bool = False) -> None:
        """Queue one message for ``<base>/<suffix>``: never blocks and encodes nothing (``payload`` may be a
        function that builds it); the publisher's thread builds, encodes and buffers it."""
        if len(self._intake) >= INTAKE_LIMIT:  # the publisher's thread has stalled: this one is lost, counted
            with self._counts_lock:
                self._intake_dropped += 1
                first = self._intake_dropped == 1
            if first:
                log.error("MQTT publisher thread not keeping up (%d messages queued): dropping, counted", INTAKE_LIMIT)
        else:
            self._intake.append(Message(self.topic(suffix), payload, retain))
        with self._wake:
            self._wake.notify()

    def _take_in(self) -> None:
        """Publisher's thread: build and encode what ``publish`` queued, into the bounded buffer."""
        while self._intake:
            msg = self._intake.popleft()
            try:
                payload = encode(msg.payload() if callable(msg.payload) else msg.payload)
            except Exception:  # one message that cannot be built must not stop the telemetry
                log.exception("MQTT message for %s could not be built", msg.topic)
                continue
            lost = self.buffer.put(Message(msg.topic, payload, msg.retain))
            if lost is not None and self.buffer.dropped - self._dropped_reported == 1:
                log.warning(
                    "MQTT buffer full (%d messages, telemetry.mqtt.buffer_size): dropping the oldest, counted",
                    self.buffer.size,
                )

    def publish_latest(self, suffix: str, payload: Any, retain: bool = True) -> None:
        """Send ``payload`` on ``<base>/<suffix>`` once connected; a newer one for the same topic replaces it."""
        msg = Message(self.topic(suffix), payload, retain)
        with self._wake:
            self._latest[msg.topic] = msg
            self._wake.notify()

    def _report_dropped(self) -> None:
        dropped = self.buffer.dropped
        if dropped > self._dropped_reported:
            log.warning(
                "MQTT: %d messages dropped while the broker was away (buffer of %d full); %d since start",
                dropped - self._dropped_reported,
                self.buffer.size,
                dropped,
            )
            self._dropped_reported = dropped

    def in_flight(self) -> int:
        """Messages handed to paho and not yet acknowledged by the broker."""
        with self._counts_lock:
            return self._handed - self._acked

    def pending(self) -> int:
        """Messages not yet acknowledged by the broker: buffered, latest-wins and in flight."""
        with self._wake:
            latest = len(self._latest)
        return len(self._intake) + len(self.buffer) + latest + self.in_flight()

    def _send(self, msg: Message) -> None:
        with self._counts_lock:
            self._handed += 1
        # Not connected after all (a race with a disconnect): paho keeps the message and sends it on reconnect.
        self._client.publish(msg.topic, encode(msg.payload), qos=QOS, retain=msg.retain)

    def _run(self) -> None:
        period = self.settings.status_period_s
        next_status = time.monotonic()
        while not self._stop.is_set():
            self._take_in()
            now = time.monotonic()
            if self._status is not None and now >= next_status:
                next_status = now + period
                try:
                    self.publish_latest("status", self._status())
                except Exception:  # a status that cannot be built must not stop the telemetry
                    log.exception("MQTT status message could not be built")
            if self._connected:
                room = self.settings.max_inflight - self.in_flight()
                with self._wake:
                    latest, self._latest = list(self._latest.values()), {}
                for msg in [*latest, *self.buffer.take(max(0, room - len(latest)))]:
                    self._send(msg)
            timeout = IDLE_WAKE_S
            if self._status is not None:
                timeout = min(timeout, max(0.001, next_status - time.monotonic()))
            with self._wake:
                waiting = bool(self._latest) or len(self.buffer) > 0
                if (
                    self._stop.is_set()
                    or self._intake
                    or (self._connected and waiting and self.in_flight() < self.settings.max_inflight)
                ):
                    continue
                self._wake.wait(timeout)

    # -- lifecycle --------------------------------------------------------------------------------
    def start(self) -> None:
        s = self.settings
        self._client.connect_async(
            self.broker.host,
            self.broker.port,
            keepalive=s.keepalive_s,
            clean_start=False if s.protocol == "5" else paho.MQTT_CLEAN_START_FIRST_ONLY,
            properties=self._connect_properties(),
        )
        self._client.loop_start()
        self._thread = threading.Thread(target=self._run, name="gangue-mqtt", daemon=True)
        self._thread.start()
        log.info(
            "MQTT telemetry to %s:%d%s under %s/ as %s",
            self.broker.host,
            self.broker.port,
            " (TLS)" if self.broker.tls else "",
            self.base,
            self.client_id,
        )

    def stop(self, flush_s: float | None = None) -> None:
        """Send a last status, say offline, wait up to ``flush_s`` (telemetry.mqtt.stop_flush_s) for the broker to
        acknowledge what is buffered, disconnect. What is left is counted (``unsent_at_stop``) and logged."""
        flush_s = self.settings.stop_flush_s if flush_s is None else flush_s
        if self._status is not None:
            try:
                self.publish_latest("status", self._status())  # the last status: what the service ended with
            except Exception:
                log.exception("MQTT status message could not be built")
        self.publish_latest(ONLINE, {"online": False}, retain=True)
        deadline = time.monotonic() + flush_s
        while self.pending() and time.monotonic() < deadline:
            time.sleep(0.01)
        self._stop.set()
        with self._wake:
            self._wake.notify()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        left = self.pending()
        self._client.disconnect()
        self._client.loop_stop()
        with self._wake:
            self._latest.clear()
        self._intake.clear()
        self.buffer.clear()
        if left:
            self.unsent_at_stop += left
            log.warning(
                "MQTT: %d messages not acknowledged by the broker %s:%d at stop (within %.1f s): not sent",
                left,
                self.broker.host,
                self.broker.port,
                flush_s,
            )

    def stats(self) -> dict[str, Any]:
        """The health document's ``telemetry`` section."""
        with self._counts_lock:
            acked, in_flight, lost = self._acked, self._handed - self._acked, self._intake_dropped
        return {
            "broker": f"{'mqtts' if self.broker.tls else 'mqtt'}://{self.broker.host}:{self.broker.port}",
            "connected": self._connected,
            "buffered": len(self.buffer),
            "buffer_size": self.buffer.size,
            "in_flight": in_flight,
            "published": acked,
            "dropped": self.buffer.dropped + lost,
            "unsent_at_stop": self.unsent_at_stop,
            "connects": self.connects,
            "disconnects": self.disconnects,
        }
