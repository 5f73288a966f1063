"""Full disks and failing writes, on real files: the storage writers, the delivery journal that holds what
it cannot record and recovers, the spool that never raises from a write, retention, the free-space watch
with its fault bit, and a dead PLC link thread seen as a stall.

Disks fill up through the ``faulty`` storage backend (selected in config, writing real files) and, where
the test may mount, on a real tmpfs of a few pages."""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import os
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from plc_support import assert_delivered_once, make_target, modbus_settings, start_link, start_plc, wait_until
from spool_support import CLASSES, WAIT_S, doc
from test_service_faults import FakeLink

from appliance.base.storage import FaultyStorage, Storage, StorageSettings, open_storage
from appliance.config import config_from_dict
from appliance.service.pipeline import LINK_THREAD, Service
from appliance.service.sdnotify import Notifier
from appliance.service.supervisor import Supervisor
from appliance.spool import SpoolDirectory, SpoolSettings
from calibration.model import SortingCalibration
from drivers.plc.journal import DeliveryJournal
from drivers.plc.outbox import Outbox
from drivers.plc.register_map import load_register_map
from simulator.failing_plc import FailingPlcLink

FAULT = {b.name: 1 << b.bit for b in load_register_map().register("appliance_faults").bits}


def faulty(marker: Path | None = None, after: int = 0) -> StorageSettings:
    return StorageSettings(backend="faulty", fail_while=marker, fail_after_bytes=after)


# ----------------------------------------------------------------------------------- the writers


def test_faulty_writer_fails_like_a_full_disk(tmp_path: Path) -> None:
    w = open_storage(faulty(after=10))
    assert isinstance(w, FaultyStorage)
    w.write_new(tmp_path / "a", b"12345")
    with pytest.raises(OSError) as exc:
        w.write_new(tmp_path / "b", b"1234567890")  # 5 bytes fit, then ENOSPC
    assert exc.value.errno == errno.ENOSPC
    assert not (tmp_path / "b").exists()  # the partial file is gone: it held the space back
    assert (tmp_path / "a").read_bytes() == b"12345" and w.free_bytes(tmp_path) == 0

    marker = tmp_path / "full"
    w2 = open_storage(StorageSettings(backend="faulty", fail_while=marker, errno="EIO"))
    f = w2.open_append(tmp_path / "log")
    f.append(b"one\n")
    marker.touch()
    with pytest.raises(OSError) as exc:
        f.append(b"two\n")
    assert exc.value.errno == errno.EIO and w2.free_bytes(tmp_path) == 0
    marker.unlink()
    f.append(b"three\n")
    f.close()
    assert (tmp_path / "log").read_bytes() == b"one\nthree\n"
    assert open_storage(StorageSettings()).free_bytes(tmp_path) > 0


# ------------------------------------------------------------------------------------ the journal


def test_journal_holds_what_it_cannot_record_and_recovers(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    journal, full = tmp_path / "state" / "j.jsonl", tmp_path / "full"
    storage = open_storage(faulty(full))
    # Retries 30 s apart: the test says when one is due (maintain's clock), however slow the machine.
    ob = Outbox(
        limit=8, max_age_s=60, backend="modbus", journal_path=journal, storage=storage, retry_s=30, retry_max_s=60
    )
    ob.load()
    a, b, c = make_target(1), make_target(2), make_target(3)
    assert ob.put(a)[0]
    ea, _ = ob.take()
    assert ea is not None and ob.assign(ea, 1, 0) and ob.journal_ok

    full.touch()  # the disk fills up
    assert ob.put(b)[0]  # accepted into memory; its submit record fails
    assert not ob.journal_ok and ob.journal_errors == 1
    assert "errno 28" in caplog.text and "no new target is written to the PLC" in caplog.text
    eb, _ = ob.take()
    assert eb is not None and not ob.assign(eb, 2, 1)  # not journalled: must not be written
    assert eb.seq is None and eb.slot is None
    ob.push_front(eb)
    ob.finish(ea)  # the PLC acknowledged a; the record waits in memory
    now = time.monotonic()
    assert ob.maintain(now) is None and ob.journal_errors == 1  # the retry is not due yet
    ob.maintain(now + 60)  # due: the compaction fails too, nothing raised
    assert ob.journal_errors == 2 and not ob.journal_ok
    assert ob.put(c)[0]

    full.unlink()  # space again
    assert ob.maintain(now + 120) is None and ob.journal_ok
    eb, _ = ob.take()
    assert eb is not None and ob.assign(eb, 2, 1)
    state = DeliveryJournal(journal, "modbus").read()  # what a restart would see
    assert [(e.target.target_id, e.seq) for e in state.pending] == [("t002", 2), ("t003", None)]
    assert "t001" in state.done and state.last_seq == 2 and state.corrupt == 0
    assert "writable again" in caplog.text


def test_unreadable_journal_at_start_holds_delivery_then_takes_it_over(tmp_path: Path) -> None:
    state_dir = tmp_path / "state"
    state_dir.write_text("a file where the state directory should be")
    journal = state_dir / "plc-modbus-journal.jsonl"
    ob = Outbox(limit=8, max_age_s=60, backend="modbus", journal_path=journal)
    ob.load()
    assert not ob.journal_ok and ob.journal_errors == 1
    assert ob.put(make_target(5))[0]
    assert ob.put(make_target(7), recovered=True)[0]  # handed back by the spool; the journal says it was acked
    e, _ = ob.take()
    assert e is not None and not ob.assign(e, 1, 0)
    ob.push_front(e)

    # The operator repairs the state directory; it holds the journal of the earlier run.
    state_dir.unlink()
    earlier = DeliveryJournal(journal, "modbus")
    earlier.open()
    earlier.submitted(make_target(6))
    earlier.assigned("t006", 41, 2)
    earlier.submitted(make_target(7))
    earlier.assigned("t007", 42, 3)
    earlier.acked("t007", 42)
    earlier.close()

    replay = ob.maintain(time.monotonic() + 60)
    assert replay is not None and ob.journal_ok
    assert [(x.target.target_id, x.seq, x.slot) for x in replay.in_flight] == [("t006", 41, 2)]
    assert replay.last_seq == 42 and ob.duplicates == 1  # t007 is not delivered twice
    e, _ = ob.take()
    assert e is not None and e.target.target_id == "t005" and ob.assign(e, 43, 0)
    assert ob.take()[0] is None  # t007 was dropped as a duplicate


def test_modbus_link_writes_nothing_it_cannot_journal(cleanup: list[Any], tmp_path: Path) -> None:
    journal, full = tmp_path / "j.jsonl", tmp_path / "full"
    plc = start_plc(cleanup, ack_delay_s=0.01)
    settings = dataclasses.replace(modbus_settings(plc.port), journal_storage=faulty(full), journal_retry_max_s=0.2)
    link, rec = start_link(settings, cleanup, journal)
    first = make_target(1)
    link.submit(first)
    assert link.wait_idle(10)
    full.touch()
    held = [make_target(i) for i in range(2, 6)]
    for t in held:
        link.submit(t)
    time.sleep(0.5)  # many link cycles and journal retries
    st = link.stats()
    assert (st.written, st.queued, st.journal_ok) == (1, 4, False) and st.journal_errors >= 2
    age = link.thread_age_s()
    assert age is not None and age < 1.0  # the link thread lives on
    full.unlink()
    assert link.wait_idle(10)
    assert_delivered_once(plc.receipts, [first, *held])
    assert link.stats().journal_ok and sorted(rec.ids("acked")) == [t.target_id for t in [first, *held]]
    link.shutdown()
    assert DeliveryJournal(journal, "modbus").read().pending == []


@pytest.fixture()
def tiny_tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A real 256 KiB tmpfs, where the test may mount (root without a container's restrictions)."""
    where = tmp_path / "tmpfs"
    where.mkdir()
    try:
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(where)], capture_output=True, timeout=10
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"cannot mount a tmpfs here: {exc}")
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode(errors='replace').strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True, timeout=10)


def fill(directory: Path) -> Path:
    """Fill the file system of ``directory`` to the last byte (a real ENOSPC); returns the filler file."""
    filler = directory / "filler"
    with open(filler, "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 4096)
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
    return filler


def test_journal_and_spool_on_a_real_full_file_system(tiny_tmpfs: Path) -> None:
    journal = tiny_tmpfs / "state" / "j.jsonl"
    ob = Outbox(limit=64, max_age_s=60, backend="modbus", journal_path=journal, storage=Storage())
    ob.load()
    spool = SpoolDirectory(SpoolSettings(directory=tiny_tmpfs / "spool"), CLASSES)
    (tiny_tmpfs / "spool" / "claimed" / "r1.json").write_text("{}")
    filler = fill(tiny_tmpfs)

    for i in range(40):  # a few KiB of records: ENOSPC on the way
        ob.put(make_target(i))
    assert not ob.journal_ok
    e, _ = ob.take()
    assert e is not None and not ob.assign(e, 1, 0)
    ob.push_front(e)
    spool.finish("r1", ok=False, reason="not found: x" * 2000)  # the .reason cannot be written: no raise
    assert spool.write_errors == 1 and (tiny_tmpfs / "spool" / "failed" / "r1.json").exists()
    assert not (tiny_tmpfs / "spool" / "failed" / "r1.reason").exists()  # no partial file left
    assert Storage().free_bytes(tiny_tmpfs) < 4096

    filler.unlink()
    ob.maintain(time.monotonic() + 60)
    assert ob.journal_ok
    e, _ = ob.take()
    assert e is not None and ob.assign(e, 1, 0)
    state = DeliveryJournal(journal, "modbus").read()
    assert len(state.pending) == 40 and state.corrupt == 0  # every target, none torn, after the full disk


# -------------------------------------------------------------------------------------- the spool


def write_pair(root: Path, tid: str) -> None:
    img = np.full((360, 455, 3), 90, np.uint8)
    img[100:200, 150:300] = 200
    assert cv2.imwrite(str(root / f"{tid}.png"), img)
    (root / f"{tid}.json").write_text(json.dumps(doc(tid)), encoding="utf-8")


def test_spool_writes_never_raise_and_are_counted(tmp_path: Path) -> None:
    full = tmp_path / "full"
    spool = SpoolDirectory(SpoolSettings(directory=tmp_path / "spool", storage=faulty(full)), CLASSES)
    write_pair(spool.root, "good")
    (spool.root / "bad.png").write_bytes(b"not a png")
    (spool.root / "bad.json").write_text(json.dumps(doc("bad")), encoding="utf-8")
    full.touch()
    targets, failures = spool.poll(wait_s=WAIT_S)
    assert [t.target_id for t in targets] == ["good"]
    assert [f.target_id for f in failures] == ["bad"] and spool.write_errors == 1
    assert sorted(p.name for p in (spool.root / "failed").iterdir()) == ["bad.json", "bad.png"]  # moved, no reason
    spool.finish("good", ok=False, reason="not found: too few inliers")
    assert spool.write_errors == 2 and (spool.root / "failed" / "good.json").exists()
    full.unlink()
    write_pair(spool.root, "later")
    spool.poll(wait_s=WAIT_S)
    spool.finish("later", ok=False, reason="camera: timeout")
    assert (spool.root / "failed" / "later.reason").read_text().startswith("camera: timeout\n")
    assert spool.write_errors == 2


def test_retention_prunes_by_age_then_by_size_oldest_first(tmp_path: Path) -> None:
    settings = SpoolSettings(directory=tmp_path / "spool", done_max_age_days=2, done_max_mb=0.05, failed_max_mb=0)
    spool = SpoolDirectory(settings, CLASSES)
    now = time.time()
    done, failed = spool.root / "done", spool.root / "failed"

    def outcome(directory: Path, stem: str, age_days: float, size: int, exts: tuple[str, ...]) -> None:
        for ext in exts:
            p = directory / f"{stem}{ext}"
            p.write_bytes(b"x" * size)
            os.utime(p, (now - age_days * 86400, now - age_days * 86400))

    outcome(done, "ancient", 3.0, 100, (".png", ".json"))  # past the age
    for k in range(6):  # 6 pairs of 10 kB, newest last: 60 kB against 50 kB
        outcome(done, f"p{k}", 1.0 - k * 0.1, 5000, (".png", ".json"))
    outcome(done, "p0.1", 0.05, 5000, (".png", ".json"))  # the same id again later: its own outcome
    outcome(failed, "old-refusal", 20.0, 100, (".png", ".json", ".reason"))  # failed/ keeps 30 days
    outcome(failed, "older", 40.0, 100, (".png", ".json", ".reason"))
    result = spool.prune(now)
    left = sorted(p.name for p in done.iterdir())
    assert left == sorted(f"{s}{e}" for s in ("p2", "p3", "p4", "p5", "p0.1") for e in (".png", ".json"))
    assert result.kept_bytes["done"] == 50_000
    assert sorted(p.name for p in failed.iterdir()) == ["old-refusal.json", "old-refusal.png", "old-refusal.reason"]
    assert result.removed == 2 + 2 * 2 + 3 and spool.pruned_files == result.removed
    assert spool.prune(now).removed == 0


def test_a_sparse_file_counts_what_it_holds_on_disk(tmp_path: Path) -> None:
    """A refused pair whose image claims 64 GB but holds nothing on disk: the size cap of failed/ must not delete
    every older outcome to make room for it."""
    settings = SpoolSettings(directory=tmp_path / "spool", failed_max_mb=1)
    spool = SpoolDirectory(settings, CLASSES)
    failed = spool.root / "failed"
    now = time.time()
    for k in range(3):
        p = failed / f"old{k}.reason"
        p.write_text("not found: few_inliers\n")
        os.utime(p, (now - 3600 * (k + 2), now - 3600 * (k + 2)))
    with (failed / "bomb.png").open("wb") as f:
        f.truncate(64 << 30)
    result = spool.prune(now)
    assert result.removed == 0
    assert sorted(p.name for p in failed.iterdir()) == ["bomb.png", "old0.reason", "old1.reason", "old2.reason"]


# ----------------------------------------------------------------------------------- the service


def service_config(tmp_path: Path, **sections: Any) -> Any:
    base: dict[str, Any] = {
        "spool": {"directory": str(tmp_path / "spool")},
        "calibration": {"file": str(tmp_path / "unused.yaml")},
        "state_dir": str(tmp_path / "state"),
        "locator": {"backend": "classical"},
    }
    for key, value in sections.items():
        base[key] = {**base.get(key, {}), **value}
    return config_from_dict(base, file="test")


CAL = SortingCalibration(image_size=(640, 480), homography=np.eye(3), counts_per_mm=20.0, recognition_offset_mm=0)


def test_low_disk_raises_the_fault_and_pauses_claims(tmp_path: Path) -> None:
    full = tmp_path / "full"
    config = service_config(tmp_path, spool={"storage": {"backend": "faulty", "fail_while": str(full)}})
    svc = Service(config, calibration=CAL, plc=None)
    write_pair(svc.spool.root, "r1")
    full.touch()  # free space reads 0 on the spool's file system
    svc.disk.check(time.monotonic())
    assert "below spool.min_free_mb (256)" in svc.disk.low and svc.spool.claims_paused
    assert svc.spool.poll(wait_s=0.2) == ([], [])
    assert (svc.spool.root / "r1.json").exists()  # waits in the inbox, untouched
    m = svc.metrics
    assert m.sample("gangue_disk_free_bytes", {"fs": "spool"}) == 0 and m.sample("gangue_spool_claims_paused") == 1
    assert m.sample("gangue_disk_free_bytes", {"fs": "state"}) == svc.disk.free["state"] > 0

    full.unlink()
    svc.disk.check(time.monotonic())
    assert svc.disk.low == "" and not svc.spool.claims_paused
    targets, _ = svc.spool.poll(wait_s=WAIT_S)
    assert [t.target_id for t in targets] == ["r1"]


def test_disk_fault_bit_and_health(tmp_path: Path) -> None:
    full = tmp_path / "full"
    config = service_config(tmp_path, spool={"storage": {"backend": "faulty", "fail_while": str(full)}})
    svc = Service(config, calibration=CAL, plc=FakeLink())
    full.touch()
    svc.disk.check(time.monotonic())
    now = time.monotonic()
    svc._started_at, svc._ready = now, True  # started just now: no encoder fault yet
    w = svc.update_status(now)
    assert w.faults & FAULT["disk"] and "disk" in w.fault_bits
    _, health = svc.health()
    assert any(d.startswith("disk space low, not claiming") for d in health["degraded"])
    assert health["disk"]["claims_paused"] and health["disk"]["free_bytes"]["spool"] == 0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the injected death
def test_a_dead_plc_link_thread_is_a_stall(tmp_path: Path) -> None:
    frames = tmp_path / "frames"
    frames.mkdir()
    assert cv2.imwrite(str(frames / "f0.png"), np.full((480, 640, 3), 80, np.uint8))
    config = service_config(
        tmp_path,
        plc={"modbus": {"port": free_port()}},
        encoder={"modbus": {"port": free_port()}},
        camera={"files": {"pattern": str(frames)}},
        service={"http": {"enabled": False}, "ready_timeout_s": 0.2, "watchdog_stall_s": 3.0},
    )
    notify = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as srv:
        srv.bind(str(notify))
        srv.settimeout(0.05)
        # The "failing" backend's link (simulator.failing_plc.register() selects it by name in a config).
        svc = Service(config, calibration=CAL, plc=FailingPlcLink(config.plc))
        sup = Supervisor(svc, Notifier({"NOTIFY_SOCKET": str(notify), "WATCHDOG_USEC": "200000"}))
        sup.start()
        try:
            assert wait_until(lambda: svc.stalled() == [LINK_THREAD], 10)
            assert svc.progress()[LINK_THREAD] == float("inf")
            healthy, doc_ = svc.health()
            assert not healthy and doc_["status"] == "hung" and doc_["stalled_threads"] == [LINK_THREAD]
            assert wait_until(lambda: "stalled" in svc.status().fault_bits, 5)
            assert 'gangue_fault_bit{bit="stalled"} 1.0' in svc.metrics.render()
            time.sleep(0.5)
            assert sup.pings == 0  # the watchdog pings are withheld: systemd restarts the service
            assert sup.status_line().startswith(f"hung: no progress in {LINK_THREAD}")
            seen: list[bytes] = []
            deadline = time.monotonic() + 2
            while time.monotonic() < deadline and not any(b"hung" in m for m in seen):
                with contextlib.suppress(TimeoutError):
                    seen.append(srv.recv(4096))
            assert not any(m.startswith(b"WATCHDOG=1") for m in seen)
            assert any(b"STATUS=hung: no progress in plc-link" in m for m in seen)
        finally:
            sup.stop()
    assert svc.stalled() == []  # stopped: nothing is watched
