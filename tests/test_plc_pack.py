"""The PLC integrator pack (``gangue plc pack``): generated from the map and the DBC, syntax-checked,
and its FUNCTION_BLOCK run scan by scan against the simulated PLC's robot program.

The Structured Text is checked and run by ``st_subset`` (a grammar, a semantic pass and an interpreter of
the subset the pack writes): no open-source IEC 61131-3 compiler installs here.
"""

from __future__ import annotations

import csv
import io
import random
import re
from pathlib import Path
from typing import Any

import pytest
from plc_support import make_target
from st_subset import FbInstance, StError, load

from appliance.base.errors import ConfigError
from drivers.plc.pack import (
    FB_NAME,
    NOTE_FILE,
    PLCOPEN_FILE,
    ST_FILE,
    TAG_COLUMNS,
    TAGS_FILE,
    PackSources,
    build_pack,
    load_sources,
    structured_text,
    write_pack,
)
from drivers.plc.register_map import SlotState, from_registers, to_registers
from drivers.plc.settings import BUILTIN_DBC, BUILTIN_REGISTER_MAP, WordOrder
from simulator.plc import SimulatedPlc

SCAN_MS = 10


@pytest.fixture(scope="module")
def sources() -> PackSources:
    return load_sources()


@pytest.fixture(scope="module")
def st_text(sources: PackSources) -> str:
    return structured_text(sources)


def _fb(text: str) -> tuple[FbInstance, list[int]]:
    fb = load(text).instance(FB_NAME)
    regs = [0] * 164
    fb.bind("Regs", regs)
    return fb, regs


# --------------------------------------------------------------------------------------------------
# The checker itself: it accepts the pack and refuses broken ST


def test_generated_st_parses_and_checks(st_text: str) -> None:
    prog = load(st_text)
    assert set(prog.pous) == {"GANGUEWORDS32", FB_NAME.upper()}
    assert {"GANGUEGRASPTARGET", "GANGUEAPPLIANCESTATUS", "GANGUEAPPLIANCEFAULTS"} <= set(prog.structs)


@pytest.mark.parametrize(
    ("broken", "expected"),
    [
        (
            lambda t: t.replace("        WatchdogFault := TRUE;\n    END_IF;\n", "        WatchdogFault := TRUE;\n", 1),
            "syntax",
        ),
        (lambda t: t.replace("Taken := Taken + 1;", "Taken := Takne + 1;"), "undeclared variable Takne"),
        (lambda t: t.replace("LastTaken := Target.seq;", "LastTaken := Target.sequence;"), "no member sequence"),
        (lambda t: t.replace("END_FUNCTION_BLOCK", "END_FUNCTION"), "syntax"),
        (lambda t: t.replace("NewTarget := TRUE;", "MAILBOX_SLOTS := 5;"), "constant MAILBOX_SLOTS"),
        (lambda t: t.replace("best := -1;", "best := seq;"), "cannot assign UINT to INT"),
        (lambda t: t.replace("dist := dist + 65536;", "dist := dist + seq;"), "between DINT and UINT"),
        (
            lambda t: t.replace("GangueWords32(Regs[base + SLOT_x], ", "GangueWords33(Regs[base + SLOT_x], "),
            "GangueWords33",
        ),
        (lambda t: t.replace("ResetEdge(CLK := reset_faults);", "ResetEdge(IN := reset_faults);"), "no input IN"),
        (lambda t: t.replace("seq : UINT;  ", "seq : UNIT;  ", 1), "unknown type UNIT"),
    ],
)
def test_checker_refuses_broken_st(st_text: str, broken: Any, expected: str) -> None:
    text = broken(st_text)
    assert text != st_text
    with pytest.raises(StError, match=expected):
        load(text)


# --------------------------------------------------------------------------------------------------
# The pack follows the map and the DBC


def test_every_register_and_slot_field_is_named_with_its_address(sources: PackSources, st_text: str) -> None:
    rmap = sources.register_map
    body = st_text.split("END_VAR\n\n", 1)[1]
    for r in rmap.registers:
        span = f"{r.address}" if r.width == 1 else f"{r.address}-{r.address + r.width - 1}"
        decl = re.search(rf"ADDR_{r.name} : UINT := {r.address};\s+\(\* {r.name}: register {span} \(4x", st_text)
        assert decl, r.name
        assert f"Regs[ADDR_{r.name}]" in body, f"{r.name} is neither read nor written"
    mb = rmap.mailbox
    for f in mb.fields:
        assert re.search(rf"SLOT_{f.name} : UINT := {f.offset};\s+\(\* {f.name}: slot offset {f.offset}", st_text)
        assert re.search(rf"SLOT_{f.name}[\] +]", body), f"slot field {f.name} is not used"
    for name, value in (("MAILBOX_SLOTS", mb.slots), ("MAILBOX_BASE", mb.base_address), ("MAILBOX_STRIDE", mb.stride)):
        assert re.search(rf"{name} : U?INT := {value};", st_text)
    assert f"ARRAY[0..{rmap.size - 1}] OF WORD" in st_text
    for word in ("appliance_status", "appliance_faults"):
        for b in rmap.register(word).bits:
            assert f"{word}_bits.{b.name} := ({word} AND 16#{1 << b.bit:04X}) <> 0;" in body
    assert re.search(rf"MAP_VERSION : UINT := {rmap.version};", st_text)
    err = rmap.register("appliance_error")
    for c in err.codes:
        assert re.search(rf"ERR_{c.name} : UINT := {c.code};", st_text), c.name


def test_regenerating_gives_identical_files(sources: PackSources, tmp_path: Path) -> None:
    first = write_pack(sources, tmp_path / "a")
    second = write_pack(load_sources(), tmp_path / "b")
    assert [p.name for p in first] == [ST_FILE, PLCOPEN_FILE, TAGS_FILE, NOTE_FILE]
    for a, b in zip(first, second, strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name


def test_a_map_without_reset_faults_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "map.yaml"
    text = BUILTIN_REGISTER_MAP.read_text()
    bad.write_text(re.sub(r"\n\s+- \{bit: 1, name: reset_faults[^\n]*", "", text))
    with pytest.raises(ConfigError, match="reset_faults"):
        load_sources(bad, BUILTIN_DBC)


def test_tag_list_matches_the_map_and_the_dbc(sources: PackSources) -> None:
    text = build_pack(sources)[TAGS_FILE]
    rows = list(csv.DictReader(io.StringIO(text)))
    assert tuple(rows[0]) == TAG_COLUMNS
    modbus = {r["name"]: r for r in rows if r["interface"] == "modbus"}
    rmap = sources.register_map
    expected: dict[str, tuple[str, str, str]] = {}
    for reg in rmap.registers:
        span = f"{reg.address}" if reg.width == 1 else f"{reg.address}-{reg.address + 1}"
        expected[reg.name] = (span, reg.type, reg.writer)
        for b in reg.bits:
            expected[f"{reg.name}.{b.name}"] = (f"{reg.address}.{b.bit}", "bool", reg.writer)
        for c in reg.codes:
            expected[f"{reg.name}.{c.name}"] = (f"{reg.address}", f"code {c.code}", reg.writer)
    mb = rmap.mailbox
    for slot in range(mb.slots):
        for f in mb.fields:
            a = mb.address(slot, f.name)
            expected[f"slot{slot}.{f.name}"] = (f"{a}" if f.width == 1 else f"{a}-{a + 1}", f.type, f.writer)
    assert {n: (r["address"], r["type"], r["writer"]) for n, r in modbus.items()} == expected
    assert modbus["slot2.x"]["unit"] == "0.1 mm" and modbus["slot0.angle"]["unit"] == "0.01 deg"
    can = {r["name"]: r for r in rows if r["interface"] == "can"}
    signals = {f"{m.name}.{s.name}": (m, s) for m in sources.dbc.db.messages for s in m.signals}
    assert set(can) == set(signals)
    for name, (m, s) in signals.items():
        bits = f"{s.start}" if s.length == 1 else f"{s.start}-{s.start + s.length - 1}"
        assert can[name]["address"] == f"0x{m.frame_id:03X} bits {bits}"
        assert can[name]["writer"] == m.senders[0].lower()
    assert can["GRASP_POSITION.x"]["unit"] == "0.1 mm" and can["GRASP_POSITION.x"]["type"] == "i24"
    assert all(r["description"] for r in rows)


def test_note_names_the_files_and_the_vendor_blocks(sources: PackSources) -> None:
    note = build_pack(sources)[NOTE_FILE]
    vendor_blocks = ("MB_SERVER", "MB_HOLD_REG", "MB_CLIENT", "Rockwell", "LastSeq")
    for needle in (ST_FILE, PLCOPEN_FILE, TAGS_FILE, FB_NAME, *vendor_blocks):
        assert needle in note


# --------------------------------------------------------------------------------------------------
# Behaviour of the FB, interpreted scan by scan


def _offer(regs: list[int], sources: PackSources, slot: int, seq: int, i: int) -> None:
    """The appliance's two writes: seq + payload in one request, then valid = 1."""
    mb = sources.register_map.mailbox
    block = mb.encode_block(make_target(i), seq, sources.word_order)
    first = mb.slot_address(slot) + mb.block_offset
    regs[first : first + len(block)] = block
    regs[mb.address(slot, "valid")] = 1


def _ack(regs: list[int], sources: PackSources, slot: int) -> int:
    return regs[sources.register_map.mailbox.address(slot, "ack")]


def test_new_seq_is_latched_and_acknowledged(sources: PackSources, st_text: str) -> None:
    fb, regs = _fb(st_text)
    fb.scan(0)
    assert not fb.get("NewTarget") and fb.get("Taken") == 0
    _offer(regs, sources, 2, 17, 5)
    fb.scan(SCAN_MS)
    assert fb.get("NewTarget") and fb.get("Taken") == 1
    assert _ack(regs, sources, 2) == 17
    target, want = fb.get("Target"), make_target(5)
    assert target["SEQ"] == 17 and target["SLOT"] == 2
    assert target["X"] == pytest.approx(want.x_mm) and target["Y"] == pytest.approx(want.y_mm)
    assert target["ANGLE"] == pytest.approx(want.angle_deg)
    assert target["LENGTH"] == pytest.approx(want.length_mm) and target["WIDTH"] == pytest.approx(want.width_mm)
    assert target["CLASS_CODE"] == want.class_code and target["ENCODER_COUNT"] == want.encoder_count
    fb.scan(2 * SCAN_MS)  # seq = ack: nothing more
    assert not fb.get("NewTarget") and fb.get("Taken") == 1


def test_consumed_seq_is_acknowledged_again_not_latched(sources: PackSources, st_text: str) -> None:
    fb, regs = _fb(st_text)
    _offer(regs, sources, 0, 300, 1)
    fb.scan(0)
    assert fb.get("Taken") == 1 and _ack(regs, sources, 0) == 300
    # A PLC power cycle: registers and volatile memory gone, VAR RETAIN kept; the appliance, which did not
    # see the ack, writes the slot again with the same seq.
    fb.restart()
    regs[:] = [0] * len(regs)
    _offer(regs, sources, 0, 300, 1)
    fb.scan(10_000)
    assert not fb.get("NewTarget")
    assert fb.get("Redelivered") == 1 and fb.get("Taken") == 0  # the counters are volatile
    assert _ack(regs, sources, 0) == 300
    _offer(regs, sources, 0, 301, 2)
    fb.scan(10_010)
    assert fb.get("NewTarget") and fb.get("Target")["SEQ"] == 301


def test_accept_false_takes_and_acknowledges_nothing(sources: PackSources, st_text: str) -> None:
    fb, regs = _fb(st_text)
    fb.set("Accept", False)
    _offer(regs, sources, 1, 9, 3)
    fb.scan(0)
    assert not fb.get("NewTarget") and _ack(regs, sources, 1) == 0
    fb.set("Accept", True)
    fb.scan(SCAN_MS)
    assert fb.get("NewTarget") and _ack(regs, sources, 1) == 9


def test_one_target_per_scan_next_seq_first_across_the_wrap(sources: PackSources, st_text: str) -> None:
    fb, regs = _fb(st_text)
    _offer(regs, sources, 3, 65534, 0)
    fb.scan(0)
    _offer(regs, sources, 0, 2, 1)  # after the wrap: 65535, then 1, then 2
    _offer(regs, sources, 1, 65535, 2)
    _offer(regs, sources, 2, 1, 3)
    order = []
    for k in range(1, 5):
        fb.scan(k * SCAN_MS)
        if fb.get("NewTarget"):
            order.append(fb.get("Target")["SEQ"])
    assert order == [65535, 1, 2]


def test_heartbeat_watchdog_and_reset_edge(sources: PackSources, st_text: str) -> None:
    fb, regs = _fb(st_text)
    hb = sources.register_map.register("appliance_heartbeat").address
    now = 0
    for _ in range(30):  # the appliance increments every 500 ms
        regs[hb] = (regs[hb] + 1) & 0xFFFF
        now += 500
        fb.scan(now)
        assert fb.get("ApplianceAlive") and not fb.get("WatchdogFault")
    fb.scan(now + 1990)  # stopped: just inside the 2 s timeout
    assert fb.get("ApplianceAlive") and not fb.get("WatchdogFault")
    fb.scan(now + 2000)
    assert not fb.get("ApplianceAlive") and fb.get("WatchdogFault")
    fb.set("reset_faults", True)  # a reset while the appliance is still silent does not clear it
    fb.scan(now + 2100)
    assert fb.get("WatchdogFault")
    assert regs[sources.register_map.register("plc_command").address] & 0x2  # the appliance sees the request
    fb.set("reset_faults", False)
    regs[hb] += 1
    fb.scan(now + 2200)
    assert fb.get("ApplianceAlive") and fb.get("WatchdogFault")  # latched until the next edge
    fb.set("reset_faults", True)
    fb.scan(now + 2300)
    assert not fb.get("WatchdogFault")


def test_plc_registers_heartbeat_command_and_encoder(sources: PackSources) -> None:
    rmap = sources.register_map
    for order in ("ABCD", "CDAB"):
        wo: WordOrder = order  # type: ignore[assignment]
        src = load_sources(word_order=wo)
        fb, regs = _fb(structured_text(src))
        fb.set("enable", True)
        fb.set("encoder_count", 0xFFFF_FFF0)
        beats = []
        for k in range(0, 3500, SCAN_MS):
            fb.scan(k)
            beats.append(regs[rmap.register("plc_heartbeat").address])
        assert beats[-1] == 3 and sorted(beats) == beats  # once a second
        enc = rmap.register("encoder_count")
        assert from_registers(regs[enc.address : enc.address + 2], "u32", wo) == 0xFFFF_FFF0
        assert regs[rmap.register("plc_command").address] == rmap.register("plc_command").mask("enable")
        assert regs[rmap.register("protocol_version").address] == rmap.version  # what the appliance checks
        _offer(regs, src, 1, 5, 7)
        fb.scan(4000)
        assert fb.get("Target")["ENCODER_COUNT"] == make_target(7).encoder_count
        assert fb.get("Target")["X"] == pytest.approx(make_target(7).x_mm)


def test_status_and_fault_words_are_decoded(sources: PackSources, st_text: str) -> None:
    rmap = sources.register_map
    fb, regs = _fb(st_text)
    status, faults = rmap.register("appliance_status"), rmap.register("appliance_faults")
    regs[status.address] = status.mask("running") | status.mask("belt_moving")
    regs[faults.address] = faults.mask("stalled")
    fb.scan(0)
    bits = fb.get("appliance_status_bits")
    assert {k for k, v in bits.items() if v} == {"RUNNING", "BELT_MOVING"}
    assert {k for k, v in fb.get("appliance_faults_bits").items() if v} == {"STALLED"}


def test_fb_takes_what_the_simulated_plc_takes(sources: PackSources, st_text: str) -> None:
    """Scripted appliance writes, PLC restarts and Accept switches, applied to the FB and to simulator/plc.py's
    robot program (each on its own register image): the same acknowledgements after every step, the same
    targets taken, the same re-acknowledged duplicates."""
    rmap = sources.register_map
    mb = rmap.mailbox
    fb, fb_regs = _fb(st_text)
    sim = SimulatedPlc(rmap)
    sim_regs = [0] * rmap.size
    rng = random.Random(37)
    next_seq = 65520  # crosses the wrap
    written: dict[int, tuple[int, int]] = {}  # slot -> (seq, target index) the appliance wrote last
    staged: set[int] = set()  # slots with seq + payload written, valid not yet
    now_ms = 0
    fb_taken: list[tuple[int, int, int]] = []
    fb_redelivered = 0  # the FB's counter is volatile: summed over its restarts
    accept = True

    def sim_scan() -> None:
        for slot in range(mb.slots):
            first = mb.slot_address(slot)
            st: SlotState = mb.decode_slot(sim_regs[first : first + mb.stride], sources.word_order)
            ack = sim._serve_slot(slot, st, {}, now_ms / 1000)
            if ack is not None:
                sim_regs[mb.address(slot, "ack")] = ack

    for _ in range(500):
        action = rng.random()
        if action < 0.06:  # PLC power cycle: registers zero, retentive memory kept; the appliance rewrites
            fb_redelivered += fb.get("Redelivered")
            fb.restart()
            fb_regs[:] = [0] * len(fb_regs)
            sim_regs[:] = [0] * len(sim_regs)
            staged.clear()
            for slot, (seq, i) in written.items():
                for regs in (fb_regs, sim_regs):
                    _offer(regs, sources, slot, seq, i)
        elif action < 0.12:
            accept = rng.random() < 0.5
            sim.ack_enabled = accept
        else:
            slot = rng.randrange(mb.slots)
            seq, valid, ack = (fb_regs[mb.address(slot, n)] for n in ("seq", "valid", "ack"))
            if valid and ack == seq:  # acknowledged: release the slot
                fb_regs[mb.address(slot, "valid")] = sim_regs[mb.address(slot, "valid")] = 0
                written.pop(slot, None)
            elif not valid and slot in staged:  # the second request: valid = 1
                staged.discard(slot)
                fb_regs[mb.address(slot, "valid")] = sim_regs[mb.address(slot, "valid")] = 1
            elif not valid:  # free: seq + payload of the next target (the first request)
                next_seq = next_seq % 0xFFFF + 1
                i = rng.randrange(100)
                written[slot] = (next_seq, i)
                staged.add(slot)
                for regs in (fb_regs, sim_regs):
                    _offer(regs, sources, slot, next_seq, i)
                    regs[mb.address(slot, "valid")] = 0
        for _ in range(mb.slots + 1):  # the FB takes one target per scan
            now_ms += SCAN_MS
            fb.set("Accept", accept)  # the caller passes its inputs every scan
            fb.scan(now_ms)
            if fb.get("NewTarget"):
                t = fb.get("Target")
                fb_taken.append((t["SEQ"], t["SLOT"], t["ENCODER_COUNT"]))
        sim_scan()
        acks = [(fb_regs[mb.address(s, "ack")], sim_regs[mb.address(s, "ack")]) for s in range(mb.slots)]
        assert all(a == b for a, b in acks), acks
    sim_taken = [(r.seq, r.slot, r.target.encoder_count) for r in sim.receipts]
    assert len(sim_taken) > 100 and sim.redelivered > 3
    assert sorted(fb_taken) == sorted(sim_taken)
    assert len(set(fb_taken)) == len(fb_taken)
    assert fb_redelivered + fb.get("Redelivered") == sim.redelivered


def test_word_registers_round_trip_through_the_fb_function(sources: PackSources) -> None:
    for order in ("ABCD", "CDAB"):
        wo: WordOrder = order  # type: ignore[assignment]
        prog = load(structured_text(load_sources(word_order=wo)))
        fb = prog.instance(FB_NAME)
        regs = [0] * 164
        fb.bind("Regs", regs)
        mb = sources.register_map.mailbox
        for value in (-1, -2_000_000, 0x7FFF_FFFF, 12345):
            regs[mb.address(0, "x") : mb.address(0, "x") + 2] = to_registers(value, "i32", wo)
            regs[mb.address(0, "seq")] = 1 + (value & 0xFF)
            regs[mb.address(0, "valid")] = 1
            fb.scan(0)
            assert fb.get("Target")["X"] == pytest.approx(value * 0.1)
