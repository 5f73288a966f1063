"""The PLC integrator pack (``gangue plc pack --out DIR``), generated from the register map and the DBC.

Nothing of the pack is kept by hand: every file comes from ``config/modbus_map.yaml`` and
``config/gangue.dbc`` (or the files given), so the pack and the appliance cannot disagree on an address,
a scale or a word order. Generating twice gives the same bytes (no dates, sorted output).

- ``gangue_mailbox.st``: IEC 61131-3 Structured Text. TYPE declarations (the grasp target, the decoded
  status and fault words), ``GangueWords32`` (two registers -> DWORD in the chosen word order) and
  ``FB_GangueMailbox``, the PLC side of the mailbox handshake as ``simulator/plc.py`` runs it: a slot
  with valid = 1 and seq != ack is latched and acknowledged (ack = seq) unless its seq is the slot's
  retained last seq, which is only acknowledged again. The FB works on the holding-register image (``Regs``,
  index = protocol address) that the PLC's Modbus server serves, or that its client copies from the
  appliance's server (``plc.modbus.role: server``) and names every register and slot
  field of the map as a constant with its address in a comment; it writes ``protocol_version`` from
  ``MAP_VERSION`` and names every code of ``appliance_error`` as an ``ERR_`` constant.
- ``gangue_mailbox.xml``: the same TYPEs and POUs as a PLCopen XML project (``drivers/plc/plcopen.py``).
- ``gangue_tags.csv``: every Modbus register, status/command bit, slot field (per slot) and CAN signal.
- ``README.md``: the integrator's note (files, the FB's interface, wiring to Siemens and Rockwell blocks).
"""

from __future__ import annotations

import csv
import hashlib
import io
from collections.abc import Iterable
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

from appliance.base.errors import ConfigError
from drivers.plc.dbc import GangueDbc, load_dbc
from drivers.plc.plcopen import plcopen_xml
from drivers.plc.register_map import (
    PAYLOAD_FIELDS,
    RegisterDef,
    RegisterMap,
    SlotField,
    load_register_map,
)
from drivers.plc.settings import BUILTIN_DBC, BUILTIN_REGISTER_MAP, WordOrder

ST_FILE = "gangue_mailbox.st"
TAGS_FILE = "gangue_tags.csv"
NOTE_FILE = "README.md"
PLCOPEN_FILE = "gangue_mailbox.xml"  # the same POUs as PLCopen XML (TC6 v2.01), for tools that import that
FB_NAME = "FB_GangueMailbox"
TARGET_TYPE = "GangueGraspTarget"
WORDS32_FUNCTION = "GangueWords32"
TAG_COLUMNS = ("interface", "name", "address", "type", "unit", "writer", "description")

# IEC 61131-3 elementary type of each register type (the raw, unscaled value).
ST_TYPES: dict[str, str] = {"u16": "UINT", "i16": "INT", "u32": "UDINT", "i32": "DINT"}
# The appliance heartbeat period is plc.modbus.heartbeat_period_s (0.5 s): four missed increments trip it.
HEARTBEAT_TIMEOUT = "T#2S"
# The map asks the PLC for a heartbeat increment about once a second.
PLC_HEARTBEAT_PERIOD = "T#1S"
# PLC-written registers the FB drives itself (from its own timer, its inputs and the map's version).
FB_DRIVEN = ("protocol_version", "plc_heartbeat", "plc_command", "encoder_count")
# Status words decoded into a STRUCT of BOOLs, and the name of that type.
BIT_TYPES: dict[str, str] = {"appliance_status": "GangueApplianceStatus", "appliance_faults": "GangueApplianceFaults"}


@dataclass(frozen=True)
class PackSources:
    """What the pack is generated from."""

    register_map: RegisterMap
    dbc: GangueDbc
    word_order: WordOrder
    map_sha256: str
    dbc_sha256: str


def load_sources(
    register_map: str | Path = BUILTIN_REGISTER_MAP, dbc: str | Path = BUILTIN_DBC, word_order: WordOrder = "ABCD"
) -> PackSources:
    """Load and check both contract files (``ConfigError`` naming the file and key at fault)."""
    if word_order not in ("ABCD", "CDAB"):
        raise ConfigError("word order", "", f"must be ABCD or CDAB, got {word_order!r}")
    rmap = load_register_map(register_map)
    db = load_dbc(dbc, rmap)
    _check_map(rmap)
    return PackSources(
        register_map=rmap,
        dbc=db,
        word_order=word_order,
        map_sha256=hashlib.sha256(Path(register_map).read_bytes()).hexdigest(),
        dbc_sha256=hashlib.sha256(Path(dbc).read_bytes()).hexdigest(),
    )


def _check_map(rmap: RegisterMap) -> None:
    cmd = rmap.register("plc_command")
    if "reset_faults" not in {b.name for b in cmd.bits}:
        raise ConfigError(rmap.file, "registers.plc_command.bits", "the pack needs a reset_faults bit")
    for name in BIT_TYPES:
        if not rmap.register(name).bits:
            raise ConfigError(rmap.file, f"registers.{name}.bits", "the pack decodes this word: it needs bits")


def build_pack(sources: PackSources) -> dict[str, str]:
    """File name -> text of every file of the pack."""
    st = structured_text(sources)
    project = Path(ST_FILE).stem
    version = f"map {sources.register_map.version}, sha256 {sources.map_sha256[:16]}"
    return {
        ST_FILE: st,
        PLCOPEN_FILE: plcopen_xml(st, project, version, _product_version()),
        TAGS_FILE: tag_list(sources),
        NOTE_FILE: integrator_note(sources),
    }


def _product_version() -> str:
    try:
        return metadata.version("gangue-appliance")
    except metadata.PackageNotFoundError:  # run from a source tree that is not installed
        return "source"


def write_pack(sources: PackSources, out: str | Path) -> list[Path]:
    """Write the pack into ``out`` (created if needed); returns the files written."""
    directory = Path(out)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(str(directory), "", f"cannot create the pack directory: {exc.strerror or exc}") from exc
    written = []
    for name, text in build_pack(sources).items():
        path = directory / name
        try:
            path.write_text(text, encoding="utf-8", newline="\n")
        except OSError as exc:
            raise ConfigError(str(path), "", f"cannot write: {exc.strerror or exc}") from exc
        written.append(path)
    return written


# --------------------------------------------------------------------------------------------------
# Helpers


def _one_line(text: str) -> str:
    """A description on one line, safe inside an ST comment."""
    return " ".join(text.split()).replace("(*", "( *").replace("*)", "* )")


def _unit(scale: float, unit: str) -> str:
    return f"{scale:g} {unit}".strip() if (unit or scale != 1.0) else ""


def _span(first: int, width: int) -> str:
    return f"{first}" if width == 1 else f"{first}-{first + width - 1}"


def _holding(address: int, width: int) -> str:
    """The 4x notation of PLCs that number holding registers from 40001."""
    return _span(address + 40001, width)


def _who(writer: str) -> str:
    return "PLC" if writer == "plc" else writer


def _scaled(item: RegisterDef | SlotField) -> bool:
    return item.scale != 1.0


def _value_type(item: RegisterDef | SlotField) -> str:
    """ST type of the physical value: REAL where the map scales, else the raw integer type."""
    return "REAL" if _scaled(item) else ST_TYPES[item.type]


def _comment(text: str) -> str:
    return f"(* {_one_line(text)} *)"


def _decl(name: str, st_type: str, comment: str, init: str = "", width: int = 36) -> str:
    head = f"{name} : {st_type}" + (f" := {init}" if init else "") + ";"
    return f"        {head.ljust(width)} {_comment(comment)}"


def _read_expr(reg_type: str, first: str, second: str) -> str:
    """ST expression of the raw integer value in the register(s) at ``first`` (and ``second``)."""
    if reg_type == "u16":
        return f"WORD_TO_UINT({first})"
    if reg_type == "i16":
        return f"WORD_TO_INT({first})"
    conv = "DWORD_TO_UDINT" if reg_type == "u32" else "DWORD_TO_DINT"
    return f"{conv}({WORDS32_FUNCTION}({first}, {second}))"


def _to_value(item: RegisterDef | SlotField, raw: str) -> str:
    if not _scaled(item):
        return raw
    return f"{ST_TYPES[item.type]}_TO_REAL({raw}) * SCALE_{item.name}"


# --------------------------------------------------------------------------------------------------
# Structured Text


def structured_text(src: PackSources) -> str:
    rmap, order = src.register_map, src.word_order
    mb = rmap.mailbox
    regs = sorted(rmap.registers, key=lambda r: r.address)
    fields = sorted(mb.fields, key=lambda f: f.offset)
    payload = [f for f in fields if f.name in ("seq", *PAYLOAD_FIELDS)]
    cmd = rmap.register("plc_command")
    inputs = [r for r in regs if r.writer == "plc" and r.name not in FB_DRIVEN]
    outputs = [r for r in regs if r.writer == "appliance"]
    high_first = order == "ABCD"
    out: list[str] = []
    w = out.append

    w("(* Gangue vision appliance <-> robot PLC: the Modbus TCP grasp mailbox, PLC side (IEC 61131-3 ST).")
    w(f"   Generated by `gangue plc pack` from {Path(rmap.file).name} (map version {rmap.version},")
    w(f"   sha256 {src.map_sha256[:16]}) and {Path(src.dbc.file).name} (sha256 {src.dbc_sha256[:16]}).")
    w("   Regenerate it from those files; do not edit it by hand.")
    w("   Addresses are 0-based Modbus protocol addresses (4x numbering: address + 40001).")
    w(f"   32-bit values: word order {order} ({'high' if high_first else 'low'} word at the lower address);")
    w("   it must match plc.modbus.word_order of the appliance. *)")
    w("")

    # ---- TYPE declarations
    w("TYPE")
    w(f"    {TARGET_TYPE} :")
    w("    STRUCT")
    for f in payload:
        unit = _unit(f.scale, f.unit)
        note = f"slot offset {_span(f.offset, f.width)}, {f.type}" + (f" x {unit}" if unit else "")
        w(_decl(f.name, _value_type(f), f"{note}: {f.description}"))
    w(_decl("slot", "UINT", f"the mailbox slot it came from, 0..{mb.slots - 1}"))
    w("    END_STRUCT;")
    for word, type_name in BIT_TYPES.items():
        reg = rmap.register(word)
        w(f"    {type_name} :")
        w("    STRUCT")
        for b in reg.bits:
            w(_decl(b.name, "BOOL", f"{word} bit {b.bit}: {b.description}"))
        w("    END_STRUCT;")
    w("END_TYPE")
    w("")

    # ---- the 32-bit helper
    w(f"FUNCTION {WORDS32_FUNCTION} : DWORD")
    w(f"(* The two registers of a 32-bit value as one DWORD, word order {order}. *)")
    w("    VAR_INPUT")
    w(_decl("first", "WORD", "the register at the lower address"))
    w(_decl("second", "WORD", "the register at the lower address + 1"))
    w("    END_VAR")
    hi, lo = ("first", "second") if high_first else ("second", "first")
    w(f"    {WORDS32_FUNCTION} := SHL(WORD_TO_DWORD({hi}), 16) OR WORD_TO_DWORD({lo});")
    w("END_FUNCTION")
    w("")

    # ---- the function block
    w(f"FUNCTION_BLOCK {FB_NAME}")
    w("(* Call once per scan. A slot with valid <> 0, seq <> 0 and seq <> ack offers a target: a seq that is not")
    w("   the slot's retained LastSeq is latched into Target (NewTarget TRUE for that scan, one target per scan,")
    w("   the next seq first) and acknowledged (ack := seq); a seq equal to LastSeq was consumed before (the")
    w("   appliance rewrites an unacknowledged slot with the same seq after a reconnect or a restart) and is")
    w("   only acknowledged again (Redelivered counts those). Accept = FALSE takes and acknowledges nothing.")
    w("   The appliance heartbeat unchanged for HeartbeatTimeout latches WatchdogFault; a rising edge of")
    w("   reset_faults clears it once the heartbeat runs again, and the appliance sees the same edge. *)")
    w("    VAR_IN_OUT")
    w(
        _decl(
            "Regs",
            f"ARRAY[0..{rmap.size - 1}] OF WORD",
            "the holding registers (the PLC's server's, or its copy of the appliance's); index = protocol address",
        )
    )
    w("    END_VAR")
    w("    VAR_INPUT")
    for b in cmd.bits:
        w(_decl(b.name, "BOOL", f"-> plc_command bit {b.bit}: {b.description}"))
    enc = rmap.register("encoder_count")
    w(_decl(enc.name, ST_TYPES[enc.type], f"-> register {_span(enc.address, enc.width)}: {enc.description}"))
    for r in inputs:
        w(_decl(r.name, _value_type(r), f"-> register {_span(r.address, r.width)}: {r.description}"))
    w(_decl("Accept", "BOOL", "the robot program can take a target this scan", "TRUE"))
    w(_decl("HeartbeatTimeout", "TIME", "appliance_heartbeat unchanged this long: WatchdogFault", HEARTBEAT_TIMEOUT))
    w(_decl("PlcHeartbeatPeriod", "TIME", "plc_heartbeat is incremented once per period", PLC_HEARTBEAT_PERIOD))
    w("    END_VAR")
    w("    VAR_OUTPUT")
    w(_decl("NewTarget", "BOOL", "TRUE for the one scan in which Target holds a newly latched target"))
    w(_decl("Target", TARGET_TYPE, "the last target latched (physical units)"))
    for r in outputs:
        st_type = "WORD" if r.bits else _value_type(r)
        w(_decl(r.name, st_type, f"<- register {_span(r.address, r.width)}: {r.description}"))
    for word, type_name in BIT_TYPES.items():
        w(_decl(f"{word}_bits", type_name, f"{word}, bit by bit"))
    w(_decl("ApplianceAlive", "BOOL", "appliance_heartbeat changed within HeartbeatTimeout"))
    w(_decl("WatchdogFault", "BOOL", "latched: appliance_heartbeat stood still for HeartbeatTimeout"))
    w(_decl("Taken", "UDINT", "targets latched"))
    w(_decl("Redelivered", "UDINT", "targets offered again with a consumed seq: acknowledged, not taken"))
    w("    END_VAR")
    w("    VAR RETAIN")
    w(
        _decl(
            "LastSeq",
            f"ARRAY[0..{mb.slots - 1}] OF UINT",
            "per slot, the last seq consumed: keeps a target from being taken twice across a PLC restart",
        )
    )
    w(_decl("LastTaken", "UINT", "the seq of the last target taken, on any slot (orders the slots)"))
    w("    END_VAR")
    w("    VAR")
    w(_decl("plc_heartbeat", "UINT", "the value written to plc_heartbeat"))
    w(_decl("HeartbeatWatch", "TON", "runs while appliance_heartbeat stands still"))
    w(_decl("BeatTimer", "TON", "paces plc_heartbeat"))
    w(_decl("ResetEdge", "R_TRIG", "rising edge of reset_faults"))
    w(_decl("LastApplianceHeartbeat", "UINT", "appliance_heartbeat at its last change"))
    w(_decl("HeartbeatSeen", "BOOL", "appliance_heartbeat has changed at least once"))
    w(_decl("i", "INT", "slot index"))
    w(_decl("best", "INT", "the slot to latch this scan, -1 none"))
    w(_decl("base", "UINT", "first register of slot i"))
    w(_decl("seq", "UINT", "seq of slot i"))
    w(_decl("dist", "DINT", "how far seq lies after LastTaken (1..65536)"))
    w(_decl("bestDist", "DINT", "dist of the slot best"))
    w(_decl("command", "WORD", "the value written to plc_command"))
    w(_decl("dw", "DWORD", "a 32-bit value being split into two registers"))
    w("    END_VAR")
    w("    VAR CONSTANT")
    for r in regs:
        unit = _unit(r.scale, r.unit)
        kind = f"{r.type}" + (f" x {unit}" if unit else "")
        w(
            _decl(
                f"ADDR_{r.name}",
                "UINT",
                f"{r.name}: register {_span(r.address, r.width)} (4x {_holding(r.address, r.width)}), {kind}, "
                f"written by the {_who(r.writer)}",
                str(r.address),
            )
        )
    w(_decl("MAP_VERSION", "UINT", "the register map version this program speaks: written to protocol_version",
            str(rmap.version)))  # fmt: skip
    err = rmap.error_register
    for c in err.codes if err is not None else ():
        w(_decl(f"ERR_{c.name}", "UINT", f"{err.name if err else ''} = {c.code}: {c.description}", str(c.code)))
    w(_decl("MAILBOX_SLOTS", "INT", "slots in the mailbox", str(mb.slots)))
    w(_decl("MAILBOX_BASE", "UINT", "slot k starts at MAILBOX_BASE + k * MAILBOX_STRIDE", str(mb.base_address)))
    w(_decl("MAILBOX_STRIDE", "UINT", "registers per slot", str(mb.stride)))
    for f in fields:
        unit = _unit(f.scale, f.unit)
        kind = f"{f.type}" + (f" x {unit}" if unit else "")
        slot0 = mb.base_address + f.offset
        w(
            _decl(
                f"SLOT_{f.name}",
                "UINT",
                f"{f.name}: slot offset {_span(f.offset, f.width)} (slot 0: register {_span(slot0, f.width)}), "
                f"{kind}, written by the {_who(f.writer)}",
                str(f.offset),
            )
        )
    named: list[RegisterDef | SlotField] = [*regs, *fields]
    for item in named:
        if _scaled(item):
            w(_decl(f"SCALE_{item.name}", "REAL", f"{item.unit or 'unit'} per register step", f"{item.scale:g}"))
    w("    END_VAR")
    w("")

    # ---- body: appliance -> PLC registers
    w("    (* Registers written by the appliance *)")
    for r in outputs:
        first = f"Regs[ADDR_{r.name}]"
        second = f"Regs[ADDR_{r.name} + 1]"
        if r.bits:
            w(f"    {r.name} := {first};")
        else:
            w(f"    {r.name} := {_to_value(r, _read_expr(r.type, first, second))};")
    for word in BIT_TYPES:
        for b in rmap.register(word).bits:
            w(f"    {word}_bits.{b.name} := ({word} AND 16#{1 << b.bit:04X}) <> 0;")
    w("")
    w("    (* Heartbeat watchdog *)")
    w("    IF appliance_heartbeat <> LastApplianceHeartbeat THEN")
    w("        LastApplianceHeartbeat := appliance_heartbeat;")
    w("        HeartbeatSeen := TRUE;")
    w("        HeartbeatWatch(IN := FALSE, PT := HeartbeatTimeout);")
    w("    END_IF;")
    w("    HeartbeatWatch(IN := TRUE, PT := HeartbeatTimeout);")
    w("    ApplianceAlive := HeartbeatSeen AND NOT HeartbeatWatch.Q;")
    w("    IF HeartbeatWatch.Q THEN")
    w("        WatchdogFault := TRUE;")
    w("    END_IF;")
    w("    ResetEdge(CLK := reset_faults);")
    w("    IF ResetEdge.Q AND ApplianceAlive THEN")
    w("        WatchdogFault := FALSE;")
    w("    END_IF;")
    w("")
    w("    (* Registers written by the PLC *)")
    w("    Regs[ADDR_protocol_version] := UINT_TO_WORD(MAP_VERSION);")
    w("    BeatTimer(IN := NOT BeatTimer.Q, PT := PlcHeartbeatPeriod);")
    w("    IF BeatTimer.Q THEN")
    w("        IF plc_heartbeat = 65535 THEN")
    w("            plc_heartbeat := 0;")
    w("        ELSE")
    w("            plc_heartbeat := plc_heartbeat + 1;")
    w("        END_IF;")
    w("    END_IF;")
    out.extend(_write_register(rmap.register("plc_heartbeat"), "plc_heartbeat", high_first))
    w("    command := 0;")
    for b in cmd.bits:
        w(f"    IF {b.name} THEN")
        w(f"        command := command OR 16#{1 << b.bit:04X};")
        w("    END_IF;")
    w("    Regs[ADDR_plc_command] := command;")
    out.extend(_write_register(enc, enc.name, high_first))
    for r in inputs:
        raw = f"{_value_type(r)}_TO_{ST_TYPES[r.type]}({r.name} / SCALE_{r.name})" if _scaled(r) else r.name
        out.extend(_write_register(r, raw, high_first))
    w("")

    # ---- body: the mailbox
    w("    (* Mailbox: re-acknowledge consumed seqs, choose the next new one *)")
    w("    NewTarget := FALSE;")
    w("    best := -1;")
    w("    bestDist := 0;")
    w("    IF Accept THEN")
    w("        FOR i := 0 TO MAILBOX_SLOTS - 1 DO")
    w("            base := MAILBOX_BASE + INT_TO_UINT(i) * MAILBOX_STRIDE;")
    w("            seq := WORD_TO_UINT(Regs[base + SLOT_seq]);")
    w("            IF (Regs[base + SLOT_valid] <> 0) AND (seq <> 0)")
    w("                    AND (seq <> WORD_TO_UINT(Regs[base + SLOT_ack])) THEN")
    w("                IF seq = LastSeq[i] THEN")
    w("                    Regs[base + SLOT_ack] := UINT_TO_WORD(seq);")
    w("                    Redelivered := Redelivered + 1;")
    w("                ELSE")
    w("                    dist := UINT_TO_DINT(seq) - UINT_TO_DINT(LastTaken);")
    w("                    IF dist <= 0 THEN")
    w("                        dist := dist + 65536;")
    w("                    END_IF;")
    w("                    IF best < 0 OR dist < bestDist THEN")
    w("                        best := i;")
    w("                        bestDist := dist;")
    w("                    END_IF;")
    w("                END_IF;")
    w("            END_IF;")
    w("        END_FOR;")
    w("    END_IF;")
    w("    IF best >= 0 THEN")
    w("        base := MAILBOX_BASE + INT_TO_UINT(best) * MAILBOX_STRIDE;")
    for f in payload:
        first = f"Regs[base + SLOT_{f.name}]"
        second = f"Regs[base + SLOT_{f.name} + 1]"
        w(f"        Target.{f.name} := {_to_value(f, _read_expr(f.type, first, second))};")
    w("        Target.slot := INT_TO_UINT(best);")
    w("        LastSeq[best] := Target.seq;")
    w("        LastTaken := Target.seq;")
    w("        Regs[base + SLOT_ack] := UINT_TO_WORD(Target.seq);")
    w("        Taken := Taken + 1;")
    w("        NewTarget := TRUE;")
    w("    END_IF;")
    w("END_FUNCTION_BLOCK")
    return "\n".join(out) + "\n"


def _write_register(r: RegisterDef, raw: str, high_first: bool) -> list[str]:
    """Statements that store the raw integer expression ``raw`` into register ``r``."""
    at = f"Regs[ADDR_{r.name}]"
    if r.width == 1:
        conv = "UINT_TO_WORD" if r.type == "u16" else "INT_TO_WORD"
        return [f"    {at} := {conv}({raw});"]
    conv = "UDINT_TO_DWORD" if r.type == "u32" else "DINT_TO_DWORD"
    high, low = "DWORD_TO_WORD(SHR(dw, 16))", "DWORD_TO_WORD(dw)"
    first, second = (high, low) if high_first else (low, high)
    return [f"    dw := {conv}({raw});", f"    {at} := {first};", f"    Regs[ADDR_{r.name} + 1] := {second};"]


# --------------------------------------------------------------------------------------------------
# Tag list


def tag_rows(src: PackSources) -> list[dict[str, str]]:
    """One row per Modbus register, bit and slot field (per slot), then one per CAN signal."""
    rmap = src.register_map
    rows: list[dict[str, str]] = []

    def add(interface: str, name: str, address: str, kind: str, unit: str, writer: str, desc: str) -> None:
        values = (interface, name, address, kind, unit, writer, " ".join(desc.split()))
        rows.append(dict(zip(TAG_COLUMNS, values, strict=True)))

    for r in sorted(rmap.registers, key=lambda r: r.address):
        add("modbus", r.name, _span(r.address, r.width), r.type, _unit(r.scale, r.unit), r.writer, r.description)
        for b in r.bits:
            add("modbus", f"{r.name}.{b.name}", f"{r.address}.{b.bit}", "bool", "", r.writer, b.description)
        for c in r.codes:
            add("modbus", f"{r.name}.{c.name}", f"{r.address}", f"code {c.code}", "", r.writer, c.description)
    mb = rmap.mailbox
    for slot in range(mb.slots):
        for f in sorted(mb.fields, key=lambda f: f.offset):
            address = mb.address(slot, f.name)
            unit = _unit(f.scale, f.unit)
            add("modbus", f"slot{slot}.{f.name}", _span(address, f.width), f.type, unit, f.writer, f.description)
    bit_doc = _can_bit_docs(rmap)
    for m in sorted(src.dbc.db.messages, key=lambda m: m.frame_id):
        writer = ", ".join(s.lower() for s in m.senders)
        for s in sorted(m.signals, key=lambda s: s.start):
            bits = f"{s.start}" if s.length == 1 else f"{s.start}-{s.start + s.length - 1}"
            kind = ("i" if s.is_signed else "u") + str(s.length)
            unit = s.unit or ""
            unit = f"{s.scale:g} {unit}".strip() if s.scale != 1 else unit
            desc = s.comment or bit_doc.get(s.name, "")
            if s.choices:
                desc += " Values: " + ", ".join(f"{k} {v}" for k, v in s.choices.items()) + "."
            add("can", f"{m.name}.{s.name}", f"0x{m.frame_id:03X} bits {bits}", kind, unit, writer, desc)
    return rows


def _can_bit_docs(rmap: RegisterMap) -> dict[str, str]:
    docs: dict[str, str] = {}
    for word, prefix in (("appliance_status", "status_"), ("appliance_faults", "fault_"), ("plc_command", "")):
        for b in rmap.register(word).bits:
            docs[f"{prefix}{b.name}"] = f"{word} bit {b.bit}: {b.description}"
    return docs


def tag_list(src: PackSources) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=TAG_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(tag_rows(src))
    return buf.getvalue()


# --------------------------------------------------------------------------------------------------
# Integrator's note


def _lines(*parts: str | Iterable[str]) -> str:
    out: list[str] = []
    for p in parts:
        out.extend([p] if isinstance(p, str) else p)
    return "\n".join(out) + "\n"


def _address_runs(rmap: RegisterMap, writer: str) -> str:
    """The registers (outside the mailbox) that ``writer`` writes, as runs: ``0..2, 8, 10..31``."""
    addresses = sorted(a for r in rmap.registers if r.writer == writer for a in range(r.address, r.address + r.width))
    runs: list[list[int]] = []
    for a in addresses:
        if runs and runs[-1][1] == a - 1:
            runs[-1][1] = a
        else:
            runs.append([a, a])
    return ", ".join(f"{lo}" if lo == hi else f"{lo}..{hi}" for lo, hi in runs)


def integrator_note(src: PackSources) -> str:
    rmap = src.register_map
    mb = rmap.mailbox
    cmd = rmap.register("plc_command")
    size = rmap.size
    span_a, span_p = _address_runs(rmap, "appliance"), _address_runs(rmap, "plc")
    return _lines(
        "# PLC integrator pack: gangue vision appliance",
        "",
        f"Generated by `gangue plc pack` from `{Path(rmap.file).name}` (map version {rmap.version}) and "
        f"`{Path(src.dbc.file).name}`, word order {src.word_order}. Regenerate it after any change of those files;",
        "do not edit it.",
        "",
        "| file | what |",
        "|---|---|",
        f"| `{ST_FILE}` | IEC 61131-3 Structured Text: `{TARGET_TYPE}` and the status/fault STRUCTs, "
        f"`{WORDS32_FUNCTION}`, `{FB_NAME}` (the PLC side of the mailbox handshake) |",
        f"| `{PLCOPEN_FILE}` | the same types and POUs as PLCopen XML (TC6 v2.01), for an engineering tool that "
        "imports PLCopen XML (CODESYS, TwinCAT, Beremiz) instead of .st files |",
        f"| `{TAGS_FILE}` | every Modbus register, bit and slot field, and every CAN signal: "
        f"{', '.join(TAG_COLUMNS)} |",
        f"| `{NOTE_FILE}` | this note |",
        "",
        f"## {FB_NAME}",
        "",
        f"Call it once per scan. It works on `Regs`, an `ARRAY[0..{size - 1}] OF WORD` holding the Modbus holding",
        "registers, index = 0-based protocol address (`40001 + index` in 4x numbering).",
        "",
        "- Inputs: " + ", ".join(f"`{b.name}`" for b in cmd.bits) + " (the bits of `plc_command`), "
        "`encoder_count` (the raw belt counter, written every scan), `Accept` (FALSE: take and acknowledge "
        "nothing), `HeartbeatTimeout`, `PlcHeartbeatPeriod`.",
        "- Outputs: `NewTarget` (TRUE for one scan) with `Target` (physical units: mm, deg), the appliance's "
        "registers by name, `appliance_status_bits` and `appliance_faults_bits` decoded, `ApplianceAlive`, "
        "`WatchdogFault`, the counters `Taken` and `Redelivered`.",
        "- Retentive: `LastSeq` (per slot) and `LastTaken`. Keep them across a power cycle: after a restart the "
        "appliance rewrites an unacknowledged slot with the same seq, and the FB only acknowledges it again.",
        "- One target is latched per scan, the next seq first; copy `Target` into the robot's queue in the scan "
        "where `NewTarget` is TRUE. The FB writes `ack` itself.",
        "- `WatchdogFault` latches when `appliance_heartbeat` stands still for `HeartbeatTimeout`; a rising "
        "edge of `reset_faults` clears it once the heartbeat runs again (the same edge asks the appliance to "
        "clear its latched faults).",
        f"- The FB writes `protocol_version` = `MAP_VERSION` ({rmap.version}) every scan. The appliance reads it "
        "at every connect and writes no target while it differs from its own map's version (fault bit "
        "`protocol`). Regenerate the pack when the map's version changes.",
        "- `appliance_error` is an output with its codes as `ERR_*` constants (why the appliance last refused, "
        "missed or dropped a target, or which fault it raised last); the `count_*` outputs are the appliance's "
        "target counters (32-bit, wrapping).",
        "",
        "The file is plain IEC 61131-3 (TYPE, FUNCTION, FUNCTION_BLOCK, VAR RETAIN, VAR CONSTANT, TON, R_TRIG, "
        "the standard `*_TO_*` conversions). Import it as an ST source (CODESYS, TwinCAT, Beremiz/OpenPLC) or "
        "paste the parts into the vendor's editor.",
        "",
        "## Wiring to the vendor's Modbus blocks",
        "",
        f"The appliance writes registers {span_a} and the mailbox slots ({mb.slots} x {mb.stride} from "
        f"{mb.base_address}); the PLC writes {span_p} and each slot's `ack`, whichever side hosts them "
        "(`plc.modbus.role` of the appliance):",
        "",
        f"- `client` (the default): the PLC is the Modbus TCP server of the {size} holding registers and the "
        "appliance its client.",
        f"- `server`: the appliance is the server (`plc.modbus.host`, `plc.modbus.port`) and the PLC its client. "
        f"Every scan, or at a short RPI: read registers 0..{size - 1} into `Regs` (function 3, at most 125 registers "
        f"a request), call the FB, then write {span_p} (function 16, one request per run) and each slot's `ack` "
        "(one register a request). The appliance refuses a write to any other register (exception 2). A PLC that "
        "writes nothing for `plc.modbus.plc_timeout_s` (1 s) counts as away: no target is offered meanwhile. "
        "`encoder_count` unwritten for `plc.modbus.encoder_timeout_s`, read alone (as the appliance's Modbus "
        "encoder does), answers exception 4: a dead link, not a stopped belt. The count is as old as the PLC's last "
        "write: write it every scan.",
        "",
        "**Siemens S7-1200 / S7-1500 (TIA Portal).**",
        "- `MB_SERVER`: point `MB_HOLD_REG` at the array that is `Regs` (a global DB holding "
        f"`ARRAY[0..{size - 1}] OF WORD`; older S7-1200 firmware wants optimised block access off for it); "
        "register 0 is 40001. "
        "Pass the same array to the FB's `Regs` (SCL passes it as InOut). Call `MB_SERVER` every scan, with "
        "`DISCONNECT` FALSE and the connection on port 502 (or the port of `plc.modbus.port`).",
        "- Port the file to SCL: `FUNCTION_BLOCK` and `TYPE` become an SCL FB and PLC data types (UDTs); "
        "`VAR RETAIN` becomes a retentive section of the instance DB (set Retain on `LastSeq` and `LastTaken`); "
        "TON and R_TRIG are IEC timers / edge instances as multi-instances.",
        "- `MB_CLIENT` serves where the registers live in another Modbus server (the appliance as `server`, or a "
        "gateway): read the appliance's registers and the slots with `MB_MODE` 0 (function 3) into `Regs`, write "
        "the PLC's registers and each `ack` with `MB_MODE` 1 (function 16), `MB_DATA_ADDR` = 40001 + address, "
        "`MB_DATA_LEN` = the count. Write an `ack` only after the read of that slot that showed the seq.",
        "",
        "**Rockwell ControlLogix / CompactLogix (Studio 5000).**",
        "- Logix has no built-in Modbus TCP server: run the appliance as the server (`plc.modbus.role: server`) "
        "and poll it with a Modbus TCP client (a MSG-based client Add-On Instruction on the controller's socket "
        f"objects) into an `INT[{size}]` tag (register 0 = 40001), written back as above; pass that tag as `Regs`. "
        "A Modbus TCP server AOI or a gateway module works with the appliance as client.",
        "- Port the FB to an Add-On Instruction: `Regs` as an InOut parameter (INT array, the values are the "
        "16-bit registers), the TYPEs as user-defined types, `LastSeq` and `LastTaken` as local tags "
        "(Logix tags keep their values across a power cycle), TON as a Logix timer (TONR in ST, preset in ms), "
        "R_TRIG as a rising one-shot (OSRI in ST).",
        "",
        "## Handshake in short",
        "",
        "1. The appliance writes seq and payload of a free slot in one request, then `valid = 1`.",
        "2. The PLC sees `valid = 1` and `seq <> ack`: it latches the payload and writes `ack = seq`; a seq equal "
        "to the slot's retained last seq is only acknowledged again.",
        "3. The appliance sees `ack = seq`, writes `valid = 0`; the slot is free again.",
        "",
        "On CAN (`plc.backend: can`) the same target travels as GRASP_POSITION, GRASP_SHAPE, GRASP_COMMIT and is "
        f"answered with GRASP_ACK; every signal is in `{TAGS_FILE}` (interface `can`).",
    )
