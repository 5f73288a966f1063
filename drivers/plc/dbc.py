"""The CAN frames between appliance, PLC and encoder node (``config/gangue.dbc``), through cantools.

One DBC file is the contract (the appliance, the simulated CAN PLC and docs/integrator.md's table come from
it); nothing here packs bytes by hand: cantools encodes and decodes every frame from the DBC.

Frames (names are the contract; identifiers, layout and scaling come from the file):

- ``GRASP_POSITION``, ``GRASP_SHAPE``, ``GRASP_COMMIT`` (appliance -> PLC): one grasp target split
  over three 8-byte frames, each carrying the target's ``seq``; COMMIT is sent last (data-valid last).
- ``GRASP_ACK`` (PLC -> appliance): ``seq`` + ``result`` (ACCEPTED, DUPLICATE, INCOMPLETE).
- ``APPLIANCE_HEARTBEAT`` (appliance -> PLC): counter + one signal per status bit (``status_<bit>``)
  and per fault bit (``fault_<bit>``) of the register map's ``appliance_status``/``appliance_faults``,
  and ``error_code`` (the map's ``appliance_error``).
- ``PLC_HEARTBEAT`` (PLC -> appliance): counter, the ``plc_command`` bits (``enable``,
  ``reset_faults``), ``last_seq``, the last seq the PLC consumed, and ``protocol_version`` (the map's
  ``protocol_version``).
- ``ENCODER_COUNT`` (encoder node -> appliance): the raw 32-bit counter.

Physical values are rounded to the nearest step of the signal's scale (cantools itself truncates),
then range-checked against the signal's [min|max]; a value that does not fit raises
``FrameRangeError`` naming message and signal. A received frame that cannot be decoded raises
``MalformedFrameError``; the links count and log those and carry on.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cantools

from appliance.base.errors import ConfigError, PlcProtocolError
from drivers.plc.base import GraspTarget
from drivers.plc.register_map import DecodedTarget, RegisterMap, load_register_map
from drivers.plc.settings import BUILTIN_DBC, BUILTIN_REGISTER_MAP

TARGET_FRAMES = ("GRASP_POSITION", "GRASP_SHAPE", "GRASP_COMMIT")  # in sending order; COMMIT last
REQUIRED_SIGNALS: dict[str, tuple[str, ...]] = {
    "GRASP_POSITION": ("seq", "x", "y"),
    "GRASP_SHAPE": ("seq", "angle", "length", "width"),
    "GRASP_COMMIT": ("seq", "encoder_count", "class_code"),
    "GRASP_ACK": ("seq", "result"),
    "APPLIANCE_HEARTBEAT": ("counter", "error_code"),
    "PLC_HEARTBEAT": ("counter", "last_seq", "protocol_version"),
    "ENCODER_COUNT": ("count",),
}
ACK_RESULTS = ("ACCEPTED", "DUPLICATE", "INCOMPLETE")
# Signal -> GraspTarget attribute (seq is handled apart).
TARGET_SIGNALS: dict[str, str] = {
    "x": "x_mm",
    "y": "y_mm",
    "angle": "angle_deg",
    "length": "length_mm",
    "width": "width_mm",
    "encoder_count": "encoder_count",
    "class_code": "class_code",
}
CAN_ERR_BUSOFF = 0x40  # Linux <linux/can/error.h>: error class "bus off" (arbitration id of an error frame)
CAN_ERR_CRTL = 0x04  # controller problems (error warning / passive)
CAN_ERR_RESTARTED = 0x100  # controller restarted after bus-off


class FrameRangeError(PlcProtocolError, ValueError):
    """A value does not fit its DBC signal (``field`` names message.signal)."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(f"{field}: {message}", backend="can")


class MalformedFrameError(PlcProtocolError):
    """A received frame with a known identifier could not be decoded (length, value, choice)."""

    def __init__(self, message: str) -> None:
        super().__init__(message, backend="can")


@dataclass(frozen=True)
class PlcHeartbeat:
    counter: int
    command: int  # plc_command word, bits of the register map
    last_seq: int
    protocol_version: int


@dataclass(frozen=True)
class GraspAck:
    seq: int
    result: str  # one of ACK_RESULTS


@dataclass(frozen=True)
class EncoderCount:
    count: int


@dataclass(frozen=True)
class TargetPart:
    """One of the three target frames as the PLC decodes it (physical values)."""

    frame: str
    seq: int
    values: dict[str, float]


@dataclass(frozen=True)
class ApplianceHeartbeat:
    counter: int
    status: int
    faults: int
    error_code: int


Decoded = PlcHeartbeat | GraspAck | EncoderCount | TargetPart | ApplianceHeartbeat


class GangueDbc:
    """The loaded DBC plus the bit correspondence with the register map. Use ``load_dbc``."""

    def __init__(self, db: Any, file: str, rmap: RegisterMap) -> None:
        self.db = db
        self.file = file
        self.register_map = rmap
        self._by_name = {m.name: m for m in db.messages}
        self._by_id = {m.frame_id: m for m in db.messages}
        self.ids: dict[str, int] = {name: self._by_name[name].frame_id for name in REQUIRED_SIGNALS}
        # word name -> {signal name: bit}
        self.word_bits: dict[str, dict[str, int]] = {
            "appliance_status": _bits(rmap, "appliance_status", "status_"),
            "appliance_faults": _bits(rmap, "appliance_faults", "fault_"),
            "plc_command": _bits(rmap, "plc_command", ""),
        }
        self._check()

    def message(self, name: str) -> Any:
        return self._by_name[name]

    def is_extended(self, name: str) -> bool:
        return bool(self._by_name[name].is_extended_frame)

    # ---------------------------------------------------------------------------------- checks

    def _check(self) -> None:
        for name, signals in REQUIRED_SIGNALS.items():
            names = {s.name for s in self._by_name[name].signals}
            for sig in signals:
                if sig not in names:
                    raise ConfigError(self.file, f"{name}.{sig}", "required signal is missing")
        for word, frame in (
            ("appliance_status", "APPLIANCE_HEARTBEAT"),
            ("appliance_faults", "APPLIANCE_HEARTBEAT"),
            ("plc_command", "PLC_HEARTBEAT"),
        ):
            msg = self._by_name[frame]
            have = {s.name: s for s in msg.signals}
            prefix = {"appliance_status": "status_", "appliance_faults": "fault_", "plc_command": ""}[word]
            for sig in self.word_bits[word]:
                s = have.get(sig)
                if s is None:
                    raise ConfigError(self.file, f"{frame}.{sig}", f"missing: {word} of the register map defines it")
                if s.length != 1:
                    raise ConfigError(self.file, f"{frame}.{sig}", "a status/command bit must be 1 bit long")
            extra = [
                s.name
                for s in msg.signals
                if prefix and s.name.startswith(prefix) and s.name not in self.word_bits[word]
            ]
            if extra:
                raise ConfigError(self.file, f"{frame}.{extra[0]}", f"not a bit of {word} in the register map")
        ack = self._by_name["GRASP_ACK"].get_signal_by_name("result")
        choices = {str(v) for v in (ack.choices or {}).values()}
        if not set(ACK_RESULTS) <= choices:
            raise ConfigError(self.file, "GRASP_ACK.result", f"value table must name {', '.join(ACK_RESULTS)}")

    # -------------------------------------------------------------------------------- encoding

    def encode(self, name: str, values: Mapping[str, float | int]) -> bytes:
        """Physical values -> frame data: rounded to the signal's step, range-checked, packed by cantools."""
        msg = self._by_name[name]
        raw: dict[str, int] = {}
        for sig in msg.signals:
            if sig.name not in values:
                raise FrameRangeError(f"{name}.{sig.name}", "no value given")
            raw[sig.name] = _to_raw(sig, values[sig.name], f"{name}.{sig.name}")
        try:
            data: bytes = msg.encode(raw, scaling=False, strict=True)
        except cantools.database.EncodeError as exc:
            raise FrameRangeError(name, str(exc)) from exc
        return data

    def encode_target(self, target: GraspTarget, seq: int) -> list[tuple[str, bytes]]:
        """The three frames of one target, in sending order (COMMIT last)."""
        frames = []
        for name in TARGET_FRAMES:
            values: dict[str, float | int] = {"seq": seq}
            for sig in self._by_name[name].signals:
                if sig.name in TARGET_SIGNALS:
                    values[sig.name] = getattr(target, TARGET_SIGNALS[sig.name])
            frames.append((name, self.encode(name, values)))
        return frames

    def encode_appliance_heartbeat(self, counter: int, status: int, faults: int, error_code: int = 0) -> bytes:
        values: dict[str, float | int] = {"counter": counter & 0xFFFF, "error_code": error_code}
        for sig, bit in self.word_bits["appliance_status"].items():
            values[sig] = (status >> bit) & 1
        for sig, bit in self.word_bits["appliance_faults"].items():
            values[sig] = (faults >> bit) & 1
        return self.encode("APPLIANCE_HEARTBEAT", values)

    def encode_plc_heartbeat(self, counter: int, command: int, last_seq: int, protocol_version: int) -> bytes:
        values: dict[str, float | int] = {
            "counter": counter & 0xFFFF,
            "last_seq": last_seq,
            "protocol_version": protocol_version,
        }
        for sig, bit in self.word_bits["plc_command"].items():
            values[sig] = (command >> bit) & 1
        return self.encode("PLC_HEARTBEAT", values)

    def encode_ack(self, seq: int, result: str) -> bytes:
        ack = self._by_name["GRASP_ACK"].get_signal_by_name("result")
        code = next(k for k, v in (ack.choices or {}).items() if str(v) == result)
        return self.encode("GRASP_ACK", {"seq": seq, "result": int(code)})

    def encode_encoder(self, count: int) -> bytes:
        return self.encode("ENCODER_COUNT", {"count": count})

    def check_target(self, target: GraspTarget) -> None:
        """Raise ``FrameRangeError`` now if ``target`` does not fit the frames (seq 1 stands in)."""
        self.encode_target(target, 1)

    # -------------------------------------------------------------------------------- decoding

    def name_of(self, frame_id: int) -> str | None:
        msg = self._by_id.get(frame_id)
        return None if msg is None else str(msg.name)

    def decode(self, frame_id: int, data: bytes) -> Decoded | None:
        """A frame of the contract, decoded; None for an identifier the DBC does not know."""
        msg = self._by_id.get(frame_id)
        if msg is None:
            return None
        name = msg.name
        if len(data) != msg.length:
            raise MalformedFrameError(f"{name} (0x{frame_id:X}): {len(data)} data bytes, the DBC says {msg.length}")
        try:
            raw = msg.decode(bytes(data), decode_choices=False, scaling=False)
            phys = msg.decode(bytes(data), decode_choices=False, scaling=True)
        except (cantools.database.DecodeError, ValueError) as exc:
            raise MalformedFrameError(f"{name} (0x{frame_id:X}): {exc}") from exc
        for sig in msg.signals:  # out-of-range raw values (a PLC bug, a corrupted frame) are refused
            v = phys[sig.name]
            low = sig.minimum is not None and v < sig.minimum - 1e-9
            if low or (sig.maximum is not None and v > sig.maximum + 1e-9):
                raise MalformedFrameError(f"{name}.{sig.name} = {v} outside [{sig.minimum}, {sig.maximum}]")
        if name == "PLC_HEARTBEAT":
            cmd = sum(int(raw[sig]) << bit for sig, bit in self.word_bits["plc_command"].items())
            return PlcHeartbeat(int(raw["counter"]), cmd, int(raw["last_seq"]), int(raw["protocol_version"]))
        if name == "GRASP_ACK":
            sig = msg.get_signal_by_name("result")
            choice = (sig.choices or {}).get(int(raw["result"]))
            if choice is None or str(choice) not in ACK_RESULTS:
                raise MalformedFrameError(f"GRASP_ACK.result = {raw['result']} is not a known result")
            return GraspAck(int(raw["seq"]), str(choice))
        if name == "ENCODER_COUNT":
            return EncoderCount(int(raw["count"]))
        if name == "APPLIANCE_HEARTBEAT":
            status = sum(int(raw[s]) << b for s, b in self.word_bits["appliance_status"].items())
            faults = sum(int(raw[s]) << b for s, b in self.word_bits["appliance_faults"].items())
            return ApplianceHeartbeat(int(raw["counter"]), status, faults, int(raw["error_code"]))
        if name in TARGET_FRAMES:
            values = {s: float(phys[s]) for s in phys if s != "seq"}
            return TargetPart(name, int(raw["seq"]), values)
        return None


def assemble_target(parts: Mapping[str, TargetPart]) -> DecodedTarget:
    """The target from its three decoded frames (what the PLC program does)."""
    v: dict[str, float] = {}
    for p in parts.values():
        v.update(p.values)
    return DecodedTarget(
        x_mm=v["x"],
        y_mm=v["y"],
        angle_deg=v["angle"],
        length_mm=v["length"],
        width_mm=v["width"],
        class_code=int(v["class_code"]),
        encoder_count=int(v["encoder_count"]),
    )


def _bits(rmap: RegisterMap, register: str, prefix: str) -> dict[str, int]:
    return {f"{prefix}{b.name}": b.bit for b in rmap.register(register).bits}


def _to_raw(sig: Any, value: Any, field: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise FrameRangeError(field, f"expected a number, got {value!r}")
    if not math.isfinite(value):
        raise FrameRangeError(field, f"value must be finite, got {value!r}")
    raw = round((value - sig.offset) / sig.scale)
    lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
    hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    phys = raw * sig.scale + sig.offset
    if (
        not lo <= raw <= hi
        or (sig.minimum is not None and phys < sig.minimum - abs(sig.scale) * 1e-6)
        or (sig.maximum is not None and phys > sig.maximum + abs(sig.scale) * 1e-6)
    ):
        raise FrameRangeError(field, f"{value} does not fit [{sig.minimum}, {sig.maximum}] {sig.unit or ''}".rstrip())
    return int(raw)


def load_dbc(
    path: str | Path = BUILTIN_DBC, register_map: str | Path | RegisterMap = BUILTIN_REGISTER_MAP
) -> GangueDbc:
    """Load and check the DBC; every error names the file and the message.signal at fault."""
    file = str(path)
    rmap = register_map if isinstance(register_map, RegisterMap) else load_register_map(register_map)
    try:
        db = cantools.database.load_file(file, database_format="dbc", strict=True)
    except FileNotFoundError as exc:
        raise ConfigError(file, "", f"cannot read DBC file: {exc.strerror or exc}") from exc
    except OSError as exc:
        raise ConfigError(file, "", f"cannot read DBC file: {exc.strerror or exc}") from exc
    except Exception as exc:  # cantools raises its own ParseError / Error kinds
        raise ConfigError(file, "", f"not a valid DBC file: {exc}") from exc
    if not isinstance(db, cantools.database.can.Database):
        raise ConfigError(file, "", "not a CAN database")
    names = {m.name for m in db.messages}
    for name in REQUIRED_SIGNALS:
        if name not in names:
            raise ConfigError(file, name, "required message is missing")
    for m in db.messages:
        if m.length > 8:
            raise ConfigError(file, m.name, f"{m.length} bytes: classic CAN frames carry at most 8")
    return GangueDbc(db, file, rmap)


# --------------------------------------------------------------------------------------------------
# Documentation: docs/integrator.md's table is generated from the DBC (and a test checks it is current).


def markdown_table(dbc: GangueDbc) -> str:
    """The frames of the DBC as Markdown: one table of frames, one of their signals."""
    rmap = dbc.register_map
    bit_doc: dict[str, str] = {}
    for word, prefix in (("appliance_status", "status_"), ("appliance_faults", "fault_"), ("plc_command", "")):
        for b in rmap.register(word).bits:
            bit_doc[f"{prefix}{b.name}"] = f"{word} bit {b.bit}: {' '.join(b.description.split())}"
    lines = [
        "| id | frame | bytes | sender | period | description |",
        "|---|---|---|---|---|---|",
    ]
    msgs = sorted(dbc.db.messages, key=lambda m: m.frame_id)
    for m in msgs:
        period = f"{m.cycle_time} ms" if m.cycle_time else "on event"
        desc = " ".join((m.comment or "").split())
        lines.append(f"| 0x{m.frame_id:03X} | {m.name} | {m.length} | {', '.join(m.senders)} | {period} | {desc} |")
    lines += [
        "",
        "| frame | signal | bits | type | scale | range | unit | description |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m in msgs:
        for s in sorted(m.signals, key=lambda s: s.start):
            bits = f"{s.start}" if s.length == 1 else f"{s.start}-{s.start + s.length - 1}"
            kind = ("i" if s.is_signed else "u") + str(s.length)
            desc = " ".join((s.comment or bit_doc.get(s.name, "")).split())
            if s.choices:
                desc += " Values: " + ", ".join(f"{k} {v}" for k, v in s.choices.items()) + "."
            lines.append(
                f"| {m.name} | {s.name} | {bits} | {kind} | {s.scale:g} | {_num(s.minimum)}..{_num(s.maximum)} | "
                f"{s.unit or ''} | {desc} |"
            )
    return "\n".join(lines) + "\n"


def _num(v: float | None) -> str:
    if v is None:
        return ""
    return str(int(v)) if float(v).is_integer() else f"{v:.10g}"


if __name__ == "__main__":  # python -m drivers.plc.dbc [DBC]: print the Markdown tables
    import sys

    print(markdown_table(load_dbc(sys.argv[1] if len(sys.argv) > 1 else BUILTIN_DBC)), end="")
