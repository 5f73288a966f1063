"""``plc.modbus.role: server``: the appliance hosts the mailbox in a real pymodbus TCP server on 127.0.0.1 and the
robot PLC is its client: the simulated robot client (simulator/robot_client.py) and Debian's ``mbpoll``.

The link is ModbusPlcLink with its outbox, journal and handshake unchanged; only the transport differs. The encoder
count the PLC writes into the server reaches the ``plc_server`` encoder, stamped at its arrival.
"""

from __future__ import annotations

import json
import logging
import math
import socket
import statistics
import subprocess
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from plc_support import assert_delivered_once, free_port, make_target, modbus_settings, start_link, wait_until
from pymodbus.client import ModbusTcpClient
from st_subset import load
from test_mbpoll import poll, require_mbpoll

from appliance.base.errors import ConfigError, EncoderError, EncoderStaleError
from appliance.cli import main
from appliance.config import config_from_dict
from appliance.tracker import EncoderTrack
from drivers.encoder.modbus import ModbusEncoder
from drivers.encoder.plc_server import MIN_REFERENCES, PlcServerEncoder
from drivers.encoder.settings import EncoderSettings
from drivers.plc.modbus import ModbusPlcLink
from drivers.plc.modbus_server import ModbusServerTransport, plc_addresses
from drivers.plc.modbus_transport import connect_client
from drivers.plc.pack import FB_NAME, load_sources, structured_text
from drivers.plc.register_map import from_registers, load_register_map, to_registers
from drivers.plc.settings import ModbusEndpoint, PlcSettings, WordOrder
from simulator.demo import demo_config
from simulator.robot_client import SimulatedRobotClient

RMAP = load_register_map()


def server_settings(port: int, **modbus: Any) -> PlcSettings:
    s = modbus_settings(port)
    return replace(s, modbus=replace(s.modbus, role="server", **modbus))


def start_robot(port: int, cleanup: list[Any], **kw: Any) -> SimulatedRobotClient:
    robot = SimulatedRobotClient(port=port, heartbeat_period_s=0.05, **kw)
    cleanup.append(robot)
    robot.start()
    return robot


def test_targets_reach_the_robot_client_exactly_once_across_its_reconnects(
    cleanup: list[Any], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="drivers.plc")
    port = free_port()
    link, rec = start_link(server_settings(port, plc_timeout_s=0.3), cleanup, tmp_path / "journal.jsonl")
    assert isinstance(link.transport, ModbusServerTransport)
    robot = start_robot(port, cleanup, ack_delay_s=0.01)  # it reconnects until the server listens
    targets = [make_target(i) for i in range(24)]
    for t in targets:
        link.submit(t)
    assert wait_until(lambda: link.stats().acked >= 6)
    robot.drop_connections()  # the PLC's connection breaks; it connects again at once
    assert wait_until(lambda: link.stats().acked >= 12)
    robot.refuse_connections(0.6)  # silent longer than plc_timeout_s: the appliance holds, then goes on
    assert link.wait_idle(10)
    assert_delivered_once(robot.receipts, targets)
    assert robot.connects >= 3
    assert rec.ids("acked") == sorted(t.target_id for t in targets)
    st = link.stats()
    assert (st.connected, st.written, st.acked, st.reconnects, st.protocol_version) == (True, 24, 24, 0, RMAP.version)
    assert (
        "PLC away: no write to the Modbus server" in caplog.text and "PLC writing to the Modbus server" in caplog.text
    )
    for slot in range(RMAP.mailbox.slots):  # every slot released after its ack, in the appliance's own registers
        s = robot.read_slot(slot)
        assert s.valid == 0 and s.ack == s.seq


def test_an_appliance_restart_replays_the_journal_into_a_fresh_server(cleanup: list[Any], tmp_path: Path) -> None:
    port, journal = free_port(), tmp_path / "journal.jsonl"
    robot = start_robot(port, cleanup)
    robot.ack_enabled = False  # the robot takes nothing before the restart
    first, rec = start_link(server_settings(port), cleanup, journal)
    targets = [make_target(i) for i in range(6)]
    for t in targets:
        first.submit(t)
    assert wait_until(lambda: len(rec.of("written")) == 4)  # four slots written, two queued
    seqs = {e.target.target_id: e.seq for e in rec.of("written")}
    first.shutdown()  # the server goes with it: its registers are lost, the journal is not
    robot.ack_enabled = True
    second, _ = start_link(server_settings(port), cleanup, journal)
    assert second.wait_idle(10)
    assert_delivered_once(robot.receipts, targets)
    assert {r.target.encoder_count: r.seq for r in robot.receipts if r.seq in seqs.values()} == {
        t.encoder_count: seqs[t.target_id] for t in targets if t.target_id in seqs
    }  # the same seqs as before the restart
    assert second.stats().replayed == 6 and robot.redelivered == 0


def test_mbpoll_as_the_plc_reads_the_mailbox_and_writes_the_ack(cleanup: list[Any]) -> None:
    mbpoll = require_mbpoll()
    port = free_port()
    link, rec = start_link(server_settings(port, plc_timeout_s=30.0), cleanup)
    assert wait_until(lambda: _listening(port))

    def write(address: int, *values: int) -> subprocess.CompletedProcess[str]:
        cmd = [mbpoll, "-m", "tcp", "-a", "1", "-0", "-1", "-r", str(address), "-t", "4", "-p", str(port)]
        return subprocess.run([*cmd, "127.0.0.1", *map(str, values)], capture_output=True, text=True, timeout=10)

    enable = RMAP.register("plc_command").mask("enable")
    version = RMAP.register("protocol_version")
    assert version.address + 2 == RMAP.register("plc_command").address  # version, heartbeat, command: one write
    out = write(version.address, RMAP.version, 1, enable)  # the PLC announces itself
    assert out.returncode == 0, out.stdout + out.stderr
    assert wait_until(lambda: link.stats().connected and link.stats().protocol_version == RMAP.version)
    target = make_target(5)
    link.submit(target)
    assert wait_until(lambda: len(rec.of("written")) == 1)
    box = RMAP.mailbox
    slot = next(s for s in range(box.slots) if _field(poll(mbpoll, port, box.slot_address(s), box.stride), s, "valid"))
    regs = poll(mbpoll, port, box.slot_address(slot), box.stride)
    seq = _field(regs, slot, "seq")
    assert seq == rec.of("written")[0].seq and _field(regs, slot, "ack") == 0
    assert _field(regs, slot, "encoder_count") == target.encoder_count
    assert _field(regs, slot, "x") * box.field("x").scale == pytest.approx(target.x_mm, abs=0.05 + 1e-9)

    refused = write(box.address(slot, "seq"), 7)  # the appliance's register: exception 2, illegal data address
    assert refused.returncode != 0
    assert isinstance(link.transport, ModbusServerTransport) and link.transport.refused_writes == 1

    out = write(box.address(slot, "ack"), seq)  # the PLC has latched it
    assert out.returncode == 0, out.stdout + out.stderr
    assert link.wait_idle(5)
    assert [e.target.target_id for e in rec.of("acked")] == [target.target_id]
    assert _field(poll(mbpoll, port, box.slot_address(slot), box.stride), slot, "valid") == 0  # released
    head = poll(mbpoll, port, 0, 3)
    assert head[RMAP.register("appliance_status").address] & RMAP.register("appliance_status").mask("running")


def test_the_generated_fb_on_a_client_only_plc_takes_every_target_once(cleanup: list[Any]) -> None:
    """The pack's FB_GangueMailbox, interpreted scan by scan, as a PLC without a Modbus server: each scan it copies
    the appliance's registers into Regs, runs the FB and writes back its own registers and the acks."""
    port = free_port()
    link, rec = start_link(server_settings(port), cleanup)
    fb = load(structured_text(load_sources())).instance(FB_NAME)
    regs = [0] * RMAP.size
    fb.bind("Regs", regs)
    fb.set("enable", True)
    fb.set("encoder_count", 12345)
    client = ModbusTcpClient("127.0.0.1", port=port, timeout=1.0, retries=0)
    assert wait_until(lambda: _connects(client, port))
    plc_runs = sorted(a for a in plc_addresses(RMAP) if a < RMAP.mailbox.base_address)
    acks = [RMAP.mailbox.address(s, "ack") for s in range(RMAP.mailbox.slots)]
    targets = [make_target(i) for i in range(10)]
    for t in targets:
        link.submit(t)
    taken: list[tuple[int, int]] = []
    deadline, ms = time.monotonic() + 10, 0
    try:
        while len(rec.of("acked")) < len(targets) and time.monotonic() < deadline:
            for first in range(0, RMAP.size, 125):  # function 3: 125 registers at most a request
                n = min(125, RMAP.size - first)
                rr = client.read_holding_registers(first, count=n, device_id=1)
                assert not rr.isError(), rr  # a block with encoder_count in it reads even before the PLC wrote it
                regs[first : first + n] = rr.registers
            ms += 10
            fb.scan(ms)
            if fb.get("NewTarget"):
                target = fb.get("Target")
                taken.append((target["SEQ"], target["ENCODER_COUNT"]))
            lo, hi = plc_runs[0], plc_runs[-1]
            assert plc_runs == list(range(lo, hi + 1))  # one run in the built-in map: one write
            assert not client.write_registers(lo, regs[lo : hi + 1], device_id=1).isError()
            for a in acks:
                assert not client.write_registers(a, [regs[a]], device_id=1).isError()
    finally:
        client.close()
    assert link.wait_idle(2)
    assert sorted(c for _, c in taken) == sorted(t.encoder_count for t in targets)
    assert len({s for s, _ in taken}) == len(targets)  # each seq once
    assert link.stats().protocol_version == RMAP.version  # the FB wrote MAP_VERSION


def test_the_modbus_encoder_reads_the_count_the_plc_writes_and_tells_a_silent_plc(cleanup: list[Any]) -> None:
    port = free_port()
    start_link(server_settings(port), cleanup)
    count = [4_000_000_000]
    robot = start_robot(port, cleanup, encoder=lambda: count[0])
    enc = ModbusEncoder(EncoderSettings(backend="modbus", modbus=ModbusEndpoint(port=port, timeout_s=0.3)))
    cleanup.append(enc)
    assert wait_until(lambda: _read_or_none(enc) == 4_000_000_000)
    count[0] = 2**32 + 17  # the counter wraps
    assert wait_until(lambda: _read_or_none(enc) == 17)
    robot.stop()  # the PLC stops writing: a dead link, not a belt standing still
    time.sleep(0.4)
    # Exception 4, server device failure, from the server it reads: here the appliance's own.
    with pytest.raises(EncoderError, match=rf"Modbus server 127.0.0.1:{port} refused the read of encoder_count.*=4"):
        enc.read()


def plc_server_encoder(link: ModbusPlcLink, cleanup: list[Any], **settings: Any) -> PlcServerEncoder:
    """The ``plc_server`` encoder taking the writes into ``link``'s server, as the service wires it."""
    enc = PlcServerEncoder(EncoderSettings(backend="plc_server", **settings))
    cleanup.append(enc)
    assert isinstance(link.transport, ModbusServerTransport)
    enc.listen_to(link.transport)
    return enc


def test_each_count_the_robot_writes_is_a_sample_stamped_at_its_arrival(cleanup: list[Any]) -> None:
    """A robot writing every 20 ms the count of its own clock on a 3 m/s belt (60 mm between writes): each write is a
    sample, stamped between the robot's reading of its counter and the answer to its write, so its count is the true
    count at its timestamp to within the belt travel of the latency bound whenever the robot keeps that bound."""
    port = free_port()
    link, _ = start_link(server_settings(port), cleanup)
    latency = 0.01
    enc = plc_server_encoder(link, cleanup, plc_write_latency_s=latency)
    speed = 20 * 3000.0  # counts/s: 20 counts/mm at 3 m/s
    t0 = time.monotonic()
    robot = start_robot(port, cleanup, encoder=lambda: int(1000 + speed * (time.monotonic() - t0)), poll_s=0.02)
    samples = [enc.read() for _ in range(30)]
    robot.stop()
    record = list(robot.encoder_writes)  # (read its counter, write answered, count)
    assert [s.count for s in samples] == [c for _, _, c in record[: len(samples)]]  # every write, in order, once
    read_at, counts = [r for r, _, _ in record], [c for _, _, c in record]
    assert [s.uncertainty_s for s in samples[:MIN_REFERENCES]] == [math.inf] * MIN_REFERENCES  # nothing to compare
    kept = 0
    for s, (read, answered, _) in zip(samples, record, strict=False):
        assert read <= s.host_time <= answered  # its arrival, not when anyone read the register
        assert s.uncertainty_s >= latency
        moved = float(np.interp(s.host_time, read_at, counts)) - s.count  # belt travel since the robot read it
        assert moved >= -1
        if answered - read <= latency:  # the robot's write arrived within the bound
            kept += 1
            assert moved <= speed * latency + 1, (s, read, answered)
    assert kept >= len(samples) // 2


def test_a_write_that_arrives_late_is_as_uncertain_as_it_is_late(cleanup: list[Any]) -> None:
    """A PLC writing every 10 ms on a 2 m/s belt holds one write back 15 ms after reading its counter: its sample is
    about that much more uncertain, and the tracker does not use it; the writes on time are, as a rule, late by no
    more than their own round trips (the PLC's record) say they can be."""
    port = free_port()
    link, _ = start_link(server_settings(port), cleanup)
    latency = 0.002
    enc = plc_server_encoder(link, cleanup, plc_write_latency_s=latency)
    reg, speed, held = RMAP.register("encoder_count"), 20 * 2000.0, 8
    client = ModbusTcpClient("127.0.0.1", port=port, timeout=1.0, retries=0)
    t0 = time.monotonic()
    round_trips = []  # the PLC's record: from reading its counter to the answer to its write
    try:
        assert wait_until(lambda: _connects(client, port))
        for k in range(14):
            read = time.monotonic()
            count = int(1000 + speed * (read - t0))  # the PLC reads its counter
            if k == held:
                time.sleep(0.015)
            assert not client.write_registers(reg.address, to_registers(count, "u32"), device_id=1).isError()
            round_trips.append(time.monotonic() - read)
            time.sleep(0.01)
    finally:
        client.close()
    samples = [enc.read() for _ in range(14)]
    late = [s.uncertainty_s - latency for s in samples]
    assert 0.012 <= late[held] <= round_trips[held] + 0.002, (late[held], round_trips[held])
    on_time = [late[k] - round_trips[k] for k in range(MIN_REFERENCES, len(samples)) if k != held]
    assert statistics.median(on_time) <= 0.002, (late, round_trips)  # a millisecond or two: the belt's speed
    track = EncoderTrack(max_uncertainty_s=EncoderSettings().max_sample_uncertainty_s)
    for s in samples:
        track.add(s)
    assert track.rejected >= MIN_REFERENCES + 1  # the first three and the late one
    at_arrival = track.count_between_samples(samples[held].host_time, 0.1)  # from the writes on time around it
    assert at_arrival is None or at_arrival > samples[held].count + speed * 0.01, at_arrival


@pytest.mark.parametrize("word_order", ["ABCD", "CDAB"])
def test_a_write_of_half_the_count_is_refused_and_gives_no_sample(
    cleanup: list[Any], caplog: pytest.LogCaptureFixture, word_order: WordOrder
) -> None:
    caplog.set_level(logging.WARNING, logger="drivers.plc.modbus_server")
    port = free_port()
    link, _ = start_link(server_settings(port, word_order=word_order, encoder_timeout_s=0.1), cleanup)
    enc = plc_server_encoder(link, cleanup)
    reg = RMAP.register("encoder_count")
    count = 3_000_000_017
    client = ModbusTcpClient("127.0.0.1", port=port, timeout=1.0, retries=0)
    try:
        assert wait_until(lambda: _connects(client, port))
        assert not client.write_registers(reg.address, to_registers(count, "u32", word_order), device_id=1).isError()
        first = enc.read()
        assert first.count == count  # decoded in plc.modbus.word_order
        enable = RMAP.register("plc_command").mask("enable")
        for address, values in ((reg.address, [1]), (reg.address + 1, [2]), (reg.address - 1, [enable, 3])):
            rr = client.write_registers(address, values, device_id=1)
            assert rr.isError() and rr.exception_code == 2, (address, rr)  # illegal data address
        with pytest.raises(EncoderStaleError, match=rf"no write of encoder_count by the PLC into the appliance's Modb"
                           rf"us server 127.0.0.1:{port} .* for 0.1 s"):  # fmt: skip
            enc.read()
        rr = client.read_holding_registers(reg.address - 1, count=1 + reg.width, device_id=1)
        assert from_registers(rr.registers[1:], "u32", word_order) == count  # the image holds the whole count
    finally:
        client.close()
    assert isinstance(link.transport, ModbusServerTransport) and link.transport.refused_writes == 3
    assert f"it writes part of encoder_count (registers {reg.address}-{reg.address + 1})" in caplog.text


def test_the_demo_in_server_role_grasps_from_the_stamped_writes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``gangue demo --plc-role server``: the robot client writes the count every 5 ms, the plc_server encoder stamps
    each write; every located target reaches the robot and is grasped within the 5 mm tolerance."""
    server = {"plc": {"modbus": {"role": "server"}}}
    assert demo_config(tmp_path, free_port(), "WARNING", settings=server).encoder.backend == "plc_server"
    rc = main(["demo", "--plc-role", "server", "--targets", "4", "--seed", "2", "--quiet"])
    out = capsys.readouterr().out
    summary = json.loads(out.strip().splitlines()[-1])
    assert rc == 0, out
    assert summary["lost"] == 0 and summary["duplicated"] == 0, summary
    assert summary["located"] >= 3 and summary["acked"] == summary["located"], summary
    assert summary["max_error_mm"] <= 5.0, summary


CONFIG_BASE = {"spool": {"directory": "/tmp/unused"}, "calibration": {"file": "/tmp/unused.yaml"}}


def _config(plc_modbus: dict[str, Any], encoder: dict[str, Any], plc_backend: str = "modbus") -> Any:
    data = {**CONFIG_BASE, "plc": {"backend": plc_backend, "modbus": plc_modbus}, "encoder": encoder}
    return config_from_dict(data, file="a.yaml")


@pytest.mark.parametrize(
    ("listen", "encoder_host"), [("127.0.0.1", "127.0.0.1"), ("0.0.0.0", "127.0.0.1"), ("10.0.0.5", "10.0.0.5")]
)
def test_a_modbus_encoder_at_the_appliances_own_server_is_the_plc_server_encoder(
    listen: str, encoder_host: str
) -> None:
    own = _config({"role": "server", "host": listen, "port": 1502}, {"modbus": {"host": encoder_host, "port": 1502}})
    assert own.encoder.backend == "plc_server"
    named = _config({"role": "server", "host": listen, "port": 1502}, {"backend": "plc_server"})
    assert named.encoder.backend == "plc_server"
    elsewhere = _config({"role": "server", "host": listen, "port": 1502}, {"modbus": {"host": "10.0.0.9", "port": 502}})
    assert elsewhere.encoder.backend == "modbus"  # another PLC's server: polled
    client = _config({"role": "client", "port": 1502}, {"modbus": {"host": encoder_host, "port": 1502}})
    assert client.encoder.backend == "modbus"


@pytest.mark.parametrize(
    ("plc_modbus", "encoder", "plc_backend", "keys"),
    [
        ({"role": "client"}, {"backend": "plc_server"}, "modbus", ["encoder.backend", "plc.modbus.role client"]),
        ({}, {"backend": "plc_server"}, "can", ["encoder.backend", "plc.backend can"]),
        ({"role": "server"}, {"backend": "plc_server", "own_process": True}, "modbus", ["encoder.own_process"]),
        ({"role": "server"}, {"own_process": True}, "modbus", ["encoder.own_process", "127.0.0.1:502"]),
        (
            {"role": "server"},
            {"backend": "plc_server", "plc_write_latency_s": 0.004},
            "modbus",
            ["encoder.plc_write_latency_s", "encoder.max_sample_uncertainty_s"],
        ),
        ({"role": "server"}, {"modbus": {"word_order": "CDAB"}}, "modbus", ["encoder.modbus.word_order", "plc.modbus"]),
    ],
)
def test_a_misconfigured_plc_server_encoder_names_the_keys(
    plc_modbus: dict[str, Any], encoder: dict[str, Any], plc_backend: str, keys: list[str]
) -> None:
    with pytest.raises(ConfigError) as info:
        _config(plc_modbus, encoder, plc_backend)
    assert len(info.value.errors) == 1 and all(k in str(info.value) for k in keys), str(info.value)


def test_role_server_needs_the_journal_and_a_known_role() -> None:
    base = {"spool": {"directory": "/tmp/unused"}, "calibration": {"file": "/tmp/unused.yaml"}}
    with pytest.raises(ConfigError) as info:
        config_from_dict({**base, "plc": {"journal": False, "modbus": {"role": "server"}}}, file="a.yaml")
    assert "plc.modbus.role" in str(info.value) and "plc.journal" in str(info.value)
    with pytest.raises(ConfigError, match=r"unknown Modbus role 'sever'.*did you mean 'server'"):
        config_from_dict({**base, "plc": {"modbus": {"role": "sever"}}}, file="a.yaml")


def test_a_busy_port_is_retried_with_backoff(cleanup: list[Any], caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger="drivers.plc.modbus")
    with socket.socket() as holder:  # another program holds the port
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        link, _ = start_link(server_settings(port), cleanup)
        link.submit(make_target(1))
        assert wait_until(lambda: "unreachable" in caplog.text)
    assert f"Modbus server 127.0.0.1:{port}" in caplog.text and "cannot listen" in caplog.text
    robot = start_robot(port, cleanup)
    assert link.wait_idle(10)
    assert len(robot.receipts) == 1


def _field(regs: dict[int, int], slot: int, name: str) -> int:
    box = RMAP.mailbox
    f, at = box.field(name), box.address(slot, name)
    return from_registers([regs[a] for a in range(at, at + f.width)], f.type, "ABCD")


def _listening(port: int) -> bool:
    client = ModbusTcpClient("127.0.0.1", port=port, timeout=0.2, retries=0)
    try:
        return bool(client.connect())
    finally:
        client.close()


def _connects(client: ModbusTcpClient, port: int) -> bool:
    try:
        connect_client(client, "127.0.0.1", port, 1.0)
    except OSError:
        return False
    return True


def _read_or_none(enc: ModbusEncoder) -> int | None:
    try:
        return enc.read().count
    except EncoderError:
        return None
