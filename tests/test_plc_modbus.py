"""ModbusPlcLink and ModbusEncoder against the real SimulatedPlc (pymodbus TCP server) on 127.0.0.1."""

from __future__ import annotations

import errno
import logging
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import yaml
from plc_support import (
    Recorder,
    assert_delivered_once,
    free_port,
    make_target,
    start_link,
    start_plc,
    wait_until,
)
from plc_support import modbus_settings as plc_settings
from pymodbus.client import ModbusTcpClient

from appliance.base.errors import EncoderError, PlcProtocolError
from drivers.encoder.base import EncoderSample, EncoderSource, open_encoder
from drivers.encoder.modbus import ModbusEncoder
from drivers.encoder.poller import ProcessPolledEncoder
from drivers.encoder.settings import EncoderSettings
from drivers.plc.base import GraspTarget, PlcLinkStats, open_plc_link
from drivers.plc.modbus import ModbusPlcLink, next_seq
from drivers.plc.register_map import RegisterRangeError, decode_u32, from_registers
from drivers.plc.settings import BUILTIN_REGISTER_MAP, ModbusEndpoint, WordOrder
from simulator.plc import SimulatedPlc
from simulator.robot import Receipt


def assert_events_consistent(rec: Recorder, receipts: list[Receipt], targets: list[GraspTarget]) -> None:
    """One written and one acked event per target, with the seq the robot saw."""
    seq_of = {r.target.encoder_count: r.seq for r in receipts}
    for kind in ("written", "acked"):
        events = rec.of(kind)
        assert sorted(e.target.target_id for e in events) == sorted(t.target_id for t in targets)
        for e in events:
            assert e.seq == seq_of[e.target.encoder_count]


# ------------------------------------------------------------------------------------- delivery


def test_thirty_targets_each_acked_exactly_once(cleanup: list[Any]) -> None:
    plc = start_plc(cleanup)
    link, rec = start_link(plc_settings(plc.port), cleanup)
    targets = [make_target(i) for i in range(30)]
    for t in targets:
        link.submit(t)
    assert link.wait_idle(10)
    assert link.stats() == PlcLinkStats(
        connected=True, queued=0, in_flight=0, written=30, acked=30, dropped=0, reconnects=0, protocol_version=2
    )
    assert_delivered_once(plc.receipts, targets)
    assert_events_consistent(rec, plc.receipts, targets)
    assert sorted(r.seq for r in plc.receipts) == list(range(1, 31))  # fresh PLC: seqs from 1, no gaps
    for slot in range(plc.map.mailbox.slots):  # every slot released after its ack
        s = plc.read_slot(slot)
        assert s.valid == 0 and s.ack == s.seq


def test_open_plc_link_uses_the_registry() -> None:
    link = open_plc_link(plc_settings(free_port()))
    assert isinstance(link, ModbusPlcLink)
    link.shutdown()
    link.shutdown()  # safe twice, also when never started


def test_word_order_cdab_end_to_end(cleanup: list[Any]) -> None:
    plc = start_plc(cleanup, word_order="CDAB")
    link, _ = start_link(plc_settings(plc.port, word_order="CDAB"), cleanup)
    targets = [make_target(i) for i in range(8)]
    for t in targets:
        link.submit(t)
    assert link.wait_idle(5)
    assert_delivered_once(plc.receipts, targets)
    # Raw registers, read by an independent client: the low word comes first.
    box = plc.map.mailbox
    last = {r.slot: r for r in plc.receipts}
    client = ModbusTcpClient("127.0.0.1", port=plc.port, timeout=1)
    try:
        assert client.connect()
        for slot, r in last.items():
            rr = client.read_holding_registers(box.address(slot, "encoder_count"), count=2, device_id=1)
            assert not rr.isError()
            assert decode_u32(rr.registers, "CDAB") == r.target.encoder_count
            rr = client.read_holding_registers(box.address(slot, "x"), count=2, device_id=1)
            assert from_registers(rr.registers, "i32", "CDAB") == round(r.target.x_mm * 10)
    finally:
        client.close()


def test_plc_not_listening_at_start_then_delivers_everything(cleanup: list[Any]) -> None:
    port = free_port()
    link, _ = start_link(plc_settings(port), cleanup)
    targets = [make_target(i) for i in range(10)]
    for t in targets:
        link.submit(t)
    time.sleep(0.3)  # several failed connects with backoff
    st = link.stats()
    assert (st.connected, st.queued, st.in_flight, st.written) == (False, 10, 0, 0)
    plc = start_plc(cleanup, port=port)
    assert link.wait_idle(5)
    assert_delivered_once(plc.receipts, targets)
    assert link.stats().reconnects == 0  # the first connection is not a reconnect


def test_restart_mid_run_loses_and_duplicates_nothing(cleanup: list[Any]) -> None:
    plc = start_plc(cleanup, ack_delay_s=0.004)
    link, rec = start_link(plc_settings(plc.port), cleanup)
    targets = [make_target(i) for i in range(40)]
    for t in targets:
        link.submit(t)
    assert wait_until(lambda: link.stats().acked >= 10)
    plc.restart()
    assert link.wait_idle(10)
    assert plc.restarts == 1
    assert link.stats().reconnects >= 1
    assert_delivered_once(plc.receipts, targets)
    assert_events_consistent(rec, plc.receipts, targets)


def test_restart_with_unacked_slots_rewrites_the_same_seq(cleanup: list[Any]) -> None:
    plc = start_plc(cleanup)
    plc.ack_enabled = False
    link, rec = start_link(plc_settings(plc.port), cleanup)
    targets = [make_target(i) for i in range(6)]
    for t in targets:
        link.submit(t)
    assert wait_until(lambda: len(rec.of("written")) == 4)
    written = {e.seq: e.target for e in rec.of("written")}
    plc.restart()  # every register back to 0: the PLC forgot the four slots
    box = plc.map.mailbox

    def rewritten() -> bool:
        slots = [plc.read_slot(i) for i in range(box.slots)]
        return all(s.valid == 1 for s in slots) and {s.seq for s in slots} == set(written)

    assert wait_until(rewritten)
    assert len(rec.of("written")) == 4  # a rewrite is not a new delivery
    plc.ack_enabled = True
    assert link.wait_idle(5)
    receipts = plc.receipts
    assert_delivered_once(receipts, targets)
    for r in receipts:  # the first four reached the robot under their original seq
        if r.seq in written:
            assert r.target.encoder_count == written[r.seq].encoder_count
    assert_events_consistent(rec, receipts, targets)


def test_restart_after_latch_before_ack_is_not_received_twice(cleanup: list[Any]) -> None:
    # The robot latched the targets but restarted before acknowledging: the link rewrites them with
    # the same seq, and the robot's retained last-seq recognises them as already consumed.
    plc = start_plc(cleanup, ack_delay_s=30.0)
    link, rec = start_link(plc_settings(plc.port), cleanup)
    targets = [make_target(i) for i in range(4)]
    for t in targets:
        link.submit(t)
    assert wait_until(lambda: len(plc.receipts) == 4)
    plc.ack_delay_s = 0.0
    plc.restart()
    assert link.wait_idle(5)
    assert plc.redelivered == 4
    assert_delivered_once(plc.receipts, targets)
    assert_events_consistent(rec, plc.receipts, targets)


def test_dropped_connections_reconnect(cleanup: list[Any]) -> None:
    plc = start_plc(cleanup)
    link, _ = start_link(plc_settings(plc.port), cleanup)
    targets = [make_target(i) for i in range(12)]
    for t in targets[:6]:
        link.submit(t)
    assert link.wait_idle(5)
    assert plc.drop_connections() >= 1
    for t in targets[6:]:
        link.submit(t)
    assert link.wait_idle(5)
    assert link.stats().reconnects >= 1
    assert_delivered_once(plc.receipts, targets)


def test_ack_disabled_fills_slots_then_drains(cleanup: list[Any]) -> None:
    plc = start_plc(cleanup)
    plc.ack_enabled = False
    link, _ = start_link(plc_settings(plc.port), cleanup)
    targets = [make_target(i) for i in range(10)]
    for t in targets:
        link.submit(t)
    assert wait_until(lambda: link.stats().in_flight == 4)
    time.sleep(0.1)
    st = link.stats()
    assert (st.queued, st.in_flight, st.written, st.acked) == (6, 4, 4, 0)
    assert not link.wait_idle(0.05)
    assert plc.receipts == []
    plc.ack_enabled = True
    assert link.wait_idle(5)
    assert_delivered_once(plc.receipts, targets)
    assert link.stats().acked == 10


def test_outbox_overflow_drops_the_oldest(cleanup: list[Any]) -> None:
    port = free_port()
    link, rec = start_link(plc_settings(port, outbox_limit=3), cleanup)
    targets = [make_target(i) for i in range(5)]
    for t in targets:
        link.submit(t)
    assert wait_until(lambda: len(rec.of("dropped")) == 2)
    assert [e.target.target_id for e in rec.of("dropped")] == ["t000", "t001"]
    st = link.stats()
    assert (st.dropped, st.queued) == (2, 3)
    plc = start_plc(cleanup, port=port)
    assert link.wait_idle(5)
    assert_delivered_once(plc.receipts, targets[2:])


def test_submit_rejects_values_that_do_not_fit(cleanup: list[Any]) -> None:
    link = ModbusPlcLink(plc_settings(free_port()))
    cleanup.append(link)
    with pytest.raises(RegisterRangeError, match="x") as info:
        link.submit(replace(make_target(0), x_mm=1e9))
    assert isinstance(info.value, PlcProtocolError) and isinstance(info.value, ValueError)
    with pytest.raises(RegisterRangeError, match="class_code"):
        link.submit(replace(make_target(0), class_code=70000))
    assert link.stats().queued == 0


def test_earlier_runs_unacked_slot_is_not_clobbered(cleanup: list[Any]) -> None:
    plc = start_plc(cleanup)
    plc.ack_enabled = False
    box = plc.map.mailbox
    # An earlier run left seq 77 valid and unacknowledged in slot 0.
    old = make_target(99)
    client = ModbusTcpClient("127.0.0.1", port=plc.port, timeout=1)
    assert client.connect()
    client.write_registers(box.slot_address(0) + box.block_offset, box.encode_block(old, 77), device_id=1)
    client.write_registers(box.address(0, "valid"), [1], device_id=1)
    client.close()
    link, rec = start_link(plc_settings(plc.port), cleanup)
    targets = [make_target(i) for i in range(5)]
    for t in targets:
        link.submit(t)
    assert wait_until(lambda: link.stats().in_flight == 3)
    time.sleep(0.05)
    assert link.stats().in_flight == 3  # slot 0 stays busy
    s0 = plc.read_slot(0)
    assert (s0.seq, s0.valid, s0.target.encoder_count) == (77, 1, old.encoder_count)
    assert sorted(e.seq for e in rec.of("written")) == [78, 79, 80]  # numbering goes on after 77
    plc.ack_enabled = True
    assert link.wait_idle(5)
    assert_delivered_once(plc.receipts, [old, *targets])
    assert plc.read_slot(0).valid == 0


def test_heartbeat_status_and_plc_words(cleanup: list[Any]) -> None:
    plc = start_plc(cleanup, heartbeat_period_s=0.02)
    link, _ = start_link(plc_settings(plc.port), cleanup)
    assert wait_until(lambda: plc.appliance_heartbeat >= 2)
    first = plc.appliance_heartbeat
    assert wait_until(lambda: plc.appliance_heartbeat >= first + 2)
    status = plc.map.register("appliance_status")
    assert plc.read_register("appliance_status") == status.mask("running")
    link.set_status(status.mask("running") | status.mask("ready"), 0b10000)
    assert wait_until(lambda: plc.read_register("appliance_faults") == 0b10000)
    assert plc.read_register("appliance_status") == 0b11
    assert link.plc_command == plc.map.register("plc_command").mask("enable")
    hb = link.plc_heartbeat
    assert hb is not None and wait_until(lambda: (link.plc_heartbeat or 0) > hb)


def test_a_plc_of_another_protocol_version_gets_nothing_until_it_agrees(
    cleanup: list[Any], caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="drivers.plc.modbus")
    plc = start_plc(cleanup, protocol_version=1)
    link, rec = start_link(plc_settings(plc.port), cleanup)
    targets = [make_target(i) for i in range(6)]
    for t in targets:
        link.submit(t)
    assert wait_until(lambda: link.stats().protocol_mismatch)  # after PROTOCOL_GRACE_S
    st = link.stats()
    assert (st.connected, st.protocol_version, st.queued, st.written) == (True, 1, 6, 0)
    version = plc.map.version
    assert f"holds protocol_version 1, the register map {BUILTIN_REGISTER_MAP} is version {version}" in caplog.text
    assert caplog.text.count("holds protocol_version 1") == 1  # once per connection, not per heartbeat
    beat = plc.appliance_heartbeat
    assert wait_until(lambda: plc.appliance_heartbeat != beat)  # the PLC still sees the appliance, and why
    assert all(plc.read_slot(s).seq == 0 for s in range(plc.map.mailbox.slots)) and plc.receipts == []

    plc.write_register("protocol_version", version)  # the PLC program generated from this map
    assert link.wait_idle(10)
    assert_delivered_once(plc.receipts, targets)
    assert f"holds protocol_version {version} now, as the register map: delivery resumes" in caplog.text
    st = link.stats()
    assert (st.protocol_version, st.protocol_mismatch, st.acked) == (version, False, 6)
    assert rec.ids("acked") == sorted(t.target_id for t in targets)


def test_a_mismatch_mid_run_leaves_the_mailbox_alone_until_it_agrees(cleanup: list[Any]) -> None:
    plc = start_plc(cleanup)
    link, _ = start_link(plc_settings(plc.port), cleanup)
    plc.ack_enabled = False
    targets = [make_target(i) for i in range(4)]
    for t in targets[:2]:
        link.submit(t)
    assert wait_until(lambda: link.stats().written == 2)  # in their slots, not yet acknowledged
    plc.write_register("protocol_version", 7)  # the PLC program changed without a reconnect
    assert wait_until(lambda: link.stats().protocol_mismatch)
    for t in targets[2:]:
        link.submit(t)
    plc.ack_enabled = True  # the robot acknowledges what the slots hold; the appliance releases nothing
    box = plc.map.mailbox
    assert wait_until(lambda: len(plc.receipts) == 2)
    time.sleep(0.2)
    taken = [plc.read_slot(s) for s in range(box.slots) if plc.read_slot(s).seq]
    assert len(taken) == 2 and all(s.valid == 1 and s.ack == s.seq for s in taken)
    assert link.stats().written == 2
    plc.write_register("protocol_version", plc.map.version)
    assert link.wait_idle(10)
    assert_delivered_once(plc.receipts, targets)
    assert plc.redelivered == 0


@pytest.mark.parametrize("word_order", ["ABCD", "CDAB"])
def test_error_code_and_counters_are_written_to_their_registers(cleanup: list[Any], word_order: WordOrder) -> None:
    plc = start_plc(cleanup, word_order=word_order)
    link, _ = start_link(plc_settings(plc.port, word_order=word_order), cleanup)
    err = plc.map.register("appliance_error")
    code = err.code("far_from_prediction")
    assert code is not None
    link.set_counters(code, {"located": 2**32 + 5, "acked": 70000, "refused_overload": 3})
    assert wait_until(lambda: plc.read_register("count_acked") == 70000)
    assert plc.read_register("count_located") == 5  # wraps modulo 2**32
    assert plc.read_register("count_refused_overload") == 3
    assert plc.read_register("count_not_found") == 0  # a counter not given is 0
    assert plc.read_register("appliance_error") == code
    link.set_counters(0, {"located": 6, "acked": 70000, "refused_overload": 3})
    assert wait_until(lambda: plc.read_register("count_located") == 6)
    assert plc.read_register("appliance_error") == 0
    with pytest.raises(ValueError, match="16 bits"):
        link.set_counters(70000, {})


def test_plc_refusing_requests_keeps_targets_queued(
    cleanup: list[Any], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # Our map puts the mailbox where this PLC has no registers: every slot read is refused.
    data = yaml.safe_load(BUILTIN_REGISTER_MAP.read_text(encoding="utf-8"))
    data["mailbox"]["base_address"] = 1000
    path = tmp_path / "map.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    plc = start_plc(cleanup)
    settings = plc_settings(plc.port)
    settings = replace(settings, modbus=replace(settings.modbus, register_map=path))
    caplog.set_level(logging.WARNING, logger="drivers.plc.modbus")
    link, _ = start_link(settings, cleanup)
    for i in range(3):
        link.submit(make_target(i))
    assert wait_until(lambda: "refused" in caplog.text)
    time.sleep(0.1)
    st = link.stats()
    assert (st.queued, st.written, st.dropped) == (3, 0, 0)
    assert plc.receipts == []


def test_simulated_plc_refuses_a_busy_port(cleanup: list[Any]) -> None:
    plc = start_plc(cleanup)
    with pytest.raises(RuntimeError, match="could not listen"):
        SimulatedPlc(port=plc.port).start()
    plc.stop()
    plc.stop()  # safe twice
    assert not plc.running


def test_seq_wraps_past_zero() -> None:
    assert next_seq(1) == 2
    assert next_seq(65534) == 65535
    assert next_seq(65535) == 1


# --------------------------------------------------------------------------------------- encoder


def encoder_settings(port: int, word_order: WordOrder = "ABCD", own_process: bool = False) -> EncoderSettings:
    return EncoderSettings(
        modbus=ModbusEndpoint(port=port, timeout_s=0.3, word_order=word_order), own_process=own_process
    )


@pytest.mark.parametrize("word_order", ["ABCD", "CDAB"])
def test_encoder_reads_the_callable_at_read_time(cleanup: list[Any], word_order: WordOrder) -> None:
    value = [0]
    calls = [0]

    def counter() -> int:
        calls[0] += 1
        return value[0]

    plc = start_plc(cleanup, word_order=word_order, encoder=counter)
    enc = open_encoder(encoder_settings(plc.port, word_order))
    cleanup.append(enc)
    assert isinstance(enc, ModbusEncoder)
    for v in (0, 1, 65535, 65536, 0x12345678, 2**31, 2**32 - 2, 2**32 - 1):
        value[0] = v
        before = calls[0]
        t0 = time.monotonic()
        sample = enc.read()
        t1 = time.monotonic()
        assert sample.count == v
        assert calls[0] == before + 1  # computed for this very read
        assert t0 <= sample.host_time <= t1
    value[0] = 2**32 + 5  # a hardware counter wraps modulo 2**32
    assert enc.read().count == 5


def test_encoder_errors_then_reconnects_lazily(cleanup: list[Any]) -> None:
    port = free_port()
    enc = ModbusEncoder(encoder_settings(port))
    cleanup.append(enc)
    with pytest.raises(EncoderError) as info:
        enc.read()
    assert info.value.errno == errno.ECONNREFUSED
    plc = start_plc(cleanup, port=port, encoder=lambda: 4242)
    assert enc.read().count == 4242
    plc.restart()
    # The first read after a restart may still hit the dead socket; the next one reconnects.
    for _ in range(3):
        try:
            assert enc.read().count == 4242
            break
        except EncoderError:
            continue
    else:
        pytest.fail("encoder did not reconnect after the PLC restart")
    enc.shutdown()
    with pytest.raises(EncoderError, match="shut down"):
        enc.read()
    enc.shutdown()  # safe twice


def _sample_with(enc: EncoderSource, count: int, within_s: float = 2.0) -> EncoderSample:
    """The first sample of ``enc`` that reads ``count`` (failed reads reported before it are passed over)."""
    give_up = time.monotonic() + within_s
    while time.monotonic() < give_up:
        try:
            sample = enc.read()
        except EncoderError:
            continue
        if sample.count == count:
            return sample
    pytest.fail(f"no sample read {count} within {within_s} s")


def test_the_modbus_encoder_polls_in_a_process_of_its_own_when_asked(cleanup: list[Any]) -> None:
    value = [7]
    plc = start_plc(cleanup, encoder=lambda: value[0])
    assert isinstance(open_encoder(encoder_settings(plc.port)), ModbusEncoder)  # the default: in this process
    enc = open_encoder(encoder_settings(plc.port, own_process=True))
    cleanup.append(enc)
    assert isinstance(enc, ProcessPolledEncoder) and enc.self_paced
    first = _sample_with(enc, 7)
    for v in (8, 2**32 - 1, 0x12345678):
        t_set = time.monotonic()
        value[0] = v
        sample = _sample_with(enc, v)
        # Stamped by the child on the machine's monotonic clock: after the value changed, within its uncertainty.
        assert sample.host_time + sample.uncertainty_s >= t_set
        assert sample.host_time <= time.monotonic()
        assert 0 < sample.uncertainty_s < 0.3
    times = [enc.read().host_time for _ in range(20)]
    assert times == sorted(times) and times[0] > first.host_time
    # About poll_hz samples a second, paced by the child.
    t0 = time.monotonic()
    n = sum(1 for _ in range(40) if enc.read())
    assert 40 / (time.monotonic() - t0) == pytest.approx(EncoderSettings().poll_hz, rel=0.5), n


def test_the_encoder_process_forwards_errors_and_comes_back_after_it_dies(cleanup: list[Any]) -> None:
    port = free_port()
    enc = open_encoder(encoder_settings(port, own_process=True))
    cleanup.append(enc)
    with pytest.raises(EncoderError) as info:
        enc.read()
    assert info.value.errno == errno.ECONNREFUSED and "cannot connect" in str(info.value)
    start_plc(cleanup, port=port, encoder=lambda: 4242)
    assert _sample_with(enc, 4242).count == 4242
    assert isinstance(enc, ProcessPolledEncoder) and enc.starts == 1
    child = enc._proc
    assert child is not None
    child.kill()
    child.wait()
    with pytest.raises(EncoderError, match="poller process ended"):
        for _ in range(1000):  # the samples it sent before it died come first
            enc.read()
    assert _sample_with(enc, 4242).count == 4242 and enc.starts == 2
    enc.shutdown()
    assert child.poll() is not None and enc._proc is None
    with pytest.raises(EncoderError, match="shut down"):
        enc.read()
    enc.shutdown()  # safe twice
