"""CAN: the DBC contract (cantools), CanPlcLink and CanEncoder against SimulatedCanPlc on python-can's
in-process ``virtual`` interface. Every target reaches the robot exactly once, through every fault."""

from __future__ import annotations

import itertools
import logging
import time
import uuid
from dataclasses import replace
from pathlib import Path
from typing import Any

import can
import pytest
from plc_support import Recorder, assert_delivered_once, can_settings, make_target, wait_until

from appliance.base.backoff import Backoff
from appliance.base.errors import BackendUnavailableError, ConfigError, EncoderStaleError, PlcProtocolError
from appliance.base.paths import REPO_ROOT
from appliance.tracker import EncoderTrack
from drivers.encoder.base import open_encoder
from drivers.encoder.can import CanEncoder
from drivers.encoder.settings import CanEncoderSettings, EncoderSettings
from drivers.plc.base import open_plc_link
from drivers.plc.can import CanPlcLink, open_bus
from drivers.plc.dbc import FrameRangeError, assemble_target, load_dbc, markdown_table
from drivers.plc.register_map import load_register_map
from drivers.plc.settings import PlcSettings
from simulator.can_plc import SimulatedCanPlc

DBC = REPO_ROOT / "config" / "gangue.dbc"


@pytest.fixture
def channel() -> str:
    return f"gangue-test-{uuid.uuid4().hex[:8]}"  # virtual buses meet by channel name: one per test


def start_plc(channel: str, cleanup: list[Any], **kw: Any) -> SimulatedCanPlc:
    plc = SimulatedCanPlc(channel, **kw)
    cleanup.append(plc)
    plc.start()
    return plc


def start_link(settings: PlcSettings, cleanup: list[Any], **kw: Any) -> tuple[CanPlcLink, Recorder]:
    link = CanPlcLink(settings, **kw)
    rec = Recorder()
    link.add_listener(rec)
    cleanup.append(link)
    link.start()
    return link, rec


# ----------------------------------------------------------------------------------------- DBC


def test_dbc_bits_match_the_register_map() -> None:
    dbc = load_dbc(DBC)
    rmap = load_register_map()
    hb = dbc.message("APPLIANCE_HEARTBEAT")
    for word, prefix, base in (("appliance_status", "status_", 16), ("appliance_faults", "fault_", 32)):
        for b in rmap.register(word).bits:
            sig = hb.get_signal_by_name(f"{prefix}{b.name}")
            assert (sig.start, sig.length) == (base + b.bit, 1)
    for b in rmap.register("plc_command").bits:
        sig = dbc.message("PLC_HEARTBEAT").get_signal_by_name(b.name)
        assert (sig.start, sig.length) == (16 + b.bit, 1)
    assert all(dbc.message(n).length <= 8 for n in dbc.ids)


def test_integrator_doc_can_table_is_generated_from_the_dbc() -> None:
    doc = (REPO_ROOT / "docs" / "integrator.md").read_text(encoding="utf-8")
    assert markdown_table(load_dbc(DBC)) in doc, "run `make doc-tables`"


def test_target_frames_round_trip_to_the_step() -> None:
    dbc = load_dbc(DBC)
    t = replace(make_target(3), x_mm=-123.46, y_mm=838860.7, angle_deg=-89.995, class_code=65535)
    frames = dbc.encode_target(t, 65535)
    assert [n for n, _ in frames] == ["GRASP_POSITION", "GRASP_SHAPE", "GRASP_COMMIT"]  # commit last
    parts = {}
    for name, data in frames:
        part = dbc.decode(dbc.ids[name], data)
        assert part is not None and getattr(part, "seq", None) == 65535
        parts[name] = part
    got = assemble_target(parts)  # type: ignore[arg-type]
    assert got.x_mm == pytest.approx(-123.5)  # nearest 0.1 mm step (cantools alone would truncate)
    assert got.y_mm == pytest.approx(838860.7)
    assert got.angle_deg == pytest.approx(-90.0, abs=0.005 + 1e-9)
    assert (got.class_code, got.encoder_count) == (65535, t.encoder_count)


@pytest.mark.parametrize(
    ("field", "value"), [("x_mm", 1e6), ("y_mm", float("nan")), ("angle_deg", 200.0), ("class_code", 70000)]
)
def test_values_that_do_not_fit_are_refused_at_submit(field: str, value: float) -> None:
    link = CanPlcLink(can_settings("unused"))
    try:
        with pytest.raises(FrameRangeError) as info:
            link.submit(replace(make_target(0), **{field: value}))
        assert isinstance(info.value, PlcProtocolError) and isinstance(info.value, ValueError)
        assert link.stats().queued == 0
    finally:
        link.shutdown()
        link.shutdown()  # safe twice, never started


def test_dbc_errors_name_the_file_and_signal(tmp_path: Path) -> None:
    text = DBC.read_text(encoding="utf-8")
    bad = tmp_path / "no-ready.dbc"
    bad.write_text(text.replace(' SG_ status_ready : 17|1@1+ (1,0) [0|1] "" PLC\n', ""), encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_dbc(bad)
    assert info.value.file == str(bad) and info.value.key == "APPLIANCE_HEARTBEAT.status_ready"
    bad.write_text(text.replace("GRASP_ACK", "GRASP_ACKNOWLEDGE"), encoding="utf-8")
    with pytest.raises(ConfigError, match="GRASP_ACK"):
        load_dbc(bad)
    bad.write_text("this is not a DBC file", encoding="utf-8")
    with pytest.raises(ConfigError, match="not a valid DBC"):
        load_dbc(bad)


def test_backends_are_registered_by_name_and_interface_is_checked(channel: str) -> None:
    link = open_plc_link(can_settings(channel))
    assert isinstance(link, CanPlcLink)
    link.shutdown()
    settings = can_settings(channel)
    with pytest.raises(BackendUnavailableError, match="no interface 'nope'"):
        CanPlcLink(replace(settings, can=replace(settings.can, interface="nope")))


# ---------------------------------------------------------------------------------- delivery


def test_thirty_targets_exactly_once_with_status_in_the_heartbeat(channel: str, cleanup: list[Any]) -> None:
    plc = start_plc(channel, cleanup)
    link, rec = start_link(can_settings(channel), cleanup)
    targets = [make_target(i) for i in range(30)]
    for t in targets:
        link.submit(t)
    assert link.wait_idle(5)
    assert_delivered_once(plc.receipts, targets)
    assert sorted(r.seq for r in plc.receipts) == list(range(1, 31))
    assert rec.ids("acked") == sorted(t.target_id for t in targets)
    st = link.stats()
    assert (st.connected, st.written, st.acked, st.malformed, st.bus_errors) == (True, 30, 30, 0, 0)
    link.set_status(0b100111, 0b10010000)  # running, ready, encoder_ok, belt_moving; journal + can_bus faults
    assert wait_until(lambda: (hb := plc.appliance_heartbeat) is not None and hb.status == 0b100111)
    hb = plc.appliance_heartbeat
    assert hb is not None and hb.faults == 0b10010000
    assert link.plc_command == 1 and link.plc_heartbeat is not None


def test_a_plc_of_another_protocol_version_gets_nothing_until_it_agrees(
    channel: str, cleanup: list[Any], caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="drivers.plc.can")
    plc = SimulatedCanPlc(channel)
    plc.protocol_version = 1
    cleanup.append(plc)
    plc.start()
    link, _ = start_link(can_settings(channel), cleanup)
    targets = [make_target(i) for i in range(5)]
    for t in targets:
        link.submit(t)
    assert wait_until(lambda: link.stats().protocol_mismatch)
    st = link.stats()
    assert (st.connected, st.protocol_version, st.written) == (True, 1, 0) and plc.receipts == []
    rmap = plc.dbc.register_map
    assert f"holds protocol_version 1, the register map {rmap.file} is version {rmap.version}" in caplog.text
    code = rmap.register("appliance_error").code("fault_protocol")
    assert code is not None
    link.set_counters(code, {})  # the error code travels in the appliance heartbeat
    assert wait_until(lambda: (hb := plc.appliance_heartbeat) is not None and hb.error_code == code)
    plc.protocol_version = rmap.version
    assert link.wait_idle(5)
    assert_delivered_once(plc.receipts, targets)
    assert not link.stats().protocol_mismatch


def test_slow_ack_resends_with_the_same_seq_and_is_not_received_twice(channel: str, cleanup: list[Any]) -> None:
    plc = start_plc(channel, cleanup, ack_delay_s=0.25)  # longer than ack_timeout_s: the link resends
    link, rec = start_link(can_settings(channel, ack_timeout_s=0.05), cleanup)
    targets = [make_target(i) for i in range(8)]
    for t in targets:
        link.submit(t)
    assert link.wait_idle(5)
    assert link.resent > 0 and plc.redelivered > 0  # resent, answered DUPLICATE, taken once
    assert_delivered_once(plc.receipts, targets)
    assert len(rec.of("written")) == 8 and len(rec.of("acked")) == 8


def test_no_ack_then_the_robot_comes_back(channel: str, cleanup: list[Any]) -> None:
    plc = start_plc(channel, cleanup)
    plc.ack_enabled = False
    link, _ = start_link(can_settings(channel, window=3, ack_timeout_s=0.05), cleanup)
    targets = [make_target(i) for i in range(7)]
    for t in targets:
        link.submit(t)
    assert wait_until(lambda: link.resent >= 6)  # retrying, never giving up, window full
    st = link.stats()
    assert (st.in_flight, st.queued, st.acked) == (3, 4, 0)
    plc.ack_enabled = True
    assert link.wait_idle(5)
    assert_delivered_once(plc.receipts, targets)


def test_plc_restart_mid_run(channel: str, cleanup: list[Any]) -> None:
    plc = start_plc(channel, cleanup, ack_delay_s=0.02)
    link, _ = start_link(can_settings(channel), cleanup)
    targets = [make_target(i) for i in range(20)]
    for t in targets:
        link.submit(t)
    assert wait_until(lambda: link.stats().acked >= 5)
    plc.restart(down_s=0.5)  # silent longer than plc_timeout_s: the link holds, then resends
    assert link.wait_idle(10)
    assert plc.restarts == 1
    assert_delivered_once(plc.receipts, targets)


def test_garbage_frames_are_counted_logged_and_survived(
    channel: str, cleanup: list[Any], caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING)
    plc = start_plc(channel, cleanup, encoder=lambda: 42)
    link, _ = start_link(can_settings(channel), cleanup)
    enc = CanEncoder(EncoderSettings(backend="can", can=CanEncoderSettings(interface="virtual", channel=channel)))
    cleanup.append(enc)
    assert wait_until(lambda: link.stats().connected)
    # The encoder opens its bus in its own thread; a virtual bus only hears frames sent after that.
    assert wait_until(lambda: enc.counters()["frames"] > 0)
    sent = plc.send_garbage()
    assert wait_until(lambda: link.stats().malformed == sent["link_malformed"])
    assert wait_until(lambda: enc.counters()["malformed"] == sent["encoder_malformed"])
    assert wait_until(lambda: link.stats().bus_errors == sent["error_frames"])
    assert enc.counters()["bus_errors"] == sent["error_frames"]
    # The counters move before the (rate-limited) log call in the link's thread: wait for the text.
    assert wait_until(lambda: "malformed CAN frame ignored" in caplog.text and "CAN error frame" in caplog.text)
    targets = [make_target(i) for i in range(5)]  # and it still works
    for t in targets:
        link.submit(t)
    assert link.wait_idle(15)
    assert_delivered_once(plc.receipts, targets)
    assert enc.read().count == 42


def test_bus_off_closes_and_reopens_the_bus(channel: str, cleanup: list[Any]) -> None:
    plc = start_plc(channel, cleanup, ack_delay_s=0.01)
    link, _ = start_link(can_settings(channel), cleanup)
    targets = [make_target(i) for i in range(12)]
    for t in targets[:6]:
        link.submit(t)
    assert wait_until(lambda: link.stats().acked >= 2)
    plc.bus_off()
    assert wait_until(lambda: link.bus_off_count == 1)
    for t in targets[6:]:
        link.submit(t)
    assert link.wait_idle(5)
    st = link.stats()
    assert st.reconnects >= 1 and st.bus_errors >= 1
    assert_delivered_once(plc.receipts, targets)


def test_bus_that_cannot_be_opened_is_retried_with_backoff(channel: str, cleanup: list[Any]) -> None:
    attempts: list[float] = []

    def flaky(settings: Any) -> Any:
        attempts.append(time.monotonic())
        if len(attempts) <= 3:
            raise can.CanInitializationError("no such device (simulated)")
        return open_bus(settings)

    plc = start_plc(channel, cleanup)
    link, _ = start_link(can_settings(channel), cleanup, bus_factory=flaky)
    link.submit(make_target(1))
    assert link.wait_idle(5)
    gaps = [b - a for a, b in itertools.pairwise(attempts[:4])]
    # Exponential from reopen_delay_s 0.02 (cap 0.1): each wait at least its doubled delay. Lower bounds
    # only, so a loaded CPU (longer gaps) cannot fail it, but a fixed delay would.
    assert gaps[0] >= 0.018 and gaps[1] >= 0.038 and gaps[2] >= 0.075, gaps
    assert_delivered_once(plc.receipts, [make_target(1)])


def test_backoff_doubles_up_to_its_cap_and_resets_on_success() -> None:
    backoff = Backoff(0.02, 0.1)
    assert [backoff.next_wait() for _ in range(5)] == [0.02, 0.04, 0.08, 0.1, 0.1]
    assert backoff.failures == 5
    backoff.reset()
    assert (backoff.failures, backoff.next_wait()) == (0, 0.02)


def test_appliance_restart_with_the_journal(channel: str, cleanup: list[Any], tmp_path: Path) -> None:
    journal = tmp_path / "plc-can-journal.jsonl"
    plc = start_plc(channel, cleanup, ack_delay_s=0.05)
    targets = [make_target(i) for i in range(15)]
    link1, rec1 = start_link(can_settings(channel), cleanup, journal_path=journal)
    for t in targets:
        link1.submit(t)
    assert wait_until(lambda: link1.stats().acked >= 4)
    link1.shutdown()  # killed with targets in flight (some latched by the robot, unacknowledged) and queued
    link2, rec2 = start_link(can_settings(channel), cleanup, journal_path=journal)
    assert link2.stats().replayed == 15 - link1.stats().acked
    assert link2.wait_idle(10)
    assert_delivered_once(plc.receipts, targets)
    assert sorted(rec1.ids("acked") + rec2.ids("acked")) == sorted(t.target_id for t in targets)


def test_without_a_journal_numbering_continues_after_the_plcs_last_seq(channel: str, cleanup: list[Any]) -> None:
    plc = start_plc(channel, cleanup)
    link1, _ = start_link(can_settings(channel), cleanup)
    first = [make_target(i) for i in range(5)]
    for t in first:
        link1.submit(t)
    assert link1.wait_idle(5)
    link1.shutdown()
    link2, rec2 = start_link(can_settings(channel), cleanup)  # a fresh appliance, no journal
    second = [make_target(i) for i in range(5, 10)]
    for t in second:
        link2.submit(t)
    assert link2.wait_idle(5)
    assert sorted(e.seq for e in rec2.of("written")) == [6, 7, 8, 9, 10]
    assert_delivered_once(plc.receipts, first + second)


def test_enable_zero_holds_and_silent_plc_holds(channel: str, cleanup: list[Any]) -> None:
    plc = start_plc(channel, cleanup)
    plc.enable = False
    link, rec = start_link(can_settings(channel), cleanup)
    link.submit(make_target(1))
    assert wait_until(lambda: link.stats().held)
    time.sleep(0.15)
    assert rec.of("written") == []
    plc.enable = True
    assert link.wait_idle(5)
    plc.heartbeat_enabled = False  # the PLC goes quiet: nothing is sent into the void
    assert wait_until(lambda: not link.stats().connected)
    link.submit(make_target(2))
    time.sleep(0.15)
    assert link.stats().queued == 1
    plc.heartbeat_enabled = True
    assert link.wait_idle(5)
    assert_delivered_once(plc.receipts, [make_target(1), make_target(2)])


# ----------------------------------------------------------------------------------- encoder


def test_can_encoder_wraps_and_tells_stale_from_stopped(channel: str, cleanup: list[Any]) -> None:
    value = [2**32 - 3000]
    moving = [True]

    def counter() -> int:
        if moving[0]:
            value[0] += 40  # 40 counts per 5 ms frame
        return value[0]

    plc = start_plc(channel, cleanup, encoder=counter, encoder_period_s=0.005)
    enc = open_encoder(
        EncoderSettings(backend="can", can=CanEncoderSettings(interface="virtual", channel=channel, timeout_s=0.1))
    )
    cleanup.append(enc)
    assert isinstance(enc, CanEncoder)
    track = EncoderTrack(32, speed_window_s=0.1)
    raws: list[int] = []
    deadline = time.monotonic() + 3
    while time.monotonic() < deadline and (len(raws) < 20 or max(raws) < 2**31 or min(raws) > 2**20):
        try:
            sample = enc.read()
        except EncoderStaleError:
            time.sleep(0.005)
            continue
        assert 0 <= sample.count < 2**32
        assert sample.host_time <= time.monotonic()
        raws.append(sample.count)
        track.add(sample)
        time.sleep(0.005)
    assert max(raws) > 2**32 - 3000 and min(raws) < 3000, "the counter crossed the 32-bit wrap"
    latest = track.latest()
    assert latest is not None and latest[1] >= 2**32  # unwrapped onto one continuous axis
    assert track.state(time.monotonic(), 0.1, 100.0) == "running"
    moving[0] = False  # the belt stops; the node keeps sending the same count
    time.sleep(0.15)
    for _ in range(40):
        track.add(enc.read())
        time.sleep(0.005)
    assert track.state(time.monotonic(), 0.1, 100.0) == "stopped"
    plc.stop()  # the node falls silent: the link is dead, not the belt
    time.sleep(0.15)
    with pytest.raises(EncoderStaleError, match="encoder link dead"):
        enc.read()
    assert track.state(time.monotonic(), 0.1, 100.0) == "stale"
    assert enc.counters()["frames"] > 20


def test_failed_send_reopens_the_bus_and_resends(channel: str, cleanup: list[Any]) -> None:
    class BrokenAfter:
        """A real virtual bus whose send fails after a few frames (e.g. ENOBUFS / ENETDOWN at bus-off)."""

        def __init__(self, bus: Any, sends: int) -> None:
            self.bus, self.sends = bus, sends

        def send(self, msg: Any, timeout: float | None = None) -> None:
            self.sends -= 1
            if self.sends < 0:
                raise can.CanOperationError("Failed to transmit: No buffer space available [Error Code 105]")
            self.bus.send(msg, timeout)

        def recv(self, timeout: float | None = None) -> Any:
            return self.bus.recv(timeout)

        def shutdown(self) -> None:
            self.bus.shutdown()

    opened: list[Any] = []

    def factory(settings: Any) -> Any:
        bus = open_bus(settings)
        opened.append(bus)
        return BrokenAfter(bus, 5) if len(opened) == 1 else bus

    plc = start_plc(channel, cleanup)
    link, _ = start_link(can_settings(channel), cleanup, bus_factory=factory)
    targets = [make_target(i) for i in range(6)]
    for t in targets:
        link.submit(t)
    assert link.wait_idle(5)
    assert len(opened) >= 2 and link.stats().reconnects >= 1
    assert_delivered_once(plc.receipts, targets)
