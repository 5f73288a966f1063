"""The real ``gangue run`` as systemd runs it: sd_notify readiness and watchdog, a hung pipeline,
health and metrics over HTTP, graceful SIGTERM and a restart that resumes without losing or
duplicating a target. The unit file itself is checked with ``systemd-analyze verify``, and the service
runs under the unit's own sandbox directives (``tests/unit_sandbox.py``) with ONNX Runtime loaded.

Everything is on 127.0.0.1 (simulated PLC, health endpoint) or a unix socket the test owns
(``NOTIFY_SOCKET``); see ``tests/service_process.py``.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest
from service_process import GANGUE, GangueRun, Notifications, StaticSorter, free_port, http_get
from unit_sandbox import NOT_APPLIED, read_service

from appliance.base.paths import REPO_ROOT
from appliance.cli.exits import EX_CONFIG

pytestmark = pytest.mark.slow
UNIT = REPO_ROOT / "systemd" / "gangue.service"
SANDBOX = Path(__file__).with_name("unit_sandbox.py")
NOBODY = 65534  # stands in for User=gangue (the unit's user need not exist on a development machine)
RESTART_LEAD_MM = 4000.0  # 10 s of belt travel at 400 mm/s: room for a restart on a loaded 2-core machine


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
        assert "encoder" not in status[0], status  # READY comes after the first encoder sample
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
        assert 'gangue_targets_total{event="acked"} 3.0' in text
        assert "gangue_plc_link_up 1.0" in text
        assert 'gangue_stage_latency_seconds_count{stage="match"} 3.0' in text
        assert "gangue_match_inliers_count 3.0" in text
        assert 'gangue_targets_located_total{by="primary"} 3.0' in text
        assert 'gangue_targets_located_total{by="second_opinion"} 0.0' in text
        assert "# TYPE gangue_stage_latency_seconds histogram" in text
        assert "gangue_encoder_speed_meters_per_second" in text and "process_resident_memory_bytes" in text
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
        # The recognition system goes on while the appliance restarts. These rocks are reported far enough up
        # the belt that the restarted service is ready before they reach the camera (a start-up takes longer
        # than the 2 s from recognition to trigger on a loaded machine, and the static frame cannot show a rock
        # that has moved past the trigger line).
        for i in range(6):
            sorter.write_target(f"b{i:02d}", upstream_mm=RESTART_LEAD_MM)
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
    reasons = [line for line in first.log + second.log if re.search(r"target \S+ failed", line)]
    assert set(located) == set(sorter.written), f"every target was located (each is captured on time): {reasons}"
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
    required: tuple[str, ...] = (
        "Type=notify",
        "WatchdogSec=",
        "Restart=on-failure",
        "StateDirectory=",
        "NoNewPrivileges=yes",
    )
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


def test_unit_sizes_and_recovers(tmp_path: Path) -> None:
    """The spool keeps the recognition system's mode; memory and task limits; a failure that is not left silent."""
    service = read_service(UNIT)
    assert service["StateDirectory"] == ["gangue gangue/state"], "StateDirectoryMode would reset the spool at start"
    tmpfiles = (REPO_ROOT / "systemd" / "gangue.tmpfiles").read_text(encoding="utf-8")
    assert re.search(r"^d /var/lib/gangue/spool +2770 gangue +gangue", tmpfiles, re.M)
    assert service["ExecStartPre"] == ["+/usr/bin/systemd-tmpfiles --create /usr/lib/tmpfiles.d/gangue.conf"]
    for key in ("MemoryHigh", "MemoryMax", "TasksMax"):
        assert service.get(key), key
    assert _bytes(service["MemoryHigh"][-1]) < _bytes(service["MemoryMax"][-1])
    unit = UNIT.read_text(encoding="utf-8")
    assert "OnFailure=gangue-failed.service" in unit and "StartLimitBurst=" in unit
    handler = REPO_ROOT / "systemd" / "gangue-failed"
    assert subprocess.run(["sh", "-n", str(handler)], capture_output=True).returncode == 0
    text = handler.read_text(encoding="utf-8")
    assert '"$status" = 78' in text and "systemd-run --unit=gangue-retry --on-active=" in text
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not installed")
    failed = (REPO_ROOT / "systemd" / "gangue-failed.service").read_text(encoding="utf-8")
    copy = tmp_path / "gangue-failed.service"
    copy.write_text(failed.replace("/usr/lib/gangue/gangue-failed", str(handler)), encoding="utf-8")
    out = subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "gangue-failed.service" not in out.stderr, out.stderr


def _bytes(size: str) -> int:
    units = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}
    return int(size[:-1]) * units[size[-1]] if size[-1] in units else int(size)


def _sandbox_usable() -> str:
    if os.geteuid() != 0:
        return "the sandbox needs root (mount namespace, uid change)"
    if shutil.which("systemd-analyze") is None:
        return "systemd-analyze not installed (it expands the unit's syscall groups)"
    try:
        import ctypes.util

        if ctypes.util.find_library("seccomp") is None:
            return "libseccomp not installed"
    except OSError:
        return "libseccomp not loadable"
    return ""


needs_sandbox = pytest.mark.skipif(bool(_sandbox_usable()), reason=_sandbox_usable() or "usable")


@pytest.fixture
def open_dir() -> Iterator[Path]:
    """A directory the unprivileged service user can reach (pytest's tmp_path is root's alone)."""
    d = Path(tempfile.mkdtemp(prefix="gangue-sandbox-"))
    d.chmod(0o755)
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _sandboxed(command: list[str], writable: list[Path], workdir: Path) -> list[str]:
    args = [sys.executable, str(SANDBOX), str(UNIT), "--user", str(NOBODY), "--workdir", str(workdir)]
    for d in writable:
        args += ["--writable", str(d)]
    return [*args, "--", *command]


@needs_sandbox
def test_sandbox_refuses_what_the_unit_forbids(open_dir: Path) -> None:
    """The check below is only worth something if the sandbox bites: each restriction is seen refusing."""
    rw = open_dir / "rw"
    rw.mkdir()
    os.chown(rw, NOBODY, NOBODY)
    probe = open_dir / "probe.py"
    probe.write_text(
        "import errno, json, mmap, os, socket\n"
        "out = {}\n"
        "def attempt(name, fn):\n"
        "    try:\n"
        "        fn(); out[name] = 'ok'\n"
        "    except OSError as e:\n"
        "        out[name] = errno.errorcode[e.errno]\n"
        f"attempt('write_rw', lambda: open({str(rw / 'x')!r}, 'w').close())\n"
        f"attempt('write_repo', lambda: open({str(REPO_ROOT / 'sandbox-probe')!r}, 'w').close())\n"
        "attempt('wx_mmap', lambda: mmap.mmap(-1, 4096, prot=7))\n"
        "attempt('af_packet', lambda: socket.socket(socket.AF_PACKET, socket.SOCK_RAW))\n"
        "attempt('af_inet', lambda: socket.socket(socket.AF_INET, socket.SOCK_STREAM).close())\n"
        "attempt('setaffinity', lambda: os.sched_setaffinity(0, {0}))\n"
        "import ctypes\n"
        "libc = ctypes.CDLL(None, use_errno=True)\n"
        "def new_user_ns():\n"  # unprivileged users may create one: only the filter refuses it
        "    if libc.unshare(0x10000000) != 0:\n"
        "        raise OSError(ctypes.get_errno(), 'unshare')\n"
        "attempt('unshare', new_user_ns)\n"
        "attempt('list_root', lambda: os.listdir('/root/.ssh'))\n"
        "status = open('/proc/self/status').read()\n"
        "out['status'] = {k: v.strip() for k, v in (l.split(':', 1) for l in status.splitlines())}\n"
        "print(json.dumps(out))\n",
        encoding="utf-8",
    )
    out = subprocess.run(_sandboxed([sys.executable, str(probe)], [rw], rw), capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert got["write_rw"] == "ok" and got["af_inet"] == "ok"
    assert got["write_repo"] == "EROFS", "ProtectSystem=strict"
    assert got["wx_mmap"] == "EPERM", "MemoryDenyWriteExecute"
    assert got["af_packet"] == "EAFNOSUPPORT", "RestrictAddressFamilies"
    assert got["setaffinity"] == "EPERM", "SystemCallFilter=~@resources"
    assert got["unshare"] == "EPERM", "RestrictNamespaces"
    assert got["list_root"] in ("ENOENT", "EACCES"), "ProtectHome"
    status = got["status"]
    assert status["NoNewPrivs"] == "1" and status["Seccomp"] == "2" and int(status["Seccomp_filters"]) >= 5
    assert status["CapEff"] == status["CapBnd"] == "0000000000000000"
    assert status["Uid"].split()[0] == str(NOBODY)


class SandboxedRun(GangueRun):
    """``gangue run`` started through ``tests/unit_sandbox.py`` (the exec keeps the pid)."""

    def __init__(self, command: list[str], notify: Path, watchdog_usec: int = 1_000_000) -> None:
        env = dict(os.environ, NOTIFY_SOCKET=str(notify), WATCHDOG_USEC=str(watchdog_usec))
        env.pop("WATCHDOG_PID", None)
        env.pop("JOURNAL_STREAM", None)
        self.proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True)
        self.log: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def status(self) -> dict[str, str]:
        text = Path(f"/proc/{self.proc.pid}/status").read_text()
        return {k: v.strip() for k, v in (line.split(":", 1) for line in text.splitlines())}


@needs_sandbox
def test_service_locates_a_target_under_the_units_sandbox(open_dir: Path) -> None:
    """``gangue run`` with the default (imssp) locator, ONNX Runtime loaded, under the unit's own
    directives as ``tests/unit_sandbox.py`` applies them without a systemd manager (see its docstring for
    what it applies; ``NOT_APPLIED`` lists what it cannot: cgroup limits, the device and IP firewalls,
    the manager's restart logic). Peak RSS and threads are compared with MemoryHigh and TasksMax."""
    service = read_service(UNIT)
    assert {"MemoryMax", "TasksMax", "DeviceAllow", "IPAddressDeny"} <= set(NOT_APPLIED)
    sorter = StaticSorter.build(open_dir / "sorter")
    notify = Notifications(open_dir / "notify.sock")
    os.chmod(notify.path, 0o777)
    run: SandboxedRun | None = None
    try:
        for d in (sorter.spool, sorter.root / "state"):
            d.mkdir()
            os.chown(d, NOBODY, NOBODY)
        config = sorter.config(free_port(), locator={"backend": "imssp"})
        run = SandboxedRun(
            _sandboxed([str(GANGUE), "run", "--config", str(config)], [sorter.spool, sorter.root / "state"],
                       sorter.root / "state"),
            notify.path,
        )  # fmt: skip
        notify.wait_for("READY=1", 120)
        sorter.write_target("sandboxed")
        _wait(lambda: run.events("acked") == ["sandboxed"], 60, "the target located and acked", run)
        assert any("target sandboxed located" in line for line in run.log), run.tail()
        maps = Path(f"/proc/{run.proc.pid}/maps").read_text()
        assert "onnxruntime" in maps, "ONNX Runtime is loaded in the service process"
        status = run.status()
        assert status["Seccomp"] == "2" and int(status["Seccomp_filters"]) >= 5 and status["NoNewPrivs"] == "1"
        assert status["Uid"].split()[0] == str(NOBODY) and status["CapEff"] == "0000000000000000"
        threads, peak_kib = int(status["Threads"]), int(status["VmHWM"].split()[0])
        print(f"sandboxed gangue run: {threads} threads, peak RSS {peak_kib / 1024:.0f} MiB")
        assert threads * 4 <= int(service["TasksMax"][-1]), threads
        assert peak_kib * 1024 < _bytes(service["MemoryHigh"][-1]), peak_kib
        assert not any("Traceback" in line or "Operation not permitted" in line for line in run.log), run.tail()
        run.proc.send_signal(signal.SIGTERM)
        assert run.proc.wait(timeout=40) == 0, run.tail()
    finally:
        if run is not None:
            run.kill()
        notify.close()
        sorter.stop()
