"""Property-based tests (hypothesis) of what the appliance decodes from outside: Modbus registers, CAN
frames of ``config/gangue.dbc`` and configuration files. Whatever the input, it is decoded or refused
with one of the project's own errors (``appliance/base/errors.py``), never anything else.

Floats are drawn without subnormals: ONNX Runtime, loaded by other tests in this process, sets
flush-to-zero, under which hypothesis refuses to draw them.
"""

from __future__ import annotations

import contextlib
import copy
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from appliance.base.errors import ConfigError, GangueError, PlcProtocolError
from appliance.base.paths import REPO_ROOT
from appliance.config import ApplianceConfig, config_from_dict, load_config
from drivers.encoder.can import host_time_of
from drivers.plc.base import GraspTarget
from drivers.plc.dbc import TARGET_FRAMES, Decoded, FrameRangeError, GangueDbc, TargetPart, assemble_target, load_dbc
from drivers.plc.register_map import (
    REG_TYPES,
    WIDTH,
    RegisterMap,
    from_registers,
    load_register_map,
    register_map_from_dict,
    to_registers,
)

FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
EXAMPLE = REPO_ROOT / "config" / "appliance.example.yaml"

finite = st.floats(allow_nan=False, allow_infinity=False, allow_subnormal=False)
any_float = st.floats(allow_subnormal=False)
scalars = st.none() | st.booleans() | st.integers() | any_float | st.text(max_size=20)
values = st.recursive(scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
                      max_leaves=12)  # fmt: skip
registers = st.lists(st.integers(0, 0xFFFF), max_size=40)


@pytest.fixture(scope="module")
def rmap() -> RegisterMap:
    return load_register_map()


@pytest.fixture(scope="module")
def dbc() -> GangueDbc:
    return load_dbc()


# ------------------------------------------------------------------------------------------- registers


@FAST
@given(regs=st.lists(st.integers(-(1 << 40), 1 << 40), max_size=3), reg_type=st.sampled_from(REG_TYPES),
       word_order=st.sampled_from(["ABCD", "CDAB"]) | st.text(max_size=4))  # fmt: skip
def test_from_registers_decodes_or_refuses(regs: list[int], reg_type: Any, word_order: Any) -> None:
    try:
        value = from_registers(regs, reg_type, word_order)
    except PlcProtocolError:
        assert len(regs) != WIDTH[reg_type] or word_order not in ("ABCD", "CDAB")
        return
    bits = 16 * WIDTH[reg_type]
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if reg_type.startswith("i") else (0, (1 << bits) - 1)
    assert lo <= value <= hi
    assert from_registers(to_registers(value, reg_type, word_order), reg_type, word_order) == value


@FAST
@given(regs=registers, word_order=st.sampled_from(["ABCD", "CDAB"]))
def test_mailbox_decodes_any_registers_or_refuses(rmap: RegisterMap, regs: list[int], word_order: Any) -> None:
    mb = rmap.mailbox
    for decode, need in ((mb.decode_block, mb.block_length), (mb.decode_slot, mb.stride)):
        try:
            decode(regs, word_order)
        except PlcProtocolError:
            assert len(regs) != need if decode == mb.decode_block else len(regs) < need
        else:
            assert len(regs) == need if decode == mb.decode_block else len(regs) >= need


targets = st.builds(
    GraspTarget,
    target_id=st.just("t"),
    x_mm=st.floats(-3000, 3000, allow_subnormal=False),
    y_mm=st.floats(-3000, 3000, allow_subnormal=False),
    angle_deg=st.floats(-180, 180, allow_subnormal=False),
    length_mm=st.floats(0, 3000, allow_subnormal=False),
    width_mm=st.floats(0, 3000, allow_subnormal=False),
    class_code=st.integers(0, 255),
    encoder_count=st.integers(0, (1 << 32) - 1),
)


@FAST
@given(target=targets, seq=st.integers(-5, 70000), word_order=st.sampled_from(["ABCD", "CDAB"]))
def test_mailbox_round_trip(rmap: RegisterMap, target: GraspTarget, seq: int, word_order: Any) -> None:
    mb = rmap.mailbox
    try:
        block = mb.encode_block(target, seq, word_order)
    except PlcProtocolError:
        return  # a value the map cannot hold (named by field), or a seq outside 1..65535
    got_seq, got = mb.decode_block(block, word_order)
    assert got_seq == seq and got.class_code == target.class_code and got.encoder_count == target.encoder_count
    for name, attr in (("x", "x_mm"), ("y", "y_mm"), ("angle", "angle_deg"), ("length", "length_mm")):
        assert abs(getattr(got, attr) - getattr(target, attr)) <= mb.field(name).scale / 2 + 1e-9


@settings(max_examples=100, deadline=None)
@given(data=values | st.fixed_dictionaries({"version": values, "registers": values, "mailbox": values}))
def test_register_map_from_any_dict_loads_or_refuses(data: Any) -> None:
    try:
        register_map_from_dict(data, file="fuzz.yaml")
    except ConfigError as exc:
        assert exc.file == "fuzz.yaml"


# ------------------------------------------------------------------------------------------- CAN frames


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_any_frame_decodes_or_is_malformed(dbc: GangueDbc, data: st.DataObject) -> None:
    known = sorted(dbc.ids.values())
    frame_id = data.draw(st.sampled_from(known) | st.integers(0, (1 << 29) - 1))
    name = dbc.name_of(frame_id)
    length = dbc.message(name).length if name is not None else 8
    payload = data.draw(st.binary(min_size=length, max_size=length) | st.binary(max_size=64))
    try:
        decoded: Decoded | None = dbc.decode(frame_id, payload)
    except PlcProtocolError:
        assert name is not None, "only a known identifier is decoded at all"
        return
    assert (decoded is None) == (name is None)
    if isinstance(decoded, TargetPart):
        assert all(math.isfinite(v) for v in decoded.values.values())


@FAST
@given(target=targets, seq=st.integers(-5, 70000))
def test_target_frames_round_trip(dbc: GangueDbc, target: GraspTarget, seq: int) -> None:
    try:
        frames = dbc.encode_target(target, seq)
    except FrameRangeError:
        return
    parts = {}
    for name, data in frames:
        part = dbc.decode(dbc.ids[name], data)
        assert isinstance(part, TargetPart) and part.seq == seq
        parts[name] = part
    assert sorted(parts) == sorted(TARGET_FRAMES)
    got = assemble_target(parts)
    assert got.class_code == target.class_code and got.encoder_count == target.encoder_count
    for sig, attr in (("x", "x_mm"), ("y", "y_mm"), ("angle", "angle_deg"), ("width", "width_mm")):
        frame = next(n for n in TARGET_FRAMES if sig in {s.name for s in dbc.message(n).signals})
        step = dbc.message(frame).get_signal_by_name(sig).scale
        assert abs(getattr(got, attr) - getattr(target, attr)) <= step / 2 + 1e-9


@FAST
@given(stamp=any_float, now_mono=finite, now_wall=finite)
def test_frame_timestamp_is_finite_on_the_monotonic_axis(stamp: float, now_mono: float, now_wall: float) -> None:
    t = host_time_of(stamp, now_mono, now_wall)
    assert math.isfinite(t) and t <= now_mono


# --------------------------------------------------------------------------------------- configuration


def _leaves(data: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    if isinstance(data, dict):
        for k, v in data.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(data, list) and data:
        for i, v in enumerate(data):
            yield from _leaves(v, (*path, i))
    yield path


EXAMPLE_DATA = yaml.safe_load(EXAMPLE.read_text(encoding="utf-8"))
PATHS = [p for p in _leaves(EXAMPLE_DATA) if p]


def _replace(data: Any, path: tuple[Any, ...], value: Any) -> None:
    for k in path[:-1]:
        data = data[k]
    data[path[-1]] = value


@settings(max_examples=120, deadline=None)
@given(changes=st.lists(st.tuples(st.sampled_from(PATHS), values), min_size=1, max_size=4))
def test_config_with_any_values_loads_or_refuses(changes: list[tuple[tuple[Any, ...], Any]]) -> None:
    """The example configuration with a few of its keys (at any depth) given arbitrary values."""
    data = copy.deepcopy(EXAMPLE_DATA)
    for path, value in changes:
        with contextlib.suppress(KeyError, IndexError, TypeError):  # an earlier change replaced a parent of it
            _replace(data, path, value)
    try:
        config = config_from_dict(data, file="fuzz.yaml", base_dir=EXAMPLE.parent)
    except ConfigError as exc:
        assert exc.file == "fuzz.yaml" and all(e.message for e in exc.errors)
        return
    assert isinstance(config, ApplianceConfig)


@settings(max_examples=80, deadline=None)
@given(data=values)
def test_config_from_any_document_loads_or_refuses(data: Any) -> None:
    with contextlib.suppress(ConfigError):
        config_from_dict(data, file="fuzz.yaml", base_dir=EXAMPLE.parent)


yaml_bits = st.sampled_from(["a: ", "plc:\n  ", "- ", "[", "]", "{", "}", ", ", "&x ", "*x", "!!python/object ",
                             "!!binary ", ".nan", "1e999", "9" * 5000, "'", '"', "\t", "\n", "---\n", "%YAML 1.1\n",
                             "\x00", "\ufeff", "\ud800"])  # fmt: skip
yaml_texts = st.lists(yaml_bits | st.text(max_size=8), max_size=16).map("".join)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=yaml_texts, raw=st.binary(max_size=64))
def test_config_file_with_any_text_loads_or_refuses(tmp_path: Path, text: str, raw: bytes) -> None:
    path = tmp_path / "appliance.yaml"
    for content in (text.encode("utf-8", "surrogatepass"), raw):
        path.write_bytes(content)
        try:
            load_config(path)
        except GangueError as exc:
            assert isinstance(exc, ConfigError) and exc.file == str(path)
