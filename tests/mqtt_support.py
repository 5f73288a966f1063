"""A real Mosquitto broker on 127.0.0.1 for the MQTT tests, and a paho subscriber with a persistent session.

``require_mosquitto`` skips with the reason when Debian's mosquitto is not installed, except under CI (the
CI environment variable set), where it FAILS: `make test` installs it (APT_PACKAGES in the Makefile).
"""

from __future__ import annotations

import json
import os
import pwd
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import paho.mqtt.client as paho
import pytest
from paho.mqtt.enums import CallbackAPIVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties


def require_mosquitto() -> str:
    """mosquitto's path; skip without it, but FAIL under CI (called in the test body: reported as FAILED)."""
    path = shutil.which("mosquitto") or next((p for p in ("/usr/sbin/mosquitto",) if os.access(p, os.X_OK)), None)
    if path is None:
        if os.environ.get("CI"):
            pytest.fail("mosquitto is not installed but CI is set: `make test` installs it (apt-get install mosquitto)")
        pytest.skip("mosquitto not installed (apt-get install mosquitto, or `make test` as root); under CI this fails")
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(cond: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.02)


class Broker:
    """Mosquitto on 127.0.0.1:``port`` with persistence under ``root`` (sessions and queued messages survive
    a restart, as on a plant broker). Its configuration file is written to ``root``."""

    def __init__(self, mosquitto: str, root: Path, port: int | None = None) -> None:
        self.mosquitto = mosquitto
        self.root = root
        self.port = port or free_port()
        self.conf = root / "mosquitto.conf"
        self.log = root / "mosquitto.log"
        (root / "db").mkdir(parents=True, exist_ok=True)
        self.conf.write_text(
            f"listener {self.port} 127.0.0.1\n"
            "allow_anonymous true\n"
            "persistence true\n"
            f"persistence_location {root / 'db'}/\n"
            # Started as root, mosquitto would switch to the mosquitto user, who cannot write tmp_path.
            f"user {pwd.getpwuid(os.getuid()).pw_name}\n"
            "log_type all\n",
            encoding="utf-8",
        )
        self._proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"mqtt://127.0.0.1:{self.port}"

    def start(self) -> None:
        with open(self.log, "ab") as log:
            self._proc = subprocess.Popen([self.mosquitto, "-c", str(self.conf)], stdout=log, stderr=log)
        deadline = time.monotonic() + 10
        while True:
            if self._proc.poll() is not None:
                raise AssertionError(f"mosquitto exited {self._proc.returncode}: {self.log.read_text()[-2000:]}")
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.2).close()
                return
            except OSError:
                if time.monotonic() > deadline:
                    raise AssertionError(f"mosquitto not listening on {self.port}") from None
                time.sleep(0.05)

    def stop(self) -> None:
        """SIGTERM: mosquitto saves its sessions and queued messages to its database, then exits."""
        if self._proc is not None and self._proc.poll() is None:
            self._proc.terminate()
            self._proc.wait(timeout=10)
        self._proc = None

    def restart(self, down_s: float) -> None:
        self.stop()
        time.sleep(down_s)
        self.start()


class Subscriber:
    """A paho client (MQTT 5, QoS 1) with a persistent session: clean_start false and a session expiry, so
    the broker keeps what is published for it while it is away, also across a broker restart."""

    def __init__(self, port: int, topic: str, client_id: str = "gangue-test-subscriber") -> None:
        self.port = port
        self.topic = topic
        self.messages: list[tuple[str, bytes]] = []
        self.connects = 0
        self._lock = threading.Lock()
        self.client = paho.Client(CallbackAPIVersion.VERSION2, client_id=client_id, protocol=paho.MQTTv5)
        self.client.reconnect_delay_set(1, 1)
        self.client.on_connect = self._on_connect
        self.client.on_message = self._on_message

    def _on_connect(self, client: paho.Client, userdata: Any, flags: Any, reason: Any, props: Any) -> None:
        self.connects += 1
        client.subscribe(self.topic, qos=1)

    def _on_message(self, client: paho.Client, userdata: Any, msg: paho.MQTTMessage) -> None:
        with self._lock:
            self.messages.append((msg.topic, bytes(msg.payload)))

    def start(self) -> None:
        props = Properties(PacketTypes.CONNECT)
        props.SessionExpiryInterval = 3600
        self.client.connect_async("127.0.0.1", self.port, keepalive=5, clean_start=False, properties=props)
        self.client.loop_start()
        wait_until(lambda: self.connects > 0, 10, "the subscriber to connect")
        time.sleep(0.2)  # the SUBACK

    def stop(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()

    def payloads(self, suffix: str) -> list[dict[str, Any]]:
        """Decoded JSON payloads of the topics ending in ``/suffix``, in arrival order."""
        with self._lock:
            items = list(self.messages)
        return [json.loads(p) for t, p in items if t.endswith(f"/{suffix}")]
