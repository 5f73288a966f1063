"""``plc.modbus.role: server``: the appliance hosts the mailbox in a real pymodbus TCP server on 127.0.0.1 and the
robot PLC is its client: the simulated robot client (simulator/robot_client.py) and Debian's ``mbpoll``.

The link is ModbusPlcLink with its outbox, journal and handshake unchanged; only the transport differs.
"""

from __future__ import annotations

import logging
import socket
import subprocess
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from plc_support import assert_delivered_once, free_port, make_target, modbus_settings, start_link, wait_until
from pymodbus.client import ModbusTcpClient
from st_subset import load
from test_mbpoll import poll, require_mbpoll

from appliance.base.errors import ConfigError, EncoderError
from appliance.config import config_from_dict
from drivers.encoder.modbus import ModbusEncoder
from drivers.encoder.settings import EncoderSettings
from drivers.plc.modbus_server import ModbusServerTransport, plc_addresses
from drivers.plc.modbus_transport import connect_client
from drivers.plc.pack import FB_NAME, load_sources, structured_text
from drivers.plc.register_map import from_registers, load_register_map
from drivers.plc.settings import ModbusEndpoint, PlcSettings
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
    with pytest.raises(EncoderError, match=r"refused the read of encoder_count.*exception_code=4"):
        enc.read()  # exception 4, server device failure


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
