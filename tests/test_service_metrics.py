"""Units of the systemd/health layer: sd_notify datagrams, the Prometheus text format, the HTTP
endpoint (127.0.0.1) and the delayed locator backend."""

from __future__ import annotations

import json
import os
import socket
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from appliance.base.paths import REPO_ROOT
from appliance.config import config_from_dict
from appliance.locator.settings import LocatorSettings
from appliance.service.metrics import (
    CounterMetric,
    GaugeMetric,
    HealthServer,
    HistogramMetric,
    MetricsRegistry,
    is_loopback,
)
from appliance.service.pipeline import failure_kind
from appliance.service.sdnotify import Notifier


def test_notify_sends_one_datagram_per_message(tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as srv:
        srv.bind(str(path))
        n = Notifier({"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "4000000"})
        assert n.enabled and n.watchdog_s == 4.0
        assert n.ready("running")
        assert srv.recv(100) == b"READY=1\nSTATUS=running"
        assert n.watchdog()
        assert srv.recv(100) == b"WATCHDOG=1"
        assert n.stopping("bye")
        assert srv.recv(100) == b"STOPPING=1\nSTATUS=bye"
        n.close()


def test_notify_abstract_namespace_and_no_socket() -> None:
    name = f"gangue-test-{os.getpid()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as srv:
        srv.bind(b"\0" + name.encode())
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.status("x")
        assert srv.recv(100) == b"STATUS=x"
    off = Notifier({})
    assert not off.enabled and not off.ready("x") and off.watchdog_s is None
    other = Notifier({"NOTIFY_SOCKET": "/nonexistent", "WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"})
    assert other.watchdog_s is None  # the watchdog is meant for another process
    assert not other.notify("READY=1")  # a failed send is logged, never raised


def test_prometheus_text_format() -> None:
    reg = MetricsRegistry()
    c = reg.add(CounterMetric("t_total", "Targets", ["event"], [("acked",)]))
    h = reg.add(HistogramMetric("lat_seconds", "Latency", [0.1, 1.0], ["stage"]))
    reg.add(GaugeMetric("up", "Up", lambda: 1.0))
    reg.add(GaugeMetric("broken", "Fails", lambda: 1 / 0))
    c.inc("acked")
    c.inc('we"ird')
    h.observe(0.05, "match")
    h.observe(0.5, "match")
    h.observe(5.0, "match")
    text = reg.render()
    assert "# TYPE t_total counter" in text and 't_total{event="acked"} 1' in text
    assert 't_total{event="we\\"ird"} 1' in text
    assert 'lat_seconds_bucket{stage="match",le="0.1"} 1' in text
    assert 'lat_seconds_bucket{stage="match",le="1"} 2' in text
    assert 'lat_seconds_bucket{stage="match",le="+Inf"} 3' in text
    assert 'lat_seconds_count{stage="match"} 3' in text and 'lat_seconds_sum{stage="match"} 5.55' in text
    assert "\nup 1\n" in text and "broken" not in text


def test_health_server_on_loopback() -> None:
    state = {"ok": True}
    srv = HealthServer("127.0.0.1", 0, lambda: "m 1\n", lambda: (state["ok"], {"status": "ok" if state["ok"] else "x"}))
    srv.start()
    try:
        assert srv.host == "127.0.0.1" and srv.port > 0
        with urllib.request.urlopen(f"{srv.url}/metrics", timeout=5) as r:
            assert r.read() == b"m 1\n" and r.headers["Content-Type"].startswith("text/plain; version=0.0.4")
        with urllib.request.urlopen(f"{srv.url}/health", timeout=5) as r:
            assert json.loads(r.read()) == {"status": "ok"}
        state["ok"] = False
        with pytest.raises(urllib.error.HTTPError) as info:
            urllib.request.urlopen(f"{srv.url}/health", timeout=5)
        assert info.value.code == 503
    finally:
        srv.stop()


def _wait_closed(sock: socket.socket, within_s: float) -> float:
    """Seconds until the server closed ``sock`` (recv returns b""), failing after ``within_s``."""
    t0 = time.monotonic()
    sock.settimeout(within_s)
    while True:
        try:
            data = sock.recv(4096)
        except ConnectionResetError:
            return time.monotonic() - t0
        if not data:
            return time.monotonic() - t0


def _get(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=5) as r:
        body: bytes = r.read()
        return body


@pytest.fixture
def small_server() -> Iterator[HealthServer]:
    """Two workers, 0.6 s per connection."""
    srv = HealthServer("127.0.0.1", 0, lambda: "m 1\n", lambda: (True, {"status": "ok"}), workers=2, timeout_s=0.6)
    srv.start()
    yield srv
    srv.stop()


def test_silent_and_trickling_clients_are_cut_off_at_the_deadline(small_server: HealthServer) -> None:
    srv = small_server
    with (
        socket.create_connection((srv.host, srv.port)) as silent,
        socket.create_connection((srv.host, srv.port)) as slow,
    ):
        slow.sendall(b"GET /metrics HTTP/1.0\r\n")
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3.0:  # a header byte every 0.1 s: each read is on time, the whole is not
            try:
                slow.sendall(b"X")
            except OSError:
                break
            time.sleep(0.1)
        assert time.monotonic() - t0 < 2.0, "the trickling client was served past its deadline"
        assert _wait_closed(silent, 3.0) < 2.0
    assert srv.timed_out >= 1
    assert _get(f"{srv.url}/metrics") == b"m 1\n"  # both workers free again


def test_a_flood_of_connections_creates_no_thread(small_server: HealthServer) -> None:
    srv = small_server
    assert _get(f"{srv.url}/metrics") == b"m 1\n"
    assert len({t.name for t in srv.threads}) == 3  # the accept loop and two workers
    before = threading.active_count()
    flood = [socket.create_connection((srv.host, srv.port)) for _ in range(40)]
    try:
        for s in flood[2:]:  # the first two hold the workers (they send nothing); the rest are refused at once
            s.settimeout(3.0)
            answer = s.recv(200)
            assert answer.startswith(b"HTTP/1.0 503 ") and answer.endswith(b"busy\n"), answer
        assert threading.active_count() == before
        assert srv.refused == 38
        with pytest.raises(urllib.error.HTTPError) as info:  # still busy: a real client gets its 503 at once
            urllib.request.urlopen(f"{srv.url}/health", timeout=5)
        assert info.value.code == 503
        assert all(_wait_closed(s, 3.0) < 2.0 for s in flood[:2])  # their deadline frees the workers
    finally:
        for s in flood:
            s.close()
    assert _get(f"{srv.url}/health") == b'{\n "status": "ok"\n}\n'
    assert threading.active_count() == before


def test_endpoint_is_loopback_unless_configured() -> None:
    config = config_from_dict({"spool": {"directory": "/s"}, "calibration": {"file": "/c.yaml"}}, file="test")
    assert config.service.http.host == "127.0.0.1"
    example = yaml.safe_load((REPO_ROOT / "config" / "appliance.example.yaml").read_text(encoding="utf-8"))
    assert example["service"]["http"]["host"] == "127.0.0.1"
    assert all(is_loopback(h) for h in ("127.0.0.1", "127.0.0.2", "::1", "localhost"))
    assert not any(is_loopback(h) for h in ("0.0.0.0", "::", "10.1.2.3", "192.168.0.10", "plc.local"))


def test_failure_kinds() -> None:
    assert failure_kind("camera: [sim] no frame") == "camera"
    assert failure_kind("expired: never reached the trigger line") == "expired"
    assert failure_kind("malformed JSON: Expecting value") == "bad_input"
    assert failure_kind("unreadable image x.png") == "bad_input"


def test_delayed_locator_is_a_selectable_backend() -> None:
    from appliance.locator import open_locator
    from appliance.locator.settings import DelayedLocatorSettings
    from simulator.delayed_locator import DelayedLocator  # noqa: F401 - registers the backend

    settings = LocatorSettings(
        backend="delayed", delayed=DelayedLocatorSettings(inner="classical", delay_s=5.0, every=1)
    )
    loc = open_locator(settings)
    assert loc.backend_name == "delayed(classical)"
    import numpy as np

    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    poly = np.array([[10, 10], [150, 10], [150, 110], [10, 110]], np.float32)
    prepared = loc.prepare(img, poly)
    threading.Timer(0.3, lambda: loc.set_delay(0.0)).start()  # type: ignore[attr-defined]
    t0 = time.monotonic()
    loc.locate_prepared(prepared, img)
    assert 0.25 < time.monotonic() - t0 < 3.0, "the delay was spent, and cut short by set_delay"
