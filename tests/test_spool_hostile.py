"""appliance.spool under hostile input: every bad pair ends in failed/ with a reason naming the file and
the field, nothing stays in claimed/, no exception leaves poll(), and the next good pair comes through."""

from __future__ import annotations

import json
import math
import os
import struct
import threading
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from spool_support import CLASSES, WAIT_S, H, W, doc

from appliance.base.errors import RecognitionInputError
from appliance.spool import (
    RecognitionTarget,
    SpoolDirectory,
    SpoolSettings,
    check_recognition,
    read_image_header,
    read_recognition_json,
)


@pytest.fixture(scope="module")
def png() -> bytes:
    rng = np.random.default_rng(7)
    image = cv2.GaussianBlur(rng.integers(0, 255, (H, W, 3), dtype=np.uint8), (5, 5), 0)
    ok, buf = cv2.imencode(".png", image)
    assert ok
    return buf.tobytes()


@pytest.fixture()
def spool(tmp_path: Path) -> SpoolDirectory:
    return SpoolDirectory(SpoolSettings(directory=tmp_path / "spool", image_wait_s=0.0), CLASSES)


def names(directory: Path) -> set[str]:
    return {p.name for p in directory.iterdir()}


def png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def grey1_png(width: int, height: int) -> bytes:
    """A valid 1-bit grey PNG, all black: tiny on disk however large (20000 x 20000: ~ 200 KB)."""
    row = b"\x00" + b"\x00" * ((width + 7) // 8)
    z = zlib.compressobj(9)
    idat = b"".join(z.compress(row) for _ in range(height)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + png_chunk(b"IDAT", idat) + png_chunk(b"IEND", b"")


def encoded(ext: str, image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(ext, image)
    assert ok
    return buf.tobytes()


# A hostile case writes its files into the inbox under ``tid`` and returns (name in failed/, words of the reason).
Case = Callable[[Path, str, bytes], tuple[str, str]]


def pair(json_data: bytes | str | dict[str, Any], image: bytes | None = None) -> Case:
    def make(root: Path, tid: str, png: bytes) -> tuple[str, str]:
        (root / f"{tid}.png").write_bytes(png if image is None else image)
        data = json_data if not isinstance(json_data, dict) else json.dumps(json_data)
        (root / f"{tid}.json").write_bytes(data.encode() if isinstance(data, str) else data)
        return tid, ""

    return make


def words(case: Case, expected: str) -> Case:
    def make(root: Path, tid: str, png: bytes) -> tuple[str, str]:
        return case(root, tid, png)[0], expected

    return make


def value_case(expected: str, **changes: Any) -> Case:
    def make(root: Path, tid: str, png: bytes) -> tuple[str, str]:
        (root / f"{tid}.png").write_bytes(png)
        text = json.dumps(doc(tid, **changes), allow_nan=True)
        (root / f"{tid}.json").write_text(text, encoding="utf-8")
        return tid, expected

    return make


def raw_doc(expected: str, old: str, new: str) -> Case:
    """The good document's JSON text with ``old`` replaced by ``new`` (literals json.dumps never writes)."""

    def make(root: Path, tid: str, png: bytes) -> tuple[str, str]:
        (root / f"{tid}.png").write_bytes(png)
        (root / f"{tid}.json").write_text(json.dumps(doc(tid)).replace(old, new), encoding="utf-8")
        return tid, expected

    return make


def special(build: Callable[[Path, str, bytes], str], expected: str) -> Case:
    def make(root: Path, tid: str, png: bytes) -> tuple[str, str]:
        return build(root, tid, png), expected

    return make


def _fifo_json(root: Path, tid: str, png: bytes) -> str:
    (root / f"{tid}.png").write_bytes(png)
    os.mkfifo(root / f"{tid}.json")
    return tid


def _fifo_image(root: Path, tid: str, png: bytes) -> str:
    os.mkfifo(root / f"{tid}.png")
    (root / f"{tid}.json").write_text(json.dumps(doc(tid)), encoding="utf-8")
    return tid


def _directory_image(root: Path, tid: str, png: bytes) -> str:
    (root / f"{tid}.png").mkdir()
    (root / f"{tid}.png" / "inside").write_bytes(png)
    (root / f"{tid}.json").write_text(json.dumps(doc(tid)), encoding="utf-8")
    return tid


def _directory_json(root: Path, tid: str, png: bytes) -> str:
    (root / f"{tid}.png").write_bytes(png)
    (root / f"{tid}.json").mkdir()
    return tid


def _symlink_image(root: Path, tid: str, png: bytes) -> str:
    (root / f"{tid}.png").symlink_to("/etc/passwd")
    (root / f"{tid}.json").write_text(json.dumps(doc(tid)), encoding="utf-8")
    return tid


def _dangling_image(root: Path, tid: str, png: bytes) -> str:
    (root / f"{tid}.png").symlink_to(root / "nowhere.png")
    (root / f"{tid}.json").write_text(json.dumps(doc(tid)), encoding="utf-8")
    return tid


def _symlink_json(root: Path, tid: str, png: bytes) -> str:
    (root / f"{tid}.png").write_bytes(png)
    outside = root.parent / f"{tid}-outside.json"
    outside.write_text(json.dumps(doc(tid)), encoding="utf-8")
    (root / f"{tid}.json").symlink_to(outside)
    return tid


def _named(file_id: str, failed_as: str) -> Callable[[Path, str, bytes], str]:
    def build(root: Path, tid: str, png: bytes) -> str:
        (root / f"{file_id}.png").write_bytes(png)
        (root / f"{file_id}.json").write_text(json.dumps(doc(file_id)), encoding="utf-8")
        return failed_as

    return build


def _truncated(ext: str, keep: float) -> Callable[[Path, str, bytes], str]:
    def build(root: Path, tid: str, png: bytes) -> str:
        image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        assert image is not None
        data = encoded(ext, image)
        (root / f"{tid}.png").write_bytes(data[: int(len(data) * keep)])
        (root / f"{tid}.json").write_text(json.dumps(doc(tid)), encoding="utf-8")
        return tid

    return build


def _corrupt_idat(root: Path, tid: str, png: bytes) -> str:
    data = bytearray(png)
    start = data.find(b"IDAT") + 4
    data[start : start + 64] = bytes(64)  # the compressed stream is garbage; the CRC no longer matches
    (root / f"{tid}.png").write_bytes(bytes(data))
    (root / f"{tid}.json").write_text(json.dumps(doc(tid)), encoding="utf-8")
    return tid


def _image_as(data: bytes) -> Callable[[Path, str, bytes], str]:
    def build(root: Path, tid: str, png: bytes) -> str:
        (root / f"{tid}.png").write_bytes(data)
        (root / f"{tid}.json").write_text(json.dumps(doc(tid)), encoding="utf-8")
        return tid

    return build


NAN = float("nan")
GREY = np.full((H, W), 90, np.uint8)
# An RLE-compressed 8-bit BMP header of 30000 x 30000 (its pixel data cannot be sized from the header).
HUGE_BMP = b"BM" + struct.pack("<IHHI", 0, 0, 0, 54) + struct.pack("<IiiHHI", 40, 30000, 30000, 1, 8, 1) + bytes(24)
NESTED = "[" * 100_000 + "]" * 100_000

CASES: dict[str, Case] = {
    # JSON files
    "deep-nesting": words(pair('{"id": "x", "extra": ' + NESTED + "}"), "nested 100001 levels deep"),
    "unterminated-string": words(pair('{"a": "' + "[" * 50 + "}"), "malformed JSON in"),
    "5000-digit-integer": words(pair('{"encoder_count": ' + "7" * 5000 + "}"), "an integer of 5000 digits"),
    "negative-long-integer": words(pair('{"x": -' + "1" * 150 + "}"), "an integer of 150 digits"),
    "empty-json": words(pair(b""), "malformed JSON in {tid}.json: the file is empty"),
    "json-not-object": words(pair("[1, 2, 3]"), "bad value in {tid}.json: JSON top level must be an object"),
    "json-string": words(pair('"gangue"'), "top level must be an object, got str"),
    "json-not-utf8": words(pair(b'{"class": "\xff\xfe"}'), "not UTF-8"),
    "json-bom": words(pair("\ufeff" + json.dumps(doc("x"))), "malformed JSON in"),
    "duplicate-key": words(pair('{"class": "gangue", "class": "coal"}'), "duplicate key 'class'"),
    "nested-duplicate-key": words(
        pair('{"target": {"box": [1, 2, 3, 4], "box": [0, 0, 9, 9]}}'), "duplicate key 'box'"
    ),
    "lone-surrogate-class": words(pair('{"class": "\\ud800"}'), "class '\\ud800' is not one of"),
    "fifo-json": special(_fifo_json, "malformed JSON in {tid}.json: a FIFO, not a regular file"),
    "directory-json": special(_directory_json, "a directory, not a regular file"),
    "symlink-json": special(_symlink_json, "malformed JSON in {tid}.json: a symbolic link, not a regular file"),
    # values
    "size-nan": value_case("bad value in {tid}.json: size_mm[0] must be a finite number, got nan", size_mm=[NAN]),
    "size-huge": value_case("size_mm[1] must lie in [0.001, 10000]", size_mm=[100.0, 1e300]),
    "size-zero": value_case("size_mm must lie in", size_mm=0),
    "size-string": value_case("size_mm must be a finite number, got 'big'", size_mm="big"),
    "mm-per-px-nan": value_case("mm_per_px must be a finite number, got nan", mm_per_px=NAN),
    "mm-per-px-bool": value_case("mm_per_px must be a finite number, got True", mm_per_px=True),
    "mm-per-px-negative": value_case("mm_per_px must lie in", mm_per_px=-0.5),
    "position-inf": value_case(
        "belt_position_mm.x must be a finite number, got inf", belt_position_mm=[float("inf"), 0]
    ),
    "position-huge": value_case("belt_position_mm.y must lie in", belt_position_mm={"x": 1.0, "y": 1e12}),
    "position-overflow": raw_doc("belt_position_mm.x must be a finite number, got inf", "812.5", "1e400"),
    "count-big-int": raw_doc("encoder_count must be an integer in [0, 4294967296), got 99999", "123456", "9" * 99),
    "position-big-int": value_case(
        "belt_position_mm.x is an integer outside the 64-bit range", belt_position_mm=[2**70, 0]
    ),
    "count-nan": value_case("encoder_count must be an integer in [0, 4294967296), got nan", encoder_count=NAN),
    "box-nan": value_case("target.box[2] must be a finite number", target={"box": [1, 2, NAN, 4]}),
    "polygon-inf": value_case(
        "target.polygon[1][0] must be a finite number", target={"polygon": [[0, 0], [float("-inf"), 5], [9, 9]]}
    ),
    "polygon-huge": value_case(
        "target.polygon has 5000 points, more than spool.max_polygon_points (4096)", target={"polygon": [[1, 1]] * 5000}
    ),
    "extra-nan-deep": value_case("notes.scores[1] must be a finite number, got nan", notes={"scores": [1.0, NAN]}),
    "extra-key-odd": value_case("['a b\\n'] must be a finite number", **{"a b\n": float("inf")}),
    "extra-big-int": value_case("seq is an integer outside the 64-bit range", seq=2**64),
    "id-not-string": value_case("id 42 does not match the file name", id=42),
    "id-list": value_case("id ['hostile'] does not match", id=["hostile"]),
    # file names
    "trailing-newline-id": special(_named("t1\n", "t1_"), "invalid target id in file name 't1\\n.json'"),
    "unicode-id": special(_named("tést", "t_st"), "invalid target id in file name 'tést.json'"),
    "long-id": special(_named("a" * 65, "a" * 64), "invalid target id"),
    # image files
    "directory-image": special(_directory_image, "bad image {tid}.png: a directory, not a regular file"),
    "fifo-image": special(_fifo_image, "bad image {tid}.png: a FIFO, not a regular file"),
    "symlink-image": special(_symlink_image, "bad image {tid}.png: a symbolic link, not a regular file"),
    "dangling-symlink-image": special(_dangling_image, "a symbolic link, not a regular file"),
    "empty-image": special(_image_as(b""), "bad image {tid}.png: the file is empty"),
    "huge-png": special(
        _image_as(grey1_png(20000, 20000)), "20000x20000 is 400000000 pixels, more than spool.max_image_pixels"
    ),
    "huge-bmp-header": special(_image_as(HUGE_BMP), "30000x30000 is 900000000 pixels"),
    "tiny-png": special(_image_as(encoded(".png", np.zeros((8, 300), np.uint8))), "image too small: 300x8"),
    "truncated-png": special(_truncated(".png", 0.6), "PNG without its IEND chunk"),
    "truncated-jpeg": special(_truncated(".jpg", 0.6), "JPEG without its end-of-image marker"),
    "corrupt-png-data": special(_corrupt_idat, "unreadable image {tid}.png: the PNG data does not decode"),
    "png-header-only": special(_image_as(b"\x89PNG\r\n\x1a\n\x00\x00"), "the header is cut short"),
    "webp": special(_image_as(encoded(".webp", np.full((H, W, 3), 9, np.uint8))), "not a PNG, JPEG, BMP or TIFF file"),
    "text-as-image": special(_image_as(b"hello, not an image at all"), "unreadable image {tid}.png: not a PNG"),
    "16-bit-tiff": special(_image_as(encoded(".tiff", GREY.astype(np.uint16) * 256)), "8-bit, the header says 16-bit"),
    "box-outside-header-size": special(
        _image_as(encoded(".jpg", np.full((100, 120, 3), 50, np.uint8))), "outside the 120x100 recognition image"
    ),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_hostile_pair_fails_with_a_reason_and_the_next_good_pair_comes_through(
    spool: SpoolDirectory, png: bytes, case: str
) -> None:
    root = spool.root
    tid = "hostile"
    failed_as, expected = CASES[case](root, tid, png)
    expected = expected.replace("{tid}", tid)
    for good in ("good-a", "zz-good"):
        (root / f"{good}.png").write_bytes(png)
        (root / f"{good}.json").write_text(json.dumps(doc(good)), encoding="utf-8")

    t0 = time.monotonic()
    targets, failures = spool.poll(now=0.0, wait_s=WAIT_S)
    assert time.monotonic() - t0 < WAIT_S  # never blocks (a FIFO) and never waits on the reader in vain

    assert sorted(t.target_id for t in targets) == ["good-a", "zz-good"]
    assert len(failures) == 1, failures
    reason = (root / "failed" / f"{failed_as}.reason").read_text(encoding="utf-8")
    assert expected in reason, reason
    assert expected in failures[0].reason
    assert "\n" not in failures[0].reason  # one line: a reason can never forge a log line
    assert not (names(root) - {"claimed", "done", "failed"})  # the inbox is empty
    for t in targets:
        spool.finish(t.target_id, ok=True)
    assert names(root / "claimed") == set()
    assert names(root / "done") == {"good-a.png", "good-a.json", "zz-good.png", "zz-good.json"}
    # The hostile files are kept, as they were, next to their reason.
    assert f"{failed_as}.json" in names(root / "failed")


def test_poll_raises_nothing_whatever_the_inbox_holds(spool: SpoolDirectory, png: bytes) -> None:
    """All the hostile cases at once, under distinct ids, with good pairs between them."""
    root = spool.root
    expected: dict[str, str] = {}
    for n, (case, make) in enumerate(CASES.items()):
        if case in {"trailing-newline-id", "unicode-id", "long-id"}:
            continue  # fixed file names
        tid = f"h{n:03d}"
        expected[tid] = make(root, tid, png)[1].replace("{tid}", tid)
        good = f"h{n:03d}-good"
        (root / f"{good}.png").write_bytes(png)
        (root / f"{good}.json").write_text(json.dumps(doc(good)), encoding="utf-8")
    located: list[RecognitionTarget] = []
    refused: dict[str, str] = {}
    for _ in range(200):
        targets, failures = spool.poll(wait_s=WAIT_S)
        located += targets
        refused.update((f.target_id, f.reason) for f in failures)
        for t in targets:
            spool.finish(t.target_id, ok=True)
        if not targets and not failures:
            break
    assert sorted(t.target_id for t in located) == sorted(f"{tid}-good" for tid in expected)
    assert set(refused) == set(expected)
    for tid, words_ in expected.items():
        assert words_ in refused[tid]
    assert names(root / "claimed") == set()
    assert not (names(root) - {"claimed", "done", "failed"})


def test_a_huge_png_is_refused_from_its_header_without_decoding(spool: SpoolDirectory, png: bytes) -> None:
    """20000 x 20000 decodes to 400 MB; the header check refuses it in far less time than a decode."""
    root = spool.root
    huge = grey1_png(20000, 20000)
    assert len(huge) < 1_000_000
    (root / "huge.png").write_bytes(huge)
    (root / "huge.json").write_text(json.dumps(doc("huge")), encoding="utf-8")
    t0 = time.monotonic()
    targets, failures = spool.poll(wait_s=WAIT_S)
    elapsed = time.monotonic() - t0
    assert targets == [] and [f.target_id for f in failures] == ["huge"]
    assert elapsed < 1.0, elapsed  # decoding it takes seconds


def test_decoding_runs_on_the_reader_thread_not_the_pollers(tmp_path: Path) -> None:
    """A large (allowed) image: poll() claims it and returns at once; the target comes with a later poll."""
    spool = SpoolDirectory(SpoolSettings(directory=tmp_path / "spool", max_image_pixels=40_000_000), CLASSES)
    rng = np.random.default_rng(1)
    big = rng.integers(0, 255, (3000, 4000, 3), dtype=np.uint8)  # noise: 36 MB of PNG to inflate
    (spool.root / "big.png").write_bytes(encoded(".png", big))
    (spool.root / "big.json").write_text(json.dumps(doc("big")), encoding="utf-8")

    assert spool.poll() == ([], [])
    assert names(spool.root / "claimed") == {"big.png", "big.json"}
    assert "gangue-spool-reader" in {t.name for t in threading.enumerate()}
    targets: list[RecognitionTarget] = []
    deadline = time.monotonic() + 30
    while not targets and time.monotonic() < deadline:
        targets, failures = spool.poll()
        assert failures == []
        time.sleep(0.01)
    (t,) = targets
    assert t.image.shape == (3000, 4000, 3)
    np.testing.assert_array_equal(t.image, big)


def test_a_backlog_is_claimed_a_few_pairs_per_poll(tmp_path: Path, png: bytes) -> None:
    settings = SpoolSettings(directory=tmp_path / "spool", max_claims_per_poll=8)
    spool = SpoolDirectory(settings, CLASSES)
    for n in range(100):
        (spool.root / f"b{n:03d}.png").write_bytes(png)
        (spool.root / f"b{n:03d}.json").write_text(json.dumps(doc(f"b{n:03d}")), encoding="utf-8")
    seen: list[str] = []
    polls = 0
    while len(seen) < 100:
        targets, failures = spool.poll(wait_s=WAIT_S)
        assert failures == [] and 0 < len(targets) <= 8
        assert len(names(spool.root / "claimed")) <= 2 * 8
        seen += [t.target_id for t in targets]
        for t in targets:
            spool.finish(t.target_id, ok=True)
        polls += 1
    assert seen == [f"b{n:03d}" for n in range(100)]  # in order
    assert polls == 13


def test_json_of_the_cap_size_and_depth_is_accepted(tmp_path: Path, png: bytes) -> None:
    settings = SpoolSettings(directory=tmp_path / "spool", max_json_bytes=4096, max_json_depth=6)
    spool = SpoolDirectory(settings, CLASSES)
    deep = doc("ok", notes={"a": [[{"b": [1]}]]})  # 6 levels: object, notes, a, [, {, b
    text = json.dumps(deep)
    text += " " * (4096 - len(text))
    (spool.root / "ok.png").write_bytes(png)
    (spool.root / "ok.json").write_text(text, encoding="utf-8")
    too_deep = doc("deep", notes={"a": [[{"b": [[1]]}]]})
    (spool.root / "deep.png").write_bytes(png)
    (spool.root / "deep.json").write_text(json.dumps(too_deep), encoding="utf-8")
    (spool.root / "big.png").write_bytes(png)
    (spool.root / "big.json").write_text(text + " ", encoding="utf-8")
    targets, failures = spool.poll(wait_s=WAIT_S)
    assert [t.target_id for t in targets] == ["ok"]
    assert {f.target_id: f.reason for f in failures} == {
        "big": "malformed JSON in big.json: 4097 bytes, more than spool.max_json_bytes (4096)",
        "deep": "malformed JSON in deep.json: nested 7 levels deep, more than spool.max_json_depth (6)",
    }


@pytest.mark.parametrize("ext", [".png", ".jpg", ".bmp", ".tiff"])
def test_every_supported_format_is_read(spool: SpoolDirectory, ext: str) -> None:
    rng = np.random.default_rng(3)
    image = cv2.GaussianBlur(rng.integers(0, 255, (H, W, 3), dtype=np.uint8), (9, 9), 0)
    (spool.root / "f.png").write_bytes(encoded(ext, image))  # the protocol's name; the content decides
    (spool.root / "f.json").write_text(json.dumps(doc("f")), encoding="utf-8")
    (t,), failures = spool.poll(wait_s=WAIT_S)
    assert failures == []
    assert t.image.shape == (H, W, 3)
    if ext != ".jpg":
        np.testing.assert_array_equal(t.image, image)


def test_good_values_pass_into_the_target(spool: SpoolDirectory, png: bytes) -> None:
    d = doc("v", mm_per_px=0.8, size_mm=[160.0, 110.0], notes={"score": 0.93, "seq": 2**63 - 1})
    (spool.root / "v.png").write_bytes(png)
    (spool.root / "v.json").write_text(json.dumps(d), encoding="utf-8")
    (t,), failures = spool.poll(wait_s=WAIT_S)
    assert failures == []
    assert t.extra == {"mm_per_px": 0.8, "size_mm": [160.0, 110.0], "notes": {"score": 0.93, "seq": 2**63 - 1}}


# -- properties: the JSON reader and the header reader raise nothing but the project's own error --------

JSON_SCALARS = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**80), max_value=2**80)
    # No subnormals: ONNX Runtime, loaded by other tests of the same process, sets flush-to-zero for the process.
    | st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=False)
    | st.text(max_size=12)
)
JSON_VALUES = st.recursive(
    JSON_SCALARS,
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5),
    max_leaves=30,
)
JSON_SYMBOLS = st.text(alphabet='[]{}",:0123456789.eE+-\\ utrfalsNIinyd\u00e9\ud800', max_size=400)
PROPERTY = settings(max_examples=300, deadline=None)


def _only_own_errors(call: Callable[[], Any]) -> Any:
    try:
        return call()
    except RecognitionInputError as exc:
        assert exc.message and "\n" not in exc.message
        return None


@PROPERTY
@given(st.binary(max_size=2000))
def test_json_reader_on_any_bytes(data: bytes) -> None:
    _only_own_errors(lambda: read_recognition_json("p", "p.json", data, 16))


@PROPERTY
@given(JSON_SYMBOLS)
def test_json_reader_on_json_like_text(text: str) -> None:
    data = text.encode("utf-8", errors="surrogatepass")
    _only_own_errors(lambda: read_recognition_json("p", "p.json", data, 16))


def _all_numbers_finite(value: Any) -> bool:
    if isinstance(value, dict):
        return all(_all_numbers_finite(v) for v in value.values())
    if isinstance(value, list):
        return all(_all_numbers_finite(v) for v in value)
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, int) and not isinstance(value, bool):
        return -(2**63) <= value < 2**63
    return True


def _check_accepted(fields: dict[str, Any] | None) -> None:
    if fields is None:
        return
    assert 0 <= fields["encoder_count"] < 2**32
    assert all(math.isfinite(v) for v in fields["belt_xy_mm"])
    polygon = fields["polygon"]
    assert np.isfinite(polygon).all() and len(polygon) >= 3
    assert (polygon >= -2).all() and (polygon[:, 0] <= W + 2).all() and (polygon[:, 1] <= H + 2).all()
    assert _all_numbers_finite(dict(fields["extra"]))


@PROPERTY
@given(JSON_VALUES)
def test_document_check_on_any_json_value(value: Any) -> None:
    data = json.dumps(value, allow_nan=True).encode()

    def read() -> dict[str, Any]:
        parsed = read_recognition_json("p", "p.json", data, 16)
        return check_recognition(parsed, "p", (W, H), CLASSES)

    _check_accepted(_only_own_errors(read))


VALID = doc("p", mm_per_px=0.8)


def _changed(key: str, value: Any) -> dict[str, Any]:
    """The valid document with one field set to ``value`` (``target.box``: inside target), or dropped (None)."""
    out = json.loads(json.dumps(VALID))
    node, name = (out["target"], key.split(".")[1]) if key.startswith("target.") else (out, key)
    if value is None:
        node.pop(name, None)
    else:
        node[name] = value
    return out


ONE_FIELD_CHANGED = st.builds(
    _changed,
    st.sampled_from([*VALID, "target.box", "target.polygon", "notes"]),
    st.none()
    | JSON_VALUES
    | st.lists(st.floats(-10, 500, allow_subnormal=False), min_size=1, max_size=4)
    | st.floats(-10, 500, allow_subnormal=False),
)


@PROPERTY
@given(ONE_FIELD_CHANGED)
def test_document_check_on_a_document_with_any_field_changed(document: dict[str, Any]) -> None:
    data = json.dumps(document, allow_nan=True).encode()

    def read() -> dict[str, Any]:
        parsed = read_recognition_json("p", "p.json", data, 16)
        return check_recognition(parsed, "p", (W, H), CLASSES)

    _check_accepted(_only_own_errors(read))


SIGNATURES = st.sampled_from([b"", b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff", b"BM", b"II*\x00", b"MM\x00*"])


@PROPERTY
@given(SIGNATURES, st.binary(max_size=300))
def test_image_header_reader_on_any_bytes(signature: bytes, rest: bytes) -> None:
    header = _only_own_errors(lambda: read_image_header("p", "p.png", signature + rest))
    if header is not None:
        assert header.width > 0 and header.height > 0
