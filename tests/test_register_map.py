"""Register map: loader validation and the register codecs (no network)."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from appliance.base.errors import ConfigError, PlcProtocolError
from drivers.plc.base import GraspTarget
from drivers.plc.register_map import (
    REQUIRED_REGISTERS,
    SLOT_FIELDS,
    RegisterRangeError,
    decode_u32,
    encode_u32,
    from_registers,
    load_register_map,
    to_registers,
)
from drivers.plc.settings import BUILTIN_REGISTER_MAP


def test_builtin_map_loads_and_documents_every_register() -> None:
    m = load_register_map(BUILTIN_REGISTER_MAP)
    for name in REQUIRED_REGISTERS:
        reg = m.register(name)
        assert reg.description
    assert m.register("encoder_count").type == "u32"
    assert m.register("plc_command").mask("enable") == 1
    assert m.register("plc_command").mask("reset_faults") == 2
    assert m.register("appliance_status").mask("running") == 1
    box = m.mailbox
    assert box.slots == 4
    assert {f.name for f in box.fields} == set(SLOT_FIELDS)
    assert box.reserved  # spare registers per slot
    # seq + payload is one write; valid and ack lie outside it.
    block = range(box.block_offset, box.block_offset + box.block_length)
    assert box.field("seq").offset in block
    assert box.field("valid").offset not in block
    assert box.field("ack").offset not in block
    assert box.field("ack").writer == "plc"
    assert box.address(2, "ack") == box.base_address + 2 * box.stride + box.field("ack").offset
    assert m.size == box.end_address


@pytest.mark.parametrize(
    ("value", "abcd", "cdab"),
    [
        (0, [0, 0], [0, 0]),
        (0x12345678, [0x1234, 0x5678], [0x5678, 0x1234]),
        (2**32 - 1, [0xFFFF, 0xFFFF], [0xFFFF, 0xFFFF]),
        (2**32 - 2, [0xFFFF, 0xFFFE], [0xFFFE, 0xFFFF]),
        (65536, [1, 0], [0, 1]),
    ],
)
def test_u32_word_order(value: int, abcd: list[int], cdab: list[int]) -> None:
    assert encode_u32(value, "ABCD") == abcd
    assert encode_u32(value, "CDAB") == cdab
    assert decode_u32(abcd, "ABCD") == value
    assert decode_u32(cdab, "CDAB") == value


def test_signed_types_round_trip() -> None:
    cases: list[tuple[Any, list[int]]] = [
        ("i16", [-32768, -1, 0, 32767]),
        ("i32", [-(2**31), -123456, -1, 2**31 - 1]),
    ]
    for reg_type, values in cases:
        for wo in ("ABCD", "CDAB"):
            for v in values:
                regs = to_registers(v, reg_type, wo)
                assert all(0 <= r <= 0xFFFF for r in regs)
                assert from_registers(regs, reg_type, wo) == v


@pytest.mark.parametrize(
    ("value", "reg_type"), [(-1, "u16"), (65536, "u16"), (32768, "i16"), (2**32, "u32"), (2**31, "i32")]
)
def test_out_of_range_names_the_field(value: int, reg_type: Any) -> None:
    with pytest.raises(RegisterRangeError, match="speed") as info:
        to_registers(value, reg_type, field="speed")
    assert info.value.field == "speed"
    assert isinstance(info.value, ValueError)
    assert isinstance(info.value, PlcProtocolError)


def _target(**kw: Any) -> GraspTarget:
    base = dict(
        target_id="t",
        x_mm=-1234.5,
        y_mm=678.9,
        angle_deg=-179.99,
        length_mm=6553.5,
        width_mm=0.0,
        class_code=65535,
        encoder_count=2**32 - 1,
    )
    base.update(kw)
    return GraspTarget(**base)  # type: ignore[arg-type]


@pytest.mark.parametrize("word_order", ["ABCD", "CDAB"])
def test_slot_block_round_trip(word_order: Any) -> None:
    box = load_register_map().mailbox
    t = _target()
    regs = box.encode_block(t, 65535, word_order)
    assert len(regs) == box.block_length
    assert all(0 <= r <= 0xFFFF for r in regs)
    seq, d = box.decode_block(regs, word_order)
    assert seq == 65535
    assert d.x_mm == pytest.approx(t.x_mm, abs=0.05)
    assert d.y_mm == pytest.approx(t.y_mm, abs=0.05)
    assert d.angle_deg == pytest.approx(t.angle_deg, abs=0.005)
    assert d.length_mm == pytest.approx(t.length_mm, abs=0.05)
    assert d.width_mm == pytest.approx(t.width_mm, abs=0.05)
    assert (d.class_code, d.encoder_count) == (t.class_code, t.encoder_count)


def test_slot_word_order_is_visible_in_the_registers() -> None:
    box = load_register_map().mailbox
    t = _target(encoder_count=0x0001_0002)
    at = box.field("encoder_count").offset - box.block_offset
    assert box.encode_block(t, 1, "ABCD")[at : at + 2] == [1, 2]
    assert box.encode_block(t, 1, "CDAB")[at : at + 2] == [2, 1]


@pytest.mark.parametrize(
    ("field", "kw"),
    [
        ("x", {"x_mm": 3e8}),
        ("x", {"x_mm": math.nan}),
        ("y", {"y_mm": -3e8}),
        ("angle", {"angle_deg": 400.0}),
        ("length", {"length_mm": -0.1}),
        ("width", {"width_mm": 7000.0}),
        ("class_code", {"class_code": 70000}),
        ("class_code", {"class_code": 1.5}),
        ("encoder_count", {"encoder_count": 2**32}),
        ("encoder_count", {"encoder_count": -1}),
    ],
)
def test_encode_block_rejects_values_out_of_range(field: str, kw: dict[str, Any]) -> None:
    box = load_register_map().mailbox
    with pytest.raises(RegisterRangeError) as info:
        box.encode_block(_target(**kw), 1)
    assert info.value.field == field
    assert field in str(info.value)


def test_encode_block_rejects_seq_zero() -> None:
    with pytest.raises(RegisterRangeError, match="seq"):
        load_register_map().mailbox.encode_block(_target(), 0)


# ---------------------------------------------------------------------------------------- loader


def _builtin() -> dict[str, Any]:
    data = yaml.safe_load(BUILTIN_REGISTER_MAP.read_text(encoding="utf-8"))
    assert isinstance(data, dict)
    return data


def _reg(data: dict[str, Any], name: str) -> dict[str, Any]:
    return next(r for r in data["registers"] if r["name"] == name)


def _field(data: dict[str, Any], name: str) -> dict[str, Any]:
    return next(f for f in data["mailbox"]["fields"] if f["name"] == name)


def _valid_inside_block(d: dict[str, Any]) -> None:
    # Leave a gap inside the seq + payload block and put valid there: it would be written with the block.
    _field(d, "encoder_count")["offset"] = 11
    _field(d, "valid")["offset"] = 9
    d["mailbox"]["reserved"] = [10, 15]


Mutation = Callable[[dict[str, Any]], None]

BAD_MAPS: list[tuple[str, Mutation]] = [
    ("registers.encoder_count.type", lambda d: _reg(d, "encoder_count").update(type="u64")),
    ("registers.plc_heartbeat", lambda d: d["registers"].remove(_reg(d, "plc_heartbeat"))),
    ("registers.plc_command.address", lambda d: _reg(d, "plc_command").update(address=4)),
    ("registers.appliance_heartbeat.address", lambda d: _reg(d, "appliance_heartbeat").update(address=101)),
    ("registers[4].name", lambda d: _reg(d, "plc_heartbeat").update(name="PLC heartbeat")),
    ("registers.protocol_version", lambda d: d["registers"].remove(_reg(d, "protocol_version"))),
    ("registers.protocol_version.writer", lambda d: _reg(d, "protocol_version").update(writer="appliance")),
    ("registers.appliance_error.codes", lambda d: _reg(d, "appliance_error").pop("codes")),
    ("registers.appliance_error.codes[2]", lambda d: _reg(d, "appliance_error")["codes"][2].update(code=1)),
    ("registers.appliance_status.codes", lambda d: _reg(d, "appliance_status").update(codes=[])),
    ("registers.count_located.type", lambda d: _reg(d, "count_located").update(type="u16")),
    ("registers.count_acked.writer", lambda d: _reg(d, "count_acked").update(writer="plc")),
    ("registers.appliance_status.writer", lambda d: _reg(d, "appliance_status").update(writer="robot")),
    ("registers.appliance_status.colour", lambda d: _reg(d, "appliance_status").update(colour="red")),
    ("registers.encoder_count.bits", lambda d: _reg(d, "encoder_count").update(bits=[])),
    ("registers.encoder_count.scale", lambda d: _reg(d, "encoder_count").update(scale=0)),
    ("registers.plc_command.bits[1]", lambda d: _reg(d, "plc_command")["bits"][1].update(bit=0)),
    ("bogus", lambda d: d.update(bogus=1)),
    ("version", lambda d: d.update(version=1)),
    ("mailbox.stride", lambda d: d["mailbox"].update(stride="16")),
    ("mailbox.fields.valid.offset", lambda d: _valid_inside_block(d)),
    ("mailbox.fields.ack.writer", lambda d: _field(d, "ack").update(writer="appliance")),
    ("mailbox.fields.encoder_count.offset", lambda d: _field(d, "encoder_count").update(offset=15)),
    ("mailbox.fields.width", lambda d: d["mailbox"]["fields"].remove(_field(d, "width"))),
    ("mailbox.fields.seq.type", lambda d: _field(d, "seq").update(type="u32")),
    ("mailbox.fields.class_code.scale", lambda d: _field(d, "class_code").update(scale=0.1)),
    ("mailbox.fields.y.offset", lambda d: _field(d, "y").update(offset=2)),
    ("mailbox.reserved[0]", lambda d: d["mailbox"].update(reserved=[13])),
]


@pytest.mark.parametrize(("key", "mutate"), BAD_MAPS, ids=[k for k, _ in BAD_MAPS])
def test_loader_rejects_bad_map_naming_file_and_key(tmp_path: Path, key: str, mutate: Mutation) -> None:
    data = copy.deepcopy(_builtin())
    mutate(data)
    path = tmp_path / "map.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_register_map(path)
    assert info.value.file == str(path)
    assert info.value.key == key
    assert str(path) in str(info.value) and key in str(info.value)


def test_loader_rejects_unreadable_and_non_yaml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read") as info:
        load_register_map(tmp_path / "missing.yaml")
    assert info.value.key == ""
    bad = tmp_path / "bad.yaml"
    bad.write_text("registers: [\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_register_map(bad)
    bad.write_text("- 1\n- 2\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="expected a mapping"):
        load_register_map(bad)
