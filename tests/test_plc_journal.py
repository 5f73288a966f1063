"""Delivery journal, outbox policy (age, duplicates, enable hold) and appliance restarts with the
Modbus link against the real SimulatedPlc on 127.0.0.1: every located target reaches the PLC once."""

from __future__ import annotations

import json
import logging
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from plc_support import (
    assert_delivered_once,
    free_port,
    make_target,
    modbus_settings,
    start_link,
    start_plc,
    wait_until,
)
from pymodbus.client import ModbusTcpClient

from drivers.plc.journal import DeliveryJournal
from drivers.plc.outbox import Outbox


def records(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]


# ------------------------------------------------------------------------------------- journal


def test_journal_replays_what_is_pending_and_compacts(tmp_path: Path) -> None:
    path = tmp_path / "state" / "j.jsonl"  # the directory is made on open
    j = DeliveryJournal(path, "modbus")
    assert j.open().pending == []
    t = [make_target(i, captured_at=1000.0 + i) for i in range(4)]
    for target in t:
        j.submitted(target)
    j.assigned(t[0].target_id, 5, 1)
    j.assigned(t[1].target_id, 6, 2)
    j.acked(t[0].target_id, 5)
    j.dropped(t[3].target_id, "too_old")
    j.close()
    j.close()  # safe twice

    state = DeliveryJournal(path, "modbus").open()
    assert [(e.target, e.seq, e.slot) for e in state.pending] == [(t[1], 6, 2), (t[2], None, None)]
    assert state.last_seq == 6
    assert set(state.done) == {t[0].target_id, t[3].target_id}
    assert state.corrupt == 0
    # Compacted: header, the two finished ids, then submit (+ assign) of what is pending.
    ops = [r["op"] for r in records(path)]
    assert ops == ["open", "done", "done", "submit", "assign", "submit"]
    assert records(path)[0]["last_seq"] == 6


def test_journal_skips_corrupt_and_torn_lines(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "j.jsonl"
    j = DeliveryJournal(path, "modbus")
    j.open()
    j.submitted(make_target(1))
    j.submitted(make_target(2))
    j.assigned("t002", 9, 0)
    j.close()
    with open(path, "ab") as f:
        f.write(b'{"op":"submit","id":"t003","target":{"x_mm":"a lot"}}\n')  # wrong types
        f.write(b"\xff\xfe not even utf-8\n")
        f.write(b'{"op":"assign","id":"nobody","seq":3,"slot":0}\n')  # unknown target
        f.write(b'{"op":"ack","id":"t00')  # torn by a crash
    caplog.set_level(logging.WARNING, logger="drivers.plc.journal")
    state = DeliveryJournal(path, "modbus").open()
    assert state.corrupt == 4
    assert [(e.target.target_id, e.seq) for e in state.pending] == [("t001", None), ("t002", 9)]
    assert "skipped 4 corrupt line(s)" in caplog.text
    # Compaction dropped the bad lines: the next start reads a clean file.
    assert DeliveryJournal(path, "modbus").open().corrupt == 0


def test_outbox_refuses_duplicates_and_drops_old_targets(tmp_path: Path) -> None:
    ob = Outbox(limit=2, max_age_s=1.0, backend="modbus", journal_path=tmp_path / "j.jsonl")
    assert ob.load().in_flight == []
    now = time.time()
    fresh, old = make_target(1, captured_at=now), make_target(2, captured_at=now - 5)
    assert ob.put(fresh) == (True, [])
    assert ob.put(fresh) == (False, [])  # already queued
    assert ob.put(old)[0]
    entry, dropped = ob.take(now)
    assert entry is not None and entry.target == fresh and dropped == []
    ob.assign(entry, 7, 0)
    ob.finish(entry)
    assert ob.put(fresh, recovered=True) == (False, [])  # handed back by the spool after a crash
    assert ob.put(fresh)[0]  # the same id again later is a new target
    assert [d.reason for d in ob.expire(now)] == ["too_old"]  # old passed the robot
    assert (ob.dropped, ob.expired, ob.duplicates) == (1, 1, 2)
    # Overflow drops the oldest queued.
    ok, dropped = ob.put(make_target(3, captured_at=now))
    ok2, dropped2 = ob.put(make_target(4, captured_at=now))
    assert ok and ok2 and [d.entry.target.target_id for d in dropped2] == ["t001"] and dropped == []
    assert [d.reason for d in dropped2] == ["outbox_full"]


def test_unwritable_state_dir_holds_delivery(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("x")
    caplog.set_level(logging.ERROR, logger="drivers.plc.outbox")
    ob = Outbox(limit=4, max_age_s=10, backend="modbus", journal_path=blocker / "j.jsonl")
    ob.load()
    assert not ob.journal_ok and ob.journal_errors == 1
    assert "cannot read" in caplog.text and "errno" in caplog.text
    assert ob.put(make_target(1))[0]  # queued in memory, never raised
    entry, _ = ob.take()
    assert entry is not None and not ob.assign(entry, 1, 0)  # but not written to the PLC unjournalled


# ------------------------------------------------------------------- appliance restart (Modbus)


@pytest.mark.parametrize("plc_restarts_meanwhile", [False, True])
def test_link_killed_mid_run_delivers_every_target_exactly_once(
    cleanup: list[Any], tmp_path: Path, plc_restarts_meanwhile: bool
) -> None:
    journal = tmp_path / "plc-modbus-journal.jsonl"
    plc = start_plc(cleanup, ack_delay_s=0.03)
    targets = [make_target(i) for i in range(20)]
    link1, rec1 = start_link(modbus_settings(plc.port), cleanup, journal)
    for t in targets:
        link1.submit(t)
    assert wait_until(lambda: link1.stats().acked >= 6)
    link1.shutdown()  # the appliance dies: no drain, slots in flight, targets queued
    st = link1.stats()
    assert st.queued + st.in_flight > 0
    if plc_restarts_meanwhile:
        plc.restart()  # every register 0: the PLC forgot the slots it had not acknowledged
    link2, rec2 = start_link(modbus_settings(plc.port), cleanup, journal)
    assert link2.stats().replayed == 20 - st.acked
    assert link2.wait_idle(10)
    assert_delivered_once(plc.receipts, targets)
    acked = rec1.ids("acked") + rec2.ids("acked")
    assert sorted(acked) == sorted(t.target_id for t in targets)  # each acknowledged once, across both runs
    assert all(e.replayed for e in rec2.of("acked"))
    assert DeliveryJournal(journal, "modbus").open().pending == []


def test_crash_states_in_the_journal_are_each_resolved(cleanup: list[Any], tmp_path: Path) -> None:
    """A: acked by the PLC before the crash (ack not journalled); B: written, not yet consumed;
    C: seq journalled, never written; D: still queued. Only B, C and D reach the robot, each once."""
    plc = start_plc(cleanup)
    plc.ack_enabled = False
    box = plc.map.mailbox
    a, b, c, d = (make_target(i) for i in range(4))
    client = ModbusTcpClient("127.0.0.1", port=plc.port, timeout=1)
    assert client.connect()
    for slot, target, seq, ack in ((0, a, 10, 10), (1, b, 11, 0)):
        client.write_registers(box.slot_address(slot) + box.block_offset, box.encode_block(target, seq), device_id=1)
        client.write_registers(box.address(slot, "valid"), [1], device_id=1)
        client.write_registers(box.address(slot, "ack"), [ack], device_id=1)
    client.close()
    journal = tmp_path / "j.jsonl"
    j = DeliveryJournal(journal, "modbus")
    j.open()
    for target, seq, slot in ((a, 10, 0), (b, 11, 1), (c, 12, 2), (d, None, None)):
        j.submitted(target)
        if seq is not None:
            j.assigned(target.target_id, seq, slot)
    j.close()

    link, rec = start_link(modbus_settings(plc.port), cleanup, journal)
    assert wait_until(lambda: len(rec.of("acked")) == 1 and len(rec.of("written")) == 3)
    assert rec.ids("acked") == ["t000"]  # A completed from the PLC's ack, not sent again
    written = {e.target.target_id: e.seq for e in rec.of("written")}
    assert written == {"t001": 11, "t002": 12, "t003": 13}  # same seqs; D numbered after the journal
    assert plc.read_slot(2).seq == 12  # C in its journalled slot
    plc.ack_enabled = True
    assert link.wait_idle(5)
    assert_delivered_once(plc.receipts, [b, c, d])
    assert link.stats().replayed == 4


# ----------------------------------------------------------------------------------- policies


def test_targets_that_passed_the_robot_are_dropped_not_silently(cleanup: list[Any]) -> None:
    port = free_port()  # no PLC yet: the targets wait in the outbox
    link, rec = start_link(modbus_settings(port, max_target_age_s=0.3), cleanup, None)
    now = time.time()
    old = [make_target(i, captured_at=now) for i in range(3)]
    timeless = make_target(9)  # no capture time: never ages out
    for t in [*old, timeless]:
        link.submit(t)
    assert wait_until(lambda: len(rec.of("dropped")) == 3, 3)
    assert {e.reason for e in rec.of("dropped")} == {"too_old"}
    st = link.stats()
    assert (st.dropped, st.expired, st.queued) == (3, 3, 1)
    plc = start_plc(cleanup, port=port)
    assert link.wait_idle(5)
    assert_delivered_once(plc.receipts, [timeless])


def test_enable_zero_holds_delivery_until_enable(cleanup: list[Any]) -> None:
    plc = start_plc(cleanup)
    plc.write_register("plc_command", 0)
    link, rec = start_link(modbus_settings(plc.port), cleanup, None)
    targets = [make_target(i) for i in range(3)]
    for t in targets:
        link.submit(t)
    assert wait_until(lambda: link.stats().held)
    time.sleep(0.2)
    st = link.stats()
    assert (st.queued, st.written, st.connected) == (3, 0, True)
    assert rec.of("written") == []
    plc.write_register("plc_command", plc.map.register("plc_command").mask("enable"))
    assert link.wait_idle(5)
    assert not link.stats().held
    assert_delivered_once(plc.receipts, targets)


def test_duplicate_submit_is_refused_and_counted(cleanup: list[Any]) -> None:
    plc = start_plc(cleanup)
    plc.ack_enabled = False
    link, _ = start_link(modbus_settings(plc.port), cleanup, None)
    t = make_target(1)
    assert link.submit(t) is True
    assert link.submit(replace(t, x_mm=1.0)) is False  # same id while in flight
    assert link.stats().duplicates_ignored == 1
    plc.ack_enabled = True
    assert link.wait_idle(5)
    assert_delivered_once(plc.receipts, [t])


def test_journal_is_compacted_while_running(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("drivers.plc.outbox.COMPACT_EVERY", 10)
    path = tmp_path / "j.jsonl"
    ob = Outbox(limit=100, max_age_s=10, backend="modbus", journal_path=path)
    ob.load()
    for i in range(40):  # 3 records per delivered target
        ob.put(make_target(i))
        entry, _ = ob.take()
        assert entry is not None
        ob.assign(entry, i + 1, i % 4)
        ob.finish(entry)
    ob.put(make_target(98))  # will be in flight
    ob.put(make_target(99))  # stays queued
    flying, _ = ob.take()
    assert flying is not None and flying.target.target_id == "t098"
    ob.assign(flying, 41, 2)
    ob.close()
    assert len(records(path)) < 40 + 15  # header + done ids + a few records since the last compaction
    state = DeliveryJournal(path, "modbus").open()
    assert sorted((e.target.target_id, e.seq) for e in state.pending) == [("t098", 41), ("t099", None)]
    assert state.last_seq == 41 and len(state.done) == 40


def test_an_id_submitted_again_after_it_finished_is_replayed(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    j = DeliveryJournal(path, "modbus")
    j.open()
    first, again = make_target(1), replace(make_target(1), x_mm=5.0)
    j.submitted(first)
    j.assigned("t001", 1, 0)
    j.acked("t001", 1)
    j.submitted(again)  # the recognition system reused the id for a new rock
    j.close()
    state = DeliveryJournal(path, "modbus").open()
    assert [e.target for e in state.pending] == [again] and "t001" not in state.done
