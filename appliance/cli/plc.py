"""``gangue plc probe --config FILE``: commissioning the PLC link, read-only.

Modbus TCP: connects to ``plc.modbus`` as the service would, then
- names the register map: its file and version. The version lives in the map's file only (the PLC holds
  no version register), so what identifies the map on the wire is that each of its named registers
  answers at its address: every one is read, one request each, and printed with its name and value,
  status and command words with their bits;
- reads ``plc_heartbeat`` (and ``appliance_heartbeat``) twice, ``--wait`` seconds apart, and says whether
  it moves: a PLC program that runs increments it about once a second; ``appliance_heartbeat`` moves while
  a gangue service is connected;
- prints every mailbox slot, field by field with the map's names and units.

With ``plc.modbus.role: server`` the registers live in the running service's own Modbus server: the probe
reads them there (``plc.modbus.host``, loopback for a wildcard address), so it shows what the PLC, as the
client, has written (its heartbeat, protocol version and acks) and what the service offers it.

It writes nothing. Exit 0: every read answered, the PLC holds the map's protocol version and its heartbeat
moves; 1: a read refused, another protocol version or a heartbeat that stands still; 69 (EX_UNAVAILABLE):
no PLC answers; 78: the configuration or register map is wrong. A CAN link is not probed yet (exit 2, said
in one line).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from appliance.base.errors import ConfigError, GangueError
from appliance.cli.args import positive_float
from appliance.cli.exits import EX_UNAVAILABLE, EXIT_ERROR, EXIT_FAILED, EXIT_OK
from appliance.cli.plc_pack import register_pack
from drivers.plc.register_map import (
    VERSION_REGISTER,
    Mailbox,
    RegisterDef,
    RegisterMap,
    from_registers,
    load_register_map,
)
from drivers.plc.settings import PlcSettings, WordOrder

# The map's PLC heartbeat comes about once a second; half again as long sees a live one move at least once.
DEFAULT_WAIT_S = 1.5


class PlcUnreachable(GangueError):
    """No PLC answers at the configured address (refused, timed out, or no Modbus answer)."""


def load_plc_settings(path: Path) -> PlcSettings:
    """The ``plc`` section of an appliance configuration (only that section: commissioning comes first)."""
    from appliance.base.settings import build
    from appliance.config import read_config_file

    data = read_config_file(path)
    if not isinstance(data, dict) or "plc" not in data:
        raise ConfigError(str(path), "plc", "no plc section (the PLC address to probe)")
    return build(PlcSettings, data["plc"], file=str(path), key="plc", base_dir=path.parent)


def _bits(value: int, register: RegisterDef) -> str:
    set_bits = [b.name for b in register.bits if value >> b.bit & 1]
    return f"0x{value:04x} ({', '.join(set_bits) if set_bits else 'no bit set'})"


class ModbusProbe:
    """Read-only requests to the PLC at ``settings.plc.modbus``; each read names what it read."""

    def __init__(self, settings: PlcSettings, timeout_s: float | None) -> None:
        from pymodbus.client import ModbusTcpClient

        self.mb = settings.modbus
        self.timeout_s = timeout_s or self.mb.timeout_s
        # Role server: the running service hosts the registers; a wildcard listening address is reached on loopback.
        server = self.mb.role == "server"
        self.host = "127.0.0.1" if server and self.mb.host in ("", "0.0.0.0", "::") else self.mb.host
        self.where = f"{self.host}:{self.mb.port}"
        self.client = ModbusTcpClient(self.host, port=self.mb.port, timeout=self.timeout_s, retries=self.mb.retries)

    def connect(self) -> None:
        from drivers.plc.modbus import connect_client

        try:
            connect_client(self.client, self.host, self.mb.port, self.timeout_s)
        except OSError as exc:
            raise PlcUnreachable(f"{self.where}: no answer: {exc.strerror or exc}") from None

    def read(self, address: int, count: int, what: str) -> list[int] | str:
        """The registers, or why the PLC refused them (an exception response); ``PlcUnreachable`` when it
        does not answer at all."""
        from pymodbus.exceptions import ModbusException

        try:
            rr = self.client.read_holding_registers(address, count=count, device_id=self.mb.device_id)
        except (ModbusException, OSError) as exc:
            raise PlcUnreachable(f"{self.where}: no Modbus answer reading {what}: {exc}") from None
        if rr.isError():
            return f"refused: {rr}"
        regs = list(rr.registers)
        if len(regs) < count:
            return f"short answer: {len(regs)} of {count} registers"
        return regs[:count]

    def close(self) -> None:
        self.client.close()


def _register_lines(
    probe: ModbusProbe, rmap: RegisterMap, word_order: WordOrder
) -> tuple[list[str], dict[str, int], bool]:
    """One line per named register; the values read; whether every read answered."""
    lines: list[str] = []
    values: dict[str, int] = {}
    ok = True
    for reg in sorted(rmap.registers, key=lambda r: r.address):
        at = f"{reg.address}" if reg.width == 1 else f"{reg.address}-{reg.address + reg.width - 1}"
        regs = probe.read(reg.address, reg.width, reg.name)
        if isinstance(regs, str):
            ok = False
            lines.append(f"register {reg.name} ({at}, {reg.type}, written by the {reg.writer}): {regs}")
            continue
        value = from_registers(regs, reg.type, word_order)
        values[reg.name] = value
        if reg.bits:
            shown = _bits(value, reg)
        elif reg.codes:
            shown = f"{value} ({reg.code_name(value) or 'not a code of the map'})"
        else:
            shown = f"{value}"
        lines.append(f"register {reg.name} ({at}, {reg.type}, written by the {reg.writer}): {shown}")
    return lines, values, ok


def _slot_lines(probe: ModbusProbe, box: Mailbox, word_order: WordOrder) -> tuple[list[str], bool]:
    lines: list[str] = []
    ok = True
    for slot in range(box.slots):
        first = box.slot_address(slot)
        regs = probe.read(first, box.stride, f"mailbox slot {slot}")
        where = f"mailbox slot {slot} ({first}-{first + box.stride - 1})"
        if isinstance(regs, str):
            ok = False
            lines.append(f"{where}: {regs}")
            continue
        fields = []
        for f in sorted(box.fields, key=lambda f: f.offset):
            raw = from_registers(regs[f.offset : f.offset + f.width], f.type, word_order)
            if f.scale == 1:
                fields.append(f"{f.name} {raw}{' ' + f.unit if f.unit else ''}")
            else:
                digits = max(0, -int(f"{f.scale:e}".split("e")[1]))
                fields.append(f"{f.name} {raw * f.scale:.{digits}f}{' ' + f.unit if f.unit else ''}")
        lines.append(f"{where}: {', '.join(fields)}")
    return lines, ok


def _heartbeat_line(name: str, first: int | None, second: int | None, wait_s: float) -> tuple[str, bool]:
    if first is None or second is None:
        return f"{name}: not read", False
    if first == second:
        return f"{name}: {first}, still {second} after {wait_s:g} s: does not move", False
    return f"{name}: {first}, then {second} after {wait_s:g} s: moves", True


def probe_modbus(probe: ModbusProbe, rmap: RegisterMap, wait_s: float) -> int:
    """Print what the PLC holds, a fact a line, as it is read; the exit status."""
    mb = probe.mb
    probe.connect()
    print(f"plc: modbus {probe.where} connected (device id {mb.device_id}, word order {mb.word_order})")
    if mb.role == "server":
        print("role server: these are the registers the running gangue service hosts; the PLC writes its own there")
    print(
        f"register map: {rmap.file}, version {rmap.version} (each of its {len(rmap.registers)} named registers is "
        "read at its address below)"
    )
    lines, first, regs_ok = _register_lines(probe, rmap, mb.word_order)
    for line in lines:
        print(line)
    held = first.get(VERSION_REGISTER)
    version_ok = held == rmap.version
    if held is None:
        print(f"protocol version: not read (the map's is {rmap.version})")
    elif version_ok:
        print(f"protocol version: the PLC holds {held}, as the register map")
    else:
        print(
            f"protocol version: the PLC holds {held}, the register map is version {rmap.version}: the service writes "
            "no target until they agree (is the PLC program generated from this map?)"
        )
    time.sleep(wait_s)
    again: dict[str, int] = {}
    for name in ("plc_heartbeat", "appliance_heartbeat"):
        reg = rmap.register(name)
        regs = probe.read(reg.address, reg.width, name)
        if not isinstance(regs, str):
            again[name] = from_registers(regs, reg.type, mb.word_order)
    line, plc_moves = _heartbeat_line("plc heartbeat", first.get("plc_heartbeat"), again.get("plc_heartbeat"), wait_s)
    print(line + ("" if plc_moves else " (is the PLC program running?)"))
    line, app_moves = _heartbeat_line(
        "appliance heartbeat", first.get("appliance_heartbeat"), again.get("appliance_heartbeat"), wait_s
    )
    print(line + (" (a gangue service is connected)" if app_moves else " (no gangue service is connected)"))
    slot_lines, slots_ok = _slot_lines(probe, rmap.mailbox, mb.word_order)
    for line in slot_lines:
        print(line)
    return EXIT_OK if regs_ok and slots_ok and plc_moves and version_ok else EXIT_FAILED


def cmd_plc_probe(args: argparse.Namespace) -> int:
    settings = load_plc_settings(args.config)
    if settings.backend != "modbus":
        print(f"plc probe: not supported for {settings.backend} yet ({args.config}: plc.backend: {settings.backend})")
        return EXIT_ERROR
    try:
        rmap = load_register_map(settings.modbus.register_map)
    except ConfigError as exc:
        raise ConfigError(str(args.config), "plc.modbus.register_map", str(exc)) from None
    probe = ModbusProbe(settings, args.timeout)
    try:
        return probe_modbus(probe, rmap, args.wait)
    except PlcUnreachable as exc:
        print(f"plc: modbus {exc}")
        return EX_UNAVAILABLE
    finally:
        probe.close()


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    plc = subparsers.add_parser(
        "plc", help="commission the PLC link: probe the configured PLC (read-only), write the PLC integrator pack"
    )
    sub = plc.add_subparsers(dest="plc_command", required=True)
    probe = sub.add_parser(
        "probe",
        help="connect to the configured PLC, read the register map's registers, its protocol version, its heartbeat "
        "twice and the mailbox (writes nothing); exit 0 ok, 1 a read refused, another protocol version or the "
        "heartbeat stands still, 69 no PLC answers",
    )
    probe.add_argument("--config", required=True, type=Path, help="appliance YAML (its plc section is used)")
    probe.add_argument(
        "--wait",
        type=positive_float,
        default=DEFAULT_WAIT_S,
        metavar="S",
        help=f"seconds between the two heartbeat reads (default {DEFAULT_WAIT_S:g})",
    )
    probe.add_argument(
        "--timeout", type=positive_float, default=None, metavar="S", help="per request (default plc.modbus.timeout_s)"
    )
    probe.set_defaults(func=cmd_plc_probe)
    register_pack(sub)
