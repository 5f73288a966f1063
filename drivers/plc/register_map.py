"""The Modbus register map (``config/modbus_map.yaml``) as typed, frozen dataclasses, plus the codecs.

One map is shared by the appliance, the simulated PLC and the documentation, so a register can never
sit at two different addresses on the two sides. Addresses are 0-based protocol addresses.

Codecs: ``to_registers``/``from_registers`` turn one integer into its 1 or 2 registers (word order
"ABCD" = high word first, "CDAB" = low word first); ``Mailbox.encode_block``/``decode_block`` turn a
``GraspTarget`` + seq into the registers of one slot's seq + payload block and back. A value that
does not fit its register type raises ``RegisterRangeError`` (both a ``PlcProtocolError`` and a
``ValueError``) naming the field.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, cast, get_args

import yaml

from appliance.base.errors import ConfigError, PlcProtocolError
from appliance.base.textfile import read_problem, yaml_problem
from drivers.plc.base import GraspTarget
from drivers.plc.settings import BUILTIN_REGISTER_MAP, WordOrder

RegType = Literal["u16", "i16", "u32", "i32"]
Writer = Literal["appliance", "plc"]

REG_TYPES: tuple[str, ...] = get_args(RegType)
WRITERS: tuple[str, ...] = get_args(Writer)
WORD_ORDERS: tuple[str, ...] = get_args(WordOrder)
WIDTH: dict[str, int] = {"u16": 1, "i16": 1, "u32": 2, "i32": 2}
RANGE: dict[str, tuple[int, int]] = {
    "u16": (0, 0xFFFF),
    "i16": (-0x8000, 0x7FFF),
    "u32": (0, 0xFFFF_FFFF),
    "i32": (-0x8000_0000, 0x7FFF_FFFF),
}
# Modbus limits per request (function 3 reads up to 125 registers, function 16 writes up to 123).
MAX_READ_REGISTERS = 125
MAX_WRITE_REGISTERS = 123

# The protocol version this appliance speaks: the map's ``version``, held by the PLC in protocol_version.
PROTOCOL_VERSION = 2
# Registers the appliance code relies on; the map may not drop or rename them.
REQUIRED_REGISTERS = (
    "appliance_heartbeat",
    "appliance_status",
    "appliance_faults",
    "protocol_version",
    "plc_heartbeat",
    "plc_command",
    "encoder_count",
)
VERSION_REGISTER = "protocol_version"
ERROR_REGISTER = "appliance_error"  # optional: the appliance writes it where the map names it
COUNTER_PREFIX = "count_"  # count_<name>: the service's counter <name>, optional, as many as the map names
# Mailbox payload field -> GraspTarget attribute.
PAYLOAD_FIELDS: dict[str, str] = {
    "x": "x_mm",
    "y": "y_mm",
    "angle": "angle_deg",
    "length": "length_mm",
    "width": "width_mm",
    "class_code": "class_code",
    "encoder_count": "encoder_count",
}
INTEGER_FIELDS = frozenset({"class_code", "encoder_count"})  # counts and codes: never scaled
HANDSHAKE_FIELDS = ("seq", "valid", "ack")
SLOT_FIELDS = (*HANDSHAKE_FIELDS, *PAYLOAD_FIELDS)

_NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")


class RegisterRangeError(PlcProtocolError, ValueError):
    """A value does not fit the register type of its field (``field`` names it)."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(f"{field}: {message}", backend="modbus")


class RegisterDecodeError(PlcProtocolError, ValueError):
    """Registers that cannot be decoded: too few or too many for the value, or an unknown word order."""

    def __init__(self, message: str) -> None:
        super().__init__(message, backend="modbus")


# --------------------------------------------------------------------------------------------------
# Integer <-> registers


def _check_word_order(word_order: str) -> None:
    if word_order not in WORD_ORDERS:
        raise RegisterDecodeError(f"word order must be one of {', '.join(WORD_ORDERS)}, got {word_order!r}")


def to_registers(value: int, reg_type: RegType, word_order: WordOrder = "ABCD", *, field: str = "value") -> list[int]:
    """Encode one integer into 1 (16-bit types) or 2 (32-bit types) registers."""
    _check_word_order(word_order)
    if isinstance(value, bool) or not isinstance(value, int):
        raise RegisterRangeError(field, f"expected an integer, got {value!r}")
    lo, hi = RANGE[reg_type]
    if not lo <= value <= hi:
        raise RegisterRangeError(field, f"{value} does not fit {reg_type} ({lo}..{hi})")
    if WIDTH[reg_type] == 1:
        return [value & 0xFFFF]
    raw = value & 0xFFFF_FFFF
    high, low = raw >> 16, raw & 0xFFFF
    return [high, low] if word_order == "ABCD" else [low, high]


def from_registers(registers: Sequence[int], reg_type: RegType, word_order: WordOrder = "ABCD") -> int:
    """Decode the 1 or 2 registers of one value (sign applied for i16/i32)."""
    _check_word_order(word_order)
    width = WIDTH[reg_type]
    if len(registers) != width:
        raise RegisterDecodeError(f"{reg_type} needs {width} register(s), got {len(registers)}")
    if width == 1:
        raw = registers[0] & 0xFFFF
    else:
        a, b = registers[0] & 0xFFFF, registers[1] & 0xFFFF
        high, low = (a, b) if word_order == "ABCD" else (b, a)
        raw = (high << 16) | low
    if reg_type.startswith("i"):
        bits = 16 * width
        if raw >= 1 << (bits - 1):
            raw -= 1 << bits
    return raw


def encode_u32(value: int, word_order: WordOrder = "ABCD", *, field: str = "u32") -> list[int]:
    return to_registers(value, "u32", word_order, field=field)


def decode_u32(registers: Sequence[int], word_order: WordOrder = "ABCD") -> int:
    return from_registers(registers, "u32", word_order)


def to_raw(value: float, scale: float, reg_type: RegType, *, field: str) -> int:
    """Physical value -> nearest register step, range-checked for the register type."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise RegisterRangeError(field, f"expected a number, got {value!r}")
    if not math.isfinite(value):
        raise RegisterRangeError(field, f"value must be finite, got {value!r}")
    raw = value if isinstance(value, int) and scale == 1 else round(value / scale)
    lo, hi = RANGE[reg_type]
    if not lo <= raw <= hi:
        raise RegisterRangeError(
            field, f"{value} does not fit {reg_type} at scale {scale} (range {lo * scale:g}..{hi * scale:g})"
        )
    return raw


# --------------------------------------------------------------------------------------------------
# The map


@dataclass(frozen=True)
class BitDef:
    bit: int
    name: str
    description: str


@dataclass(frozen=True)
class CodeDef:
    """One value of a code register (``appliance_error``)."""

    code: int
    name: str
    description: str


@dataclass(frozen=True)
class RegisterDef:
    """One named register (1 or 2 protocol addresses starting at ``address``)."""

    name: str
    address: int
    type: RegType
    writer: Writer
    description: str
    scale: float = 1.0
    unit: str = ""
    bits: tuple[BitDef, ...] = ()
    codes: tuple[CodeDef, ...] = ()

    @property
    def width(self) -> int:
        return WIDTH[self.type]

    def code(self, name: str) -> int | None:
        """The value of a named code of this register, None when the map does not define it."""
        for c in self.codes:
            if c.name == name:
                return c.code
        return None

    def code_name(self, value: int) -> str | None:
        for c in self.codes:
            if c.code == value:
                return c.name
        return None

    def mask(self, bit_name: str) -> int:
        """The bit mask of a named bit of this status/command word."""
        for b in self.bits:
            if b.name == bit_name:
                return 1 << b.bit
        raise KeyError(f"register {self.name!r} has no bit {bit_name!r}")


@dataclass(frozen=True)
class SlotField:
    """One field of a mailbox slot, at ``offset`` from the slot's first register."""

    name: str
    offset: int
    type: RegType
    writer: Writer
    description: str
    scale: float = 1.0
    unit: str = ""

    @property
    def width(self) -> int:
        return WIDTH[self.type]


@dataclass(frozen=True)
class DecodedTarget:
    """A slot payload decoded back to physical units (what the PLC sees)."""

    x_mm: float
    y_mm: float
    angle_deg: float
    length_mm: float
    width_mm: float
    class_code: int
    encoder_count: int


@dataclass(frozen=True)
class SlotState:
    seq: int
    valid: int
    ack: int
    target: DecodedTarget


@dataclass(frozen=True)
class Mailbox:
    """``slots`` grasp slots of ``stride`` registers each, from ``base_address``."""

    slots: int
    base_address: int
    stride: int
    fields: tuple[SlotField, ...]
    reserved: tuple[int, ...] = ()

    def field(self, name: str) -> SlotField:
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(f"mailbox has no field {name!r}")

    def slot_address(self, slot: int) -> int:
        if not 0 <= slot < self.slots:
            raise IndexError(f"slot {slot} out of range 0..{self.slots - 1}")
        return self.base_address + slot * self.stride

    def address(self, slot: int, field: str) -> int:
        return self.slot_address(slot) + self.field(field).offset

    @property
    def end_address(self) -> int:
        """One past the last register of the last slot."""
        return self.base_address + self.slots * self.stride

    @property
    def block_offset(self) -> int:
        """Offset of the seq + payload block (written in one request)."""
        return min(self.field(n).offset for n in ("seq", *PAYLOAD_FIELDS))

    @property
    def block_length(self) -> int:
        end = max(self.field(n).offset + self.field(n).width for n in ("seq", *PAYLOAD_FIELDS))
        return end - self.block_offset

    def encode_block(self, target: GraspTarget, seq: int, word_order: WordOrder = "ABCD") -> list[int]:
        """Registers of the seq + payload block; spare registers inside the block are written 0."""
        if not 1 <= seq <= 0xFFFF:
            raise RegisterRangeError("seq", f"must be 1..65535, got {seq}")
        regs = [0] * self.block_length
        base = self.block_offset
        self._put(regs, base, "seq", seq, word_order)
        for name, attr in PAYLOAD_FIELDS.items():
            f = self.field(name)
            value = getattr(target, attr)
            if name in INTEGER_FIELDS and (isinstance(value, bool) or not isinstance(value, int)):
                raise RegisterRangeError(name, f"expected an integer, got {value!r}")
            raw = to_raw(value, f.scale, f.type, field=name)
            self._put(regs, base, name, raw, word_order)
        return regs

    def decode_block(self, registers: Sequence[int], word_order: WordOrder = "ABCD") -> tuple[int, DecodedTarget]:
        """(seq, payload) from the registers of the seq + payload block."""
        if len(registers) != self.block_length:
            raise RegisterDecodeError(f"block needs {self.block_length} registers, got {len(registers)}")
        return self._decode(registers, self.block_offset, word_order)

    def decode_slot(self, registers: Sequence[int], word_order: WordOrder = "ABCD") -> SlotState:
        """The whole slot (``stride`` registers from the slot's first address)."""
        if len(registers) < self.stride:
            raise RegisterDecodeError(f"slot needs {self.stride} registers, got {len(registers)}")
        seq, target = self._decode(registers, 0, word_order)
        return SlotState(
            seq=seq,
            valid=self._get(registers, 0, "valid", word_order),
            ack=self._get(registers, 0, "ack", word_order),
            target=target,
        )

    def _decode(self, registers: Sequence[int], base: int, word_order: WordOrder) -> tuple[int, DecodedTarget]:
        def phys(name: str) -> float:
            return self._get(registers, base, name, word_order) * self.field(name).scale

        target = DecodedTarget(
            x_mm=phys("x"),
            y_mm=phys("y"),
            angle_deg=phys("angle"),
            length_mm=phys("length"),
            width_mm=phys("width"),
            class_code=self._get(registers, base, "class_code", word_order),
            encoder_count=self._get(registers, base, "encoder_count", word_order),
        )
        return self._get(registers, base, "seq", word_order), target

    def _put(self, regs: list[int], base: int, name: str, raw: int, word_order: WordOrder) -> None:
        f = self.field(name)
        at = f.offset - base
        regs[at : at + f.width] = to_registers(raw, f.type, word_order, field=name)

    def _get(self, regs: Sequence[int], base: int, name: str, word_order: WordOrder) -> int:
        f = self.field(name)
        at = f.offset - base
        return from_registers(regs[at : at + f.width], f.type, word_order)


@dataclass(frozen=True)
class RegisterMap:
    file: str
    version: int
    registers: tuple[RegisterDef, ...]
    mailbox: Mailbox

    def register(self, name: str) -> RegisterDef:
        for r in self.registers:
            if r.name == name:
                return r
        raise KeyError(f"register map {self.file} has no register {name!r}")

    def has(self, name: str) -> bool:
        return any(r.name == name for r in self.registers)

    @property
    def counters(self) -> dict[str, RegisterDef]:
        """Counter name (``count_<name>`` without the prefix) -> its register, by address."""
        regs = sorted(self.registers, key=lambda r: r.address)
        return {r.name[len(COUNTER_PREFIX) :]: r for r in regs if r.name.startswith(COUNTER_PREFIX)}

    @property
    def error_register(self) -> RegisterDef | None:
        return self.register(ERROR_REGISTER) if self.has(ERROR_REGISTER) else None

    @property
    def size(self) -> int:
        """One past the highest address in use: a PLC data block of this many registers holds it all."""
        top = max(r.address + r.width for r in self.registers)
        return max(top, self.mailbox.end_address)


# --------------------------------------------------------------------------------------------------
# Loader


def load_register_map(path: str | Path = BUILTIN_REGISTER_MAP) -> RegisterMap:
    """Load and validate a register map; every error names the file and the offending key."""
    file = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(file, "", f"cannot read register map: {read_problem(exc)}") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(file, "", f"not valid YAML: {yaml_problem(exc)}") from exc
    return register_map_from_dict(data, file=file)


def register_map_from_dict(data: Any, *, file: str) -> RegisterMap:
    top = _mapping(data, file, "", required=("version", "registers", "mailbox"), optional=())
    version = _int(top["version"], file, "version", lo=1, hi=0xFFFF)
    if version != PROTOCOL_VERSION:
        raise ConfigError(
            file,
            "version",
            f"this appliance speaks register map version {PROTOCOL_VERSION}, the file is version {version}",
        )
    raw_regs = top["registers"]
    if not isinstance(raw_regs, list) or not raw_regs:
        raise ConfigError(file, "registers", "expected a non-empty list of registers")
    registers: list[RegisterDef] = []
    for i, item in enumerate(raw_regs):
        registers.append(_register(item, file, i))
    names = [r.name for r in registers]
    for i, name in enumerate(names):
        if name in names[:i]:
            raise ConfigError(file, f"registers.{name}", "duplicate register name")
    for name in REQUIRED_REGISTERS:
        if name not in names:
            raise ConfigError(file, f"registers.{name}", "required register is missing")
    enc = next(r for r in registers if r.name == "encoder_count")
    if enc.type not in ("u16", "u32"):
        raise ConfigError(file, "registers.encoder_count.type", f"encoder counter must be u16 or u32, got {enc.type}")
    for r in registers:
        _check_role(r, file)
    mailbox = _mailbox(top["mailbox"], file)

    owner: dict[int, str] = {}
    for r in registers:
        for a in range(r.address, r.address + r.width):
            if a > 0xFFFF:
                raise ConfigError(file, f"registers.{r.name}.address", "register runs past address 65535")
            if mailbox.base_address <= a < mailbox.end_address:
                raise ConfigError(
                    file,
                    f"registers.{r.name}.address",
                    f"address {a} lies inside the mailbox ({mailbox.base_address}..{mailbox.end_address - 1})",
                )
            if a in owner:
                raise ConfigError(file, f"registers.{r.name}.address", f"address {a} is already used by {owner[a]}")
            owner[a] = r.name
    return RegisterMap(file=file, version=version, registers=tuple(registers), mailbox=mailbox)


def _check_role(r: RegisterDef, file: str) -> None:
    """The registers whose meaning the appliance code knows: their type and writer."""
    where = f"registers.{r.name}"
    want: tuple[str, str] | None = None
    if r.name == VERSION_REGISTER:
        want = ("u16", "plc")
    elif r.name == ERROR_REGISTER:
        want = ("u16", "appliance")
        if not r.codes:
            raise ConfigError(file, f"{where}.codes", "the error register needs its table of codes")
    elif r.name.startswith(COUNTER_PREFIX):
        want = ("u32", "appliance")
    if want is None:
        if r.codes:
            raise ConfigError(file, f"{where}.codes", f"codes are only allowed on {ERROR_REGISTER}")
        return
    if r.type != want[0]:
        raise ConfigError(file, f"{where}.type", f"{r.name} must be {want[0]}, got {r.type}")
    if r.writer != want[1]:
        raise ConfigError(file, f"{where}.writer", f"{r.name} is written by the {want[1]}")
    if r.scale != 1:
        raise ConfigError(file, f"{where}.scale", f"{r.name} is a raw integer: scale must be 1")


def _register(item: Any, file: str, index: int) -> RegisterDef:
    where = _item_key(item, "registers", index)
    d = _mapping(
        item,
        file,
        where,
        required=("name", "address", "type", "writer", "description"),
        optional=("scale", "unit", "bits", "codes"),
    )
    name = _name(d["name"], file, f"{where}.name")
    reg_type = _choice(d["type"], REG_TYPES, file, f"{where}.type")
    bits: list[BitDef] = []
    if "bits" in d:
        if reg_type != "u16":
            raise ConfigError(file, f"{where}.bits", "bit meanings are only allowed on u16 registers")
        bits = [BitDef(*e) for e in _value_table(d["bits"], file, f"{where}.bits", "bit", 15, allow_empty=True)]
    codes: list[CodeDef] = []
    if "codes" in d:
        if reg_type != "u16":
            raise ConfigError(file, f"{where}.codes", "codes are only allowed on u16 registers")
        codes = [CodeDef(*e) for e in _value_table(d["codes"], file, f"{where}.codes", "code", 0xFFFF)]
    return RegisterDef(
        name=name,
        address=_int(d["address"], file, f"{where}.address", lo=0, hi=0xFFFF),
        type=cast(RegType, reg_type),
        writer=cast(Writer, _choice(d["writer"], WRITERS, file, f"{where}.writer")),
        description=_text(d["description"], file, f"{where}.description"),
        scale=_scale(d.get("scale", 1), file, f"{where}.scale"),
        unit=_str(d.get("unit", ""), file, f"{where}.unit"),
        bits=tuple(bits),
        codes=tuple(codes),
    )


def _value_table(
    data: Any, file: str, where: str, value_key: str, hi: int, *, allow_empty: bool = False
) -> list[tuple[int, str, str]]:
    """A list of {<value_key>, name, description} (the bits of a word, the codes of a register) as
    (value, name, description); each value and each name at most once."""
    if not isinstance(data, list) or not (data or allow_empty):
        what = "a list" if allow_empty else "a non-empty list"
        raise ConfigError(file, where, f"expected {what} of {{{value_key}, name, description}}")
    out: list[tuple[int, str, str]] = []
    for j, item in enumerate(data):
        iw = f"{where}[{j}]"
        d = _mapping(item, file, iw, required=(value_key, "name", "description"), optional=())
        value = _int(d[value_key], file, f"{iw}.{value_key}", lo=0, hi=hi)
        name = _name(d["name"], file, f"{iw}.name")
        if any(v == value or n == name for v, n, _ in out):
            raise ConfigError(file, iw, f"{value_key} {value} ({name}) is defined twice")
        out.append((value, name, _text(d["description"], file, f"{iw}.description")))
    return out


def _mailbox(data: Any, file: str) -> Mailbox:
    d = _mapping(data, file, "mailbox", required=("slots", "base_address", "stride", "fields"), optional=("reserved",))
    slots = _int(d["slots"], file, "mailbox.slots", lo=1, hi=64)
    base = _int(d["base_address"], file, "mailbox.base_address", lo=0, hi=0xFFFF)
    stride = _int(d["stride"], file, "mailbox.stride", lo=1, hi=MAX_READ_REGISTERS)
    if base + slots * stride > 0x10000:
        raise ConfigError(file, "mailbox.slots", "the mailbox runs past address 65535")
    raw_fields = d["fields"]
    if not isinstance(raw_fields, list):
        raise ConfigError(file, "mailbox.fields", "expected a list of fields")
    fields: list[SlotField] = []
    used: dict[int, str] = {}
    for i, item in enumerate(raw_fields):
        where = _item_key(item, "mailbox.fields", i)
        fd = _mapping(
            item,
            file,
            where,
            required=("name", "offset", "type", "writer", "description"),
            optional=("scale", "unit"),
        )
        name = _name(fd["name"], file, f"{where}.name")
        if name not in SLOT_FIELDS:
            raise ConfigError(file, f"{where}.name", f"unknown slot field (known: {', '.join(SLOT_FIELDS)})")
        if any(f.name == name for f in fields):
            raise ConfigError(file, f"{where}.name", "duplicate slot field")
        f = SlotField(
            name=name,
            offset=_int(fd["offset"], file, f"{where}.offset", lo=0, hi=stride - 1),
            type=cast(RegType, _choice(fd["type"], REG_TYPES, file, f"{where}.type")),
            writer=cast(Writer, _choice(fd["writer"], WRITERS, file, f"{where}.writer")),
            description=_text(fd["description"], file, f"{where}.description"),
            scale=_scale(fd.get("scale", 1), file, f"{where}.scale"),
            unit=_str(fd.get("unit", ""), file, f"{where}.unit"),
        )
        if f.offset + f.width > stride:
            raise ConfigError(file, f"{where}.offset", f"field runs past the slot stride {stride}")
        if name in HANDSHAKE_FIELDS and (f.type != "u16" or f.scale != 1):
            raise ConfigError(file, f"{where}.type", "seq, valid and ack must be u16 with scale 1")
        if name in INTEGER_FIELDS and f.scale != 1:
            raise ConfigError(file, f"{where}.scale", f"{name} is a raw integer: scale must be 1")
        expected_writer = "plc" if name == "ack" else "appliance"
        if f.writer != expected_writer:
            raise ConfigError(file, f"{where}.writer", f"{name} is written by the {expected_writer}")
        for off in range(f.offset, f.offset + f.width):
            if off in used:
                raise ConfigError(file, f"{where}.offset", f"slot offset {off} is already used by {used[off]}")
            used[off] = name
        fields.append(f)
    for name in SLOT_FIELDS:
        if name not in used.values():
            raise ConfigError(file, f"mailbox.fields.{name}", "required slot field is missing")
    reserved_raw = d.get("reserved", [])
    if not isinstance(reserved_raw, list):
        raise ConfigError(file, "mailbox.reserved", "expected a list of slot offsets")
    reserved: list[int] = []
    for j, r in enumerate(reserved_raw):
        off = _int(r, file, f"mailbox.reserved[{j}]", lo=0, hi=stride - 1)
        if off in used:
            raise ConfigError(file, f"mailbox.reserved[{j}]", f"slot offset {off} is already used by {used[off]}")
        used[off] = "reserved"
        reserved.append(off)
    box = Mailbox(slots=slots, base_address=base, stride=stride, fields=tuple(fields), reserved=tuple(reserved))
    # seq + payload go out in one request, data-valid after it: valid and ack must lie outside that block.
    lo, hi = box.block_offset, box.block_offset + box.block_length
    for name in ("valid", "ack"):
        if lo <= box.field(name).offset < hi:
            raise ConfigError(
                file,
                f"mailbox.fields.{name}.offset",
                f"must lie outside the seq + payload block (offsets {lo}..{hi - 1}), which is written in one request",
            )
    if box.block_length > MAX_WRITE_REGISTERS:
        raise ConfigError(file, "mailbox.fields", f"seq + payload block exceeds {MAX_WRITE_REGISTERS} registers")
    return box


def _mapping(data: Any, file: str, key: str, *, required: Sequence[str], optional: Sequence[str]) -> Mapping[str, Any]:
    if not isinstance(data, dict):
        raise ConfigError(file, key, f"expected a mapping, got {type(data).__name__}")
    valid = (*required, *optional)
    for k in data:
        if k not in valid:
            sub = f"{key}.{k}" if key else str(k)
            raise ConfigError(file, sub, f"unknown key (valid keys here: {', '.join(sorted(valid))})")
    for k in required:
        if k not in data:
            raise ConfigError(file, f"{key}.{k}" if key else k, "required key is missing")
    return data


def _int(value: Any, file: str, key: str, *, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(file, key, f"expected an integer, got {value!r}")
    if not lo <= value <= hi:
        raise ConfigError(file, key, f"must be {lo}..{hi}, got {value}")
    return value


def _scale(value: Any, file: str, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
        raise ConfigError(file, key, f"expected a positive number, got {value!r}")
    return float(value)


def _str(value: Any, file: str, key: str) -> str:
    if not isinstance(value, str):
        raise ConfigError(file, key, f"expected a string, got {value!r}")
    return value


def _text(value: Any, file: str, key: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(file, key, "expected a non-empty description")
    return value.strip()


def _item_key(item: Any, key: str, index: int) -> str:
    """The key of a list item in error messages: ``key.<name>`` when it has a valid name, else ``key[index]``."""
    if isinstance(item, dict) and isinstance(item.get("name"), str) and _NAME_RE.match(item["name"]):
        return f"{key}.{item['name']}"
    return f"{key}[{index}]"


def _name(value: Any, file: str, key: str) -> str:
    if not isinstance(value, str) or not _NAME_RE.match(value):
        raise ConfigError(file, key, f"expected a lower_snake_case name, got {value!r}")
    return value


def _choice(value: Any, choices: tuple[str, ...], file: str, key: str) -> str:
    if value not in choices:
        raise ConfigError(file, key, f"must be one of {', '.join(choices)}, got {value!r}")
    return str(value)


# --------------------------------------------------------------------------------------------------
# Documentation: docs/integrator.md's table is generated from the map (and a test checks it is current).


def markdown_table(rmap: RegisterMap) -> str:
    """The register map as Markdown tables: registers, then one mailbox slot."""

    def unit(scale: float, u: str) -> str:
        return f"{scale:g} {u}".strip() if (u or scale != 1.0) else ""

    lines = [
        "| address | name | type | unit | writer | description |",
        "|---|---|---|---|---|---|",
    ]
    for r in sorted(rmap.registers, key=lambda r: r.address):
        addr = f"{r.address}" if r.width == 1 else f"{r.address}-{r.address + 1}"
        desc = " ".join(r.description.split())
        if r.bits:
            desc += " Bits: " + ", ".join(f"{b.bit} {b.name}" for b in r.bits) + "."
        if r.codes:
            desc += " Codes: the table below."
        lines.append(f"| {addr} | {r.name} | {r.type} | {unit(r.scale, r.unit)} | {r.writer} | {desc} |")
    if rmap.counters:
        lines += [
            "",
            f"Each `{COUNTER_PREFIX}*` register counts since the appliance's start and wraps modulo 2**32.",
        ]
    err = rmap.error_register
    if err is not None:
        lines += [
            "",
            f"Codes of `{err.name}` (register {err.address}):",
            "",
            "| code | name | meaning |",
            "|---|---|---|",
        ]
        lines += [f"| {c.code} | {c.name} | {' '.join(c.description.split())} |" for c in err.codes]
    mb = rmap.mailbox
    lines += [
        "",
        f"Mailbox: {mb.slots} slots; slot k starts at {mb.base_address} + k * {mb.stride}.",
        "",
        "| offset | field | type | unit | writer | description |",
        "|---|---|---|---|---|---|",
    ]
    for f in sorted(mb.fields, key=lambda f: f.offset):
        off = f"{f.offset}" if f.width == 1 else f"{f.offset}-{f.offset + 1}"
        desc = " ".join(f.description.split())
        lines.append(f"| {off} | {f.name} | {f.type} | {unit(f.scale, f.unit)} | {f.writer} | {desc} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # python -m drivers.plc.register_map [MAP]: print the Markdown tables
    import sys

    print(markdown_table(load_register_map(sys.argv[1] if len(sys.argv) > 1 else BUILTIN_REGISTER_MAP)), end="")
