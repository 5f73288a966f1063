"""The real ``gangue run`` as systemd runs it: sd_notify readiness and watchdog, a hung pipeline,
health and metrics over HTTP, graceful SIGTERM and a restart that resumes without losing or
duplicating a target. The unit file itself is checked with ``systemd-analyze verify``.

Everything is on 127.0.0.1 (simulated PLC, health endpoint) or a unix socket the test owns
(``NOTIFY_SOCKET``); see ``tests/service_process.py``.
"""

from __future__ import annotations

import itertools
import json
import shutil
import subprocess
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest
from service_process import GANGUE, GangueRun, Notifications, StaticSorter, free_port, http_get

from appliance.base.paths import REPO_ROOT
from appliance.cli.exits import EX_CONFIG

pytestmark = pytest.mark.slow


@pytest.fixture
def sorter(tmp_path: Path) -> Iterator[StaticSorter]:
    s = StaticSorter.build(tmp_path / "sorter")
    yield s
    s.stop()


@pytest.fixture
def notify(tmp_path: Path) -> Iterator[Notifications]:
    n = Notifications(tmp_path / "notify.sock")
    yield n
    n.close()


def _wait(cond: object, timeout_s: float, what: str, run: GangueRun | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():  # type: ignore[operator]
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}" + (f"\n{run.tail()}" if run else ""))


def test_ready_watchdog_health_metrics_and_stopping(sorter: StaticSorter, notify: Notifications) -> None:
    port = free_port()
    run = GangueRun(sorter.config(port), notify.path)
    try:
        t_ready = notify.wait_for("READY=1", 60)
        status = [m for m in notify.lines("STATUS=") if "running" in m or "degraded" in m]
        assert status, notify.lines()
        for i in range(3):
            sorter.write_target(f"ok{i}")
            time.sleep(0.3)
        _wait(lambda: len(run.events("acked")) >= 3, 30, "3 targets acked", run)
        pings = [t for t in notify.times("WATCHDOG=1") if t > t_ready]
        assert len(pings) >= 3, "WATCHDOG_USEC=1 s: a ping every 0.5 s while the pipeline makes progress"
        gaps = [b - a for a, b in itertools.pairwise(pings)]
        assert max(gaps) < 1.0, gaps

        code, body = http_get(port, "/health")
        assert code == 200, body
        doc = json.loads(body)
        assert doc["status"] == "ok" and doc["ready"] and doc["plc"]["connected"]
        assert doc["counters"]["acked"] >= 3 and doc["stalled_threads"] == []
        code, text = http_get(port, "/metrics")
        assert code == 200
        assert 'gangue_targets_total{event="acked"} 3' in text
        assert "gangue_plc_link_up 1" in text
        assert 'gangue_stage_latency_seconds_count{stage="match"} 3' in text
        assert "gangue_match_inliers_count 3" in text
        assert 'gangue_targets_located_total{by="primary"} 3' in text
        assert 'gangue_targets_located_total{by="second_opinion"} 0' in text
        assert "# TYPE gangue_stage_latency_seconds histogram" in text
        assert "gangue_encoder_speed_mm_per_second" in text
        assert http_get(port, "/nothing")[0] == 404
    finally:
        rc = run.terminate()
    assert rc == 0, run.tail()
    assert notify.times("STOPPING=1")
    assert any("target ok0 located" in line for line in run.log)  # one event per line, with the target id


def test_hung_pipeline_stops_the_watchdog_pings(sorter: StaticSorter, notify: Notifications) -> None:
    """The delayed locator with a huge delay on every 2nd target hangs the locate thread for real."""
    port = free_port()
    locator = {"backend": "delayed", "delayed": {"inner": "classical", "delay_s": 1.0e6, "every": 2}}
    run = GangueRun(sorter.config(port, locator=locator, watchdog_stall_s=1.5), notify.path)
    try:
        t_ready = notify.wait_for("READY=1", 60)
        sorter.write_target("first")
        _wait(lambda: run.events("acked") == ["first"], 30, "the first target acked", run)
        assert len([t for t in notify.times("WATCHDOG=1") if t > t_ready]) >= 2
        sorter.write_target("hangs")
        _wait(lambda: any("pipeline hung" in line for line in run.log), 30, "the hang detected", run)
        t_hung = time.monotonic()
        time.sleep(2.5)
        late = [t for t in notify.times("WATCHDOG=1") if t > t_hung]
        assert late == [], "no WATCHDOG=1 while the locate thread is stuck"
        assert any(m.startswith("STATUS=hung: no progress in locate") for m in notify.lines("STATUS="))
        code, body = http_get(port, "/health")
        assert code == 503
        doc = json.loads(body)
        assert doc["status"] == "hung" and doc["stalled_threads"] == ["locate"] and doc["busy"]["locate"] == "hangs"
    finally:
        run.kill()  # what systemd does to a service that stopped pinging (SIGABRT, then SIGKILL)


def test_sigterm_mid_run_and_restart_ack_every_located_target_once(sorter: StaticSorter, notify: Notifications) -> None:
    port = free_port()
    config = sorter.config(port, drain_timeout_s=15.0)
    sorter.plc.ack_delay_s = 0.2  # a slow robot: targets are written and unacknowledged at SIGTERM
    first = GangueRun(config, notify.path)
    runs = [first]
    try:
        notify.wait_for("READY=1", 60)
        for i in range(12):
            sorter.write_target(f"a{i:02d}")
            time.sleep(0.2)
        _wait(lambda: len(first.events("located")) >= 2, 30, "targets located", first)
        rc = first.terminate(timeout_s=40)  # mid-run: several claimed on their way, some unacknowledged
        assert rc == 0, first.tail()
        assert notify.times("STOPPING=1")
        for i in range(6):  # the recognition system goes on while the appliance restarts
            sorter.write_target(f"b{i:02d}")
            time.sleep(0.2)
        second = GangueRun(config, notify.path)
        runs.append(second)
        _wait(lambda: len(notify.times("READY=1")) >= 2, 60, "READY=1 again", second)
        for i in range(4):
            sorter.write_target(f"c{i:02d}")
            time.sleep(0.2)
        written = set(sorter.written)
        _wait(
            lambda: written <= set(first.events("acked")) | set(second.events("acked"))
            | set(first.events("failed")) | set(second.events("failed")),
            60, "every target finished", second,
        )  # fmt: skip
        assert second.terminate() == 0, second.tail()
    finally:
        for r in runs:
            r.kill()
    located = Counter(first.events("located") + second.events("located"))
    acked = Counter(first.events("acked") + second.events("acked"))
    assert set(located) == set(sorter.written), "every target was located (the camera always sees the rock)"
    assert [t for t, n in located.items() if n > 1] == [], "no target located twice"
    assert {t: acked[t] for t in located} == dict.fromkeys(located, 1), "every located target acked exactly once"
    # The robot's side: every target received once (seq -> id from both runs' logs).
    seqs = first.written_seqs() | second.written_seqs()
    received = Counter(seqs[r.seq] for r in sorter.plc.receipts)
    assert received == Counter(dict.fromkeys(located, 1))
    # SIGTERM came mid-run: targets were on their way or unacknowledged, and the first run drained them.
    draining = next(line for line in first.log if "claims stopped; draining" in line)
    assert "0 claimed on their way to the camera, 0 being located, PLC outbox 0 queued, 0 written" not in draining
    assert any("drained in" in line for line in first.log), first.tail()
    assert set(first.events("acked")) == set(first.events("located"))


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    """``systemd-analyze verify`` checks ExecStart exists: verify a copy that points at this venv's gangue."""
    unit = (REPO_ROOT / "systemd" / "gangue.service").read_text(encoding="utf-8")
    assert "ExecStart=/opt/gangue/bin/gangue run --config /etc/gangue/appliance.yaml" in unit
    required = ("Type=notify", "WatchdogSec=", "Restart=on-failure", "StateDirectory=", "NoNewPrivileges=yes")
    required += ("ProtectSystem=strict", "PrivateTmp=yes", "DeviceAllow=char-video4linux", "IPAddressAllow=")
    required += (f"RestartPreventExitStatus={EX_CONFIG}",)  # gangue run's exit status for a configuration error
    for key in required:
        assert key in unit, key
    copy = tmp_path / "gangue.service"
    copy.write_text(unit.replace("/opt/gangue/bin/gangue", str(GANGUE)), encoding="utf-8")
    out = subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "gangue.service" not in out.stderr, out.stderr
    sec = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", str(copy)], capture_output=True, text=True, timeout=60
    )
    if sec.returncode == 0:  # the exposure score docs/operations.md reports (lower is better)
        score = float(sec.stdout.rsplit("Overall exposure level for gangue.service:", 1)[1].split()[0])
        assert score <= 2.0, sec.stdout[-400:]


def test_make_install_stages_a_package_tree(tmp_path: Path) -> None:
    stage = tmp_path / "stage"
    out = subprocess.run(
        ["make", "-s", "install", f"DESTDIR={stage}"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    for rel in (
        "usr/lib/systemd/system/gangue.service",
        "usr/lib/sysusers.d/gangue.conf",
        "usr/lib/tmpfiles.d/gangue.conf",
        "etc/gangue/appliance.yaml",
        "etc/gangue/modbus_map.yaml",
        "etc/gangue/gangue.dbc",
        "usr/share/gangue/models/manifest.json",
        "usr/share/gangue/constraints.txt",
    ):
        assert (stage / rel).is_file(), rel
    # The staged tree carries the exact dependency versions the tests passed with, for the target's pip.
    assert (stage / "usr/share/gangue/constraints.txt").read_bytes() == (REPO_ROOT / "constraints.txt").read_bytes()
    conf = (stage / "etc/gangue/appliance.yaml").read_text(encoding="utf-8")
    assert "models_dir: /usr/share/gangue/models" in conf
    assert "u gangue" in (stage / "usr/lib/sysusers.d/gangue.conf").read_text(encoding="utf-8")
    # Installing again keeps the operator's configuration.
    subprocess.run(["make", "-s", "install", f"DESTDIR={stage}"], cwd=REPO_ROOT, capture_output=True, check=True)
    assert (stage / "etc/gangue/appliance.yaml.new").is_file()
