"""``gangue plc probe`` against the project's simulated PLC (a real pymodbus server on 127.0.0.1), a PLC whose
heartbeat stands still, one programmed for another protocol version, one that does not serve a register of the
map, a refused port and a port that takes the connection but never answers Modbus."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import pytest
import yaml
from plc_support import free_port, modbus_settings, wait_until
from pymodbus.client import ModbusTcpClient

from appliance.cli import main
from appliance.cli.exits import EX_CONFIG, EX_UNAVAILABLE, EXIT_ERROR, EXIT_FAILED, EXIT_OK
from drivers.plc.modbus import ModbusPlcLink
from drivers.plc.register_map import load_register_map, to_registers
from drivers.plc.settings import BUILTIN_REGISTER_MAP
from simulator.plc import SimulatedPlc
from simulator.robot_client import SimulatedRobotClient

ENCODER = 4_000_000_123  # a 32-bit count with both words non-zero: the word order shows


def probe_config(tmp_path: Path, port: int, **modbus: object) -> Path:
    cfg = tmp_path / "appliance.yaml"
    cfg.write_text(yaml.safe_dump({"plc": {"modbus": {"host": "127.0.0.1", "port": port, **modbus}}}))
    return cfg


@pytest.fixture
def plc() -> Iterator[SimulatedPlc]:
    sim = SimulatedPlc(encoder=lambda: ENCODER, heartbeat_period_s=0.1)
    sim.start()
    yield sim
    sim.stop()


def probe(capsys: pytest.CaptureFixture[str], cfg: Path, *extra: str) -> tuple[int, list[str], str]:
    rc = main(["plc", "probe", "--config", str(cfg), "--wait", "0.5", *extra])
    out = capsys.readouterr()
    return rc, out.out.splitlines(), out.err


def test_probe_reads_the_map_the_heartbeats_and_the_mailbox(
    plc: SimulatedPlc, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    box = plc.map.mailbox
    seq, x = 7, to_registers(-1234, "i32", field="x")  # -123.4 mm at 0.1 mm
    writer = ModbusTcpClient("127.0.0.1", port=plc.port)  # slot 2 written as the appliance would
    assert writer.connect()
    assert not writer.write_registers(box.address(2, "seq"), [seq, *x], device_id=1).isError()
    writer.close()
    rc, lines, err = probe(capsys, probe_config(tmp_path, plc.port))
    assert rc == EXIT_OK, [*lines, err]
    assert lines[0] == f"plc: modbus 127.0.0.1:{plc.port} connected (device id 1, word order ABCD)"
    version = plc.map.version
    assert lines[1].startswith(f"register map: {BUILTIN_REGISTER_MAP}, version {version} (")
    assert f"protocol version: the PLC holds {version}, as the register map" in lines
    registers = {
        line.split()[1]: line for line in lines if line.startswith("register ") and not line.startswith("register map")
    }
    assert set(registers) == {r.name for r in load_register_map().registers}
    assert registers["encoder_count"].endswith(f"(6-7, u32, written by the plc): {ENCODER}")
    assert registers["plc_command"].endswith(": 0x0001 (enable)")
    assert registers["appliance_error"].endswith(": 0 (none)")
    heartbeat = next(line for line in lines if line.startswith("plc heartbeat: "))
    assert heartbeat.endswith(": moves"), heartbeat
    assert any(line.startswith("appliance heartbeat: 0, still 0 after 0.5 s: does not move") for line in lines)
    slots = [line for line in lines if line.startswith("mailbox slot ")]
    assert len(slots) == box.slots
    assert slots[2].startswith(f"mailbox slot 2 (132-147): seq {seq}, x -123.4 mm, y 0.0 mm, angle 0.00 deg")
    assert "valid 0, ack 0" in slots[2]
    assert err == ""


def test_a_heartbeat_that_stands_still_is_exit_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with SimulatedPlc(heartbeat_period_s=3600.0) as still:
        rc, lines, _ = probe(capsys, probe_config(tmp_path, still.port))
    assert rc == EXIT_FAILED
    line = next(line for line in lines if line.startswith("plc heartbeat: "))
    assert line == "plc heartbeat: 1, still 1 after 0.5 s: does not move (is the PLC program running?)"


def test_a_plc_of_another_protocol_version_is_exit_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with SimulatedPlc(heartbeat_period_s=0.1, protocol_version=1) as old:
        rc, lines, _ = probe(capsys, probe_config(tmp_path, old.port))
    assert rc == EXIT_FAILED
    version = old.map.version
    line = next(line for line in lines if line.startswith("protocol version: "))
    assert line.startswith(f"protocol version: the PLC holds 1, the register map is version {version}: "), line
    assert any(line.startswith("plc heartbeat: ") and line.endswith(": moves") for line in lines)


def test_role_server_reads_what_the_service_hosts(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    port = free_port()
    s = modbus_settings(port)
    link = ModbusPlcLink(replace(s, modbus=replace(s.modbus, role="server", host="0.0.0.0")))
    robot = SimulatedRobotClient(port=port, encoder=lambda: ENCODER, heartbeat_period_s=0.1)
    link.start()
    robot.start()
    try:
        assert wait_until(lambda: link.stats().connected)
        rc, lines, _ = probe(capsys, probe_config(tmp_path, port, role="server", host="0.0.0.0"))
    finally:
        robot.stop()
        link.shutdown()
    assert rc == EXIT_OK, lines
    assert lines[0].startswith(f"plc: modbus 127.0.0.1:{port} connected")
    assert lines[1].startswith("role server: these are the registers the running gangue service hosts")
    assert any(line.startswith("plc heartbeat: ") and line.endswith(": moves") for line in lines)
    assert any(line.startswith("appliance heartbeat: ") and "moves" in line for line in lines)
    assert f"protocol version: the PLC holds {robot.map.version}, as the register map" in lines


def test_a_register_the_plc_does_not_serve_is_shown_refused(
    plc: SimulatedPlc, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = yaml.safe_load(BUILTIN_REGISTER_MAP.read_text())
    data["mailbox"]["base_address"] = 400  # beyond the simulated PLC's data block (the built-in map's size)
    rmap = tmp_path / "map.yaml"
    rmap.write_text(yaml.safe_dump(data))
    rc, lines, _ = probe(capsys, probe_config(tmp_path, plc.port, register_map=str(rmap)))
    assert rc == EXIT_FAILED
    slots = [line for line in lines if line.startswith("mailbox slot ")]
    assert slots and all(": refused: " in line for line in slots), slots
    assert any(line.startswith("plc heartbeat: ") and line.endswith(": moves") for line in lines)


def test_a_refused_port_is_one_line_and_exit_69(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    port = free_port()
    rc, lines, err = probe(capsys, probe_config(tmp_path, port))
    assert rc == EX_UNAVAILABLE
    assert lines == [f"plc: modbus 127.0.0.1:{port}: no answer: Connection refused"]
    assert err == ""


def test_a_port_without_modbus_is_exit_69(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with socket.create_server(("127.0.0.1", 0)) as silent:  # the kernel takes the connection; nothing answers
        port = silent.getsockname()[1]
        rc, lines, _ = probe(capsys, probe_config(tmp_path, port, retries=0), "--timeout", "0.2")
    assert rc == EX_UNAVAILABLE
    assert lines[-1].startswith(f"plc: modbus 127.0.0.1:{port}: no Modbus answer reading appliance_heartbeat: ")


def test_configurations_it_cannot_probe(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    can = tmp_path / "can.yaml"
    can.write_text("plc: {backend: can}\n")
    assert main(["plc", "probe", "--config", str(can)]) == EXIT_ERROR
    assert capsys.readouterr().out == f"plc probe: not supported for can yet ({can}: plc.backend: can)\n"
    none = tmp_path / "none.yaml"
    none.write_text("spool: {directory: /var/lib/gangue/spool}\n")
    assert main(["plc", "probe", "--config", str(none)]) == EX_CONFIG
    assert (
        capsys.readouterr().err
        == f"gangue: configuration error: {none}: plc: no plc section (the PLC address to probe)\n"
    )
    missing_map = probe_config(tmp_path, 502, register_map=str(tmp_path / "nope.yaml"))
    assert main(["plc", "probe", "--config", str(missing_map)]) == EX_CONFIG
    err = capsys.readouterr().err
    assert err.startswith(
        f"gangue: configuration error: {missing_map}: plc.modbus.register_map: {tmp_path / 'nope.yaml'}"
    )
    assert len(err.splitlines()) == 1
