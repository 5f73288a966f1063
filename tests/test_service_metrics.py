"""Units of the systemd/health layer: sd_notify datagrams, the Prometheus text format, the HTTP
endpoint (127.0.0.1) and the delayed locator backend."""

from __future__ import annotations

import json
import os
import re
import socket
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from prometheus_client.metrics_core import Metric
from prometheus_client.parser import text_string_to_metric_families
from service_process import StaticSorter

from appliance.base.net import is_loopback
from appliance.base.paths import REPO_ROOT
from appliance.config import HttpSettings, config_from_dict, load_config
from appliance.locator.settings import LocatorSettings
from appliance.service.metrics import (
    LATENCY_BUCKETS,
    CallbackCounter,
    CounterMetric,
    GaugeMetric,
    HistogramMetric,
    MetricsRegistry,
)
from appliance.service.pipeline import Service, failure_kind
from appliance.service.sdnotify import Notifier
from appliance.service.supervisor import Supervisor
from appliance.service.web import WebServer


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


def _families(text: str) -> dict[str, Metric]:
    """The exposition parsed by prometheus_client's own parser, by exposition name (a counter's with ``_total``)."""
    out = {}
    for f in text_string_to_metric_families(text):
        out[f.name + "_total" if f.type == "counter" else f.name] = f
    return out


def _value(family: Metric, sample: str, **labels: str) -> float:
    got = [s.value for s in family.samples if s.name == sample and s.labels == labels]
    assert len(got) == 1, (sample, labels, family.samples)
    return float(got[0])


def test_prometheus_text_format() -> None:
    reg = MetricsRegistry()
    c = reg.add(CounterMetric("t_total", "Targets", ["event"], [("acked",)]))
    h = reg.add(HistogramMetric("lat_seconds", "Latency", [0.1, 1.0], ["stage"]))
    reg.add(GaugeMetric("up", "Up", lambda: 1.0))
    reg.add(GaugeMetric("broken", "Fails", lambda: 1 / 0))
    reg.add(CallbackCounter("read_total", "Kept elsewhere", lambda: {("a",): 2.0, ("b",): 5.0}, ["side"]))
    c.inc("acked")
    c.inc('we"ird\nline')
    h.observe(0.05, "match")
    h.observe(0.5, "match")
    h.observe(5.0, "match")
    text = reg.render()
    fam = _families(text)
    assert fam["t_total"].type == "counter" and fam["t_total"].documentation == "Targets"
    assert _value(fam["t_total"], "t_total", event="acked") == 1 == c.value("acked")
    assert _value(fam["t_total"], "t_total", event='we"ird\nline') == 1  # escaped and read back
    lat = fam["lat_seconds"]
    assert lat.type == "histogram"
    assert [_value(lat, "lat_seconds_bucket", stage="match", le=le) for le in ("0.1", "1.0", "+Inf")] == [1, 2, 3]
    assert _value(lat, "lat_seconds_count", stage="match") == 3 == h.count("match")
    assert _value(lat, "lat_seconds_sum", stage="match") == pytest.approx(5.55)
    assert h.means() == {("match",): (3.0, pytest.approx(1.85))}
    assert _value(fam["up"], "up") == 1 and "broken" not in fam  # a failed reading leaves only its metric out
    assert fam["read_total"].type == "counter" and _value(fam["read_total"], "read_total", side="b") == 5
    assert not [line for line in text.splitlines() if "_created" in line]
    assert {"process_resident_memory_bytes", "process_cpu_seconds_total", "python_info"} <= set(fam)
    assert reg.sample("t_total", {"event": "acked"}) == 1 and reg.sample("t_total", {"event": "none"}) is None


def test_metric_names_and_registries_are_checked() -> None:
    with pytest.raises(ValueError, match="ends in _total"):
        CounterMetric("gangue_plc_reconnects", "PLC link reconnects")
    with pytest.raises(ValueError, match="ends in _total"):
        CallbackCounter("gangue_spool_write_errors", "Spool writes that failed", lambda: 0.0)
    with pytest.raises(ValueError, match="no help text"):
        GaugeMetric("gangue_x", " ", lambda: 0.0)
    one, two = MetricsRegistry(), MetricsRegistry()
    one.add(GaugeMetric("gangue_x", "X", lambda: 1.0))
    with pytest.raises(ValueError, match="Duplicated"):
        one.add(CounterMetric("gangue_x_total", "X"))  # the counter family gangue_x: the same name
    with pytest.raises(ValueError, match="Duplicated"):
        one.add(GaugeMetric("gangue_x", "X again", lambda: 2.0))
    two.add(GaugeMetric("gangue_x", "X", lambda: 3.0))  # a registry of its own: no collision
    assert one.sample("gangue_x") == 1 and two.sample("gangue_x") == 3


LOOPBACK_ANY_PORT = HttpSettings(host="127.0.0.1", port=0)


def test_health_and_metrics_on_loopback() -> None:
    state = {"ok": True}
    srv = WebServer(LOOPBACK_ANY_PORT, lambda: "m 1\n", lambda: (state["ok"], {"status": "ok" if state["ok"] else "x"}))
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
def small_server() -> Iterator[WebServer]:
    """Two workers, 0.6 s per connection."""
    srv = WebServer(LOOPBACK_ANY_PORT, lambda: "m 1\n", lambda: (True, {"status": "ok"}), workers=2, timeout_s=0.6)
    srv.start()
    yield srv
    srv.stop()


def test_silent_and_trickling_clients_are_cut_off_at_the_deadline(small_server: WebServer) -> None:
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


def test_a_flood_of_connections_creates_no_thread(small_server: WebServer) -> None:
    srv = small_server
    assert _get(f"{srv.url}/metrics") == b"m 1\n"
    assert len({t.name for t in srv.threads}) == 3  # the accept loop and two workers
    # The answer can reach the client before its worker has closed the connection: wait until both are free.
    deadline = time.monotonic() + 3.0
    while srv.serving and time.monotonic() < deadline:
        time.sleep(0.01)
    assert srv.serving == 0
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


# Every name /metrics exposes, with its type: the table of docs/operations.md ("Health and metrics").
DOCUMENTED = {
    "gangue_targets_total": "counter",
    "gangue_targets_not_found_total": "counter",
    "gangue_targets_failed_total": "counter",
    "gangue_targets_dropped_total": "counter",
    "gangue_targets_located_total": "counter",
    "gangue_stage_latency_seconds": "histogram",
    "gangue_match_inliers": "histogram",
    "gangue_plc_link_up": "gauge",
    "gangue_plc_outbox_queued": "gauge",
    "gangue_plc_in_flight": "gauge",
    "gangue_plc_delivery_held": "gauge",
    "gangue_plc_journal_ok": "gauge",
    "gangue_plc_reconnects_total": "counter",
    "gangue_plc_journal_errors_total": "counter",
    "gangue_disk_free_bytes": "gauge",
    "gangue_spool_claims_paused": "gauge",
    "gangue_spool_write_errors_total": "counter",
    "gangue_spool_retention_deleted_files_total": "counter",
    "gangue_encoder_speed_meters_per_second": "gauge",
    "gangue_belt_state": "gauge",
    "gangue_ready": "gauge",
    "gangue_camera_ok": "gauge",
    "gangue_uptime_seconds": "gauge",
    "gangue_status_bit": "gauge",
    "gangue_fault_bit": "gauge",
    "gangue_pipeline_thread_age_seconds": "gauge",
    "process_virtual_memory_bytes": "gauge",
    "process_resident_memory_bytes": "gauge",
    "process_start_time_seconds": "gauge",
    "process_cpu_seconds_total": "counter",
    "process_open_fds": "gauge",
    "process_max_fds": "gauge",
    "python_info": "gauge",
    "python_gc_objects_collected_total": "counter",
    "python_gc_objects_uncollectable_total": "counter",
    "python_gc_collections_total": "counter",
}


@pytest.fixture
def sorter(tmp_path: Path) -> Iterator[StaticSorter]:
    s = StaticSorter.build(tmp_path / "sorter")
    yield s
    s.stop()


def _vm_rss_bytes() -> int:
    for line in Path("/proc/self/status").read_text(encoding="ascii").splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS in /proc/self/status")


def test_metrics_of_a_run_on_the_simulated_sorter(sorter: StaticSorter) -> None:
    """The service in this process sorts three targets; /metrics over HTTP is read with prometheus_client's
    parser: every documented name with its type, plausible process metrics, the latency histogram filled."""
    config = load_config(sorter.config(0))  # port 0: a free loopback port
    svc = Service(config)
    sup = Supervisor(svc, Notifier({}))
    sup.start()
    try:
        for i in range(3):
            sorter.write_target(f"m{i}")
            time.sleep(0.3)
        deadline = time.monotonic() + 30
        while svc.counters["acked"] < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert svc.counters["acked"] == 3, dict(svc.counters)
        assert sup.http is not None
        with urllib.request.urlopen(f"{sup.http.url}/metrics", timeout=5) as r:
            assert r.headers["Content-Type"] == "text/plain; version=0.0.4; charset=utf-8"
            text = r.read().decode()
        cpu_now = os.times()
        # A second service in the same process: a registry of its own, nothing shared with the first.
        other = Service(config).metrics
    finally:
        sup.stop()
    fam = _families(text)
    assert {name: f.type for name, f in fam.items()} == DOCUMENTED
    assert all(f.documentation.strip() for f in fam.values())
    typed = [line.split()[2] for line in text.splitlines() if line.startswith("# TYPE ") and line.endswith(" counter")]
    assert typed and all(name.endswith("_total") for name in typed), typed
    assert all(s.name.endswith("_total") for f in fam.values() if f.type == "counter" for s in f.samples)

    rss = _value(fam["process_resident_memory_bytes"], "process_resident_memory_bytes")
    assert rss > 0 and 0.5 < rss / _vm_rss_bytes() < 2.0  # the test process itself, numpy and OpenCV loaded
    cpu = _value(fam["process_cpu_seconds_total"], "process_cpu_seconds_total")
    assert 0 < cpu <= cpu_now.user + cpu_now.system + 0.05
    fds = _value(fam["process_open_fds"], "process_open_fds")
    assert 3 <= fds < _value(fam["process_max_fds"], "process_max_fds")
    assert 0 < time.time() - _value(fam["process_start_time_seconds"], "process_start_time_seconds") < 24 * 3600

    assert _value(fam["gangue_targets_total"], "gangue_targets_total", event="acked") == 3
    assert _value(fam["gangue_targets_located_total"], "gangue_targets_located_total", by="primary") == 3
    assert _value(fam["gangue_plc_link_up"], "gangue_plc_link_up") == 1
    assert _value(fam["gangue_plc_reconnects_total"], "gangue_plc_reconnects_total") >= 0
    speed = _value(fam["gangue_encoder_speed_meters_per_second"], "gangue_encoder_speed_meters_per_second")
    assert speed == pytest.approx(sorter.belt.profile.speed_mm_s / 1000.0, rel=0.05)  # a steady belt

    lat = fam["gangue_stage_latency_seconds"]
    for stage in ("capture", "queue", "match", "write", "ack"):
        buckets = [s for s in lat.samples if s.name.endswith("_bucket") and s.labels["stage"] == stage]
        assert [s.labels["le"] for s in buckets] == [*(repr(b) for b in LATENCY_BUCKETS), "+Inf"]
        counts = [s.value for s in buckets]
        assert counts == sorted(counts), (stage, counts)  # cumulative
        assert counts[-1] == _value(lat, "gangue_stage_latency_seconds_count", stage=stage) == 3, stage
    match_sum = _value(lat, "gangue_stage_latency_seconds_sum", stage="match")
    assert 0 < match_sum < 30 and svc.stage_means_ms()["match"] == pytest.approx(match_sum / 3 * 1000, abs=0.1)
    assert _value(fam["gangue_match_inliers"], "gangue_match_inliers_count") == 3

    assert other.sample("gangue_targets_total", {"event": "acked"}) == 0
    assert (other.sample("process_resident_memory_bytes") or 0) > 0


def test_every_exposed_name_is_in_the_operations_table() -> None:
    table = (REPO_ROOT / "docs" / "operations.md").read_text(encoding="utf-8")
    assert not [n for n in DOCUMENTED if not re.search(r"`" + re.escape(n) + r"[`{]", table)]
