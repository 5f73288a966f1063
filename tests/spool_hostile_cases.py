"""Hostile recognition input for the spool: each case writes its files into a directory as the recognition
system would drop them, and says where the pair must end in ``failed/`` and the words its reason must hold.

``CASES`` are the kinds the spool's unit tests feed it one poll at a time (tests/test_spool_hostile.py);
``LIVE_CASES`` are further kinds, met by a spool that runs (tests/test_spool_hostile_demo.py drops both
into a running ``gangue demo``): image bombs from 30000 x 30000 up, files that grow while they are read,
symlink loops, sockets and devices, sparse files of gigabytes, a hard link to /etc/passwd, huge polygons,
names with spaces, control characters and bytes that are not UTF-8; ``junk_cases`` makes many at once.
"""

from __future__ import annotations

import json
import os
import socket
import stat
import struct
import threading
import time
import zlib
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from spool_support import H, W, doc


def good_png() -> bytes:
    """A valid recognition image (W x H, blurred noise: features to match)."""
    rng = np.random.default_rng(7)
    image = cv2.GaussianBlur(rng.integers(0, 255, (H, W, 3), dtype=np.uint8), (5, 5), 0)
    return encoded(".png", image)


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


# -- kinds a running spool meets beyond CASES -----------------------------------------------------------

GROW_CHUNK = 32 << 10  # bytes appended per step by a file that grows while it is read
GROW_STEP_S = 0.01  # 3 MB/s: still growing long after the reader took it
GROW_FOR_S = 3.0  # it grows this long once it has left the directory it was made in
GROW_WAIT_S = 600.0  # a growing file never moved gives up after this long


def _the_other_file(root: Path, tid: str, ext: str, png: bytes) -> None:
    """The valid partner of a hostile ``<tid><ext>``: the good document beside an image, the good image
    beside a JSON."""
    if ext == ".png":
        (root / f"{tid}.json").write_text(json.dumps(doc(tid)), encoding="utf-8")
    else:
        (root / f"{tid}.png").write_bytes(png)


def _growing(ext: str, head: bytes, chunk: bytes) -> Callable[[Path, str, bytes], str]:
    """``<tid><ext>`` starts as ``head`` and, once moved from where it was made (dropped into the inbox or
    claimed from it), a thread appends ``chunk`` for GROW_FOR_S: the spool reads a file that is growing.
    The other file of the pair is valid (the good image, or the good document)."""

    def build(root: Path, tid: str, png: bytes) -> str:
        path = root / f"{tid}{ext}"
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        os.write(fd, head)

        def grow() -> None:
            try:
                deadline = time.monotonic() + GROW_WAIT_S
                while os.path.lexists(path) and time.monotonic() < deadline:
                    time.sleep(GROW_STEP_S / 2)
                end = time.monotonic() + GROW_FOR_S
                while time.monotonic() < end:
                    os.write(fd, chunk)
                    time.sleep(GROW_STEP_S)
            finally:
                os.close(fd)

        threading.Thread(target=grow, name=f"grow-{tid}", daemon=True).start()
        _the_other_file(root, tid, ext, png)
        return tid

    return build


def _symlink_loop(ext: str) -> Callable[[Path, str, bytes], str]:
    """``<tid><ext>`` is a symbolic link to itself (open would fail with ELOOP); the other file is valid."""

    def build(root: Path, tid: str, png: bytes) -> str:
        (root / f"{tid}{ext}").symlink_to(f"{tid}{ext}")
        _the_other_file(root, tid, ext, png)
        return tid

    return build


def _sparse(ext: str, size: int) -> Callable[[Path, str, bytes], str]:
    """``<tid><ext>`` of ``size`` bytes that take no disk (a hole); the other file is valid."""

    def build(root: Path, tid: str, png: bytes) -> str:
        with open(root / f"{tid}{ext}", "wb") as f:
            f.truncate(size)
        _the_other_file(root, tid, ext, png)
        return tid

    return build


def _socket_json(root: Path, tid: str, png: bytes) -> str:
    """A Unix socket named ``<tid>.json``, bound through /proc/self/fd (a socket path is at most 107 bytes)."""
    (root / f"{tid}.png").write_bytes(png)
    fd = os.open(root, os.O_RDONLY | os.O_DIRECTORY)
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.bind(f"/proc/self/fd/{fd}/{tid}.json")
    finally:
        os.close(fd)
    return tid


def _device_image(root: Path, tid: str, png: bytes) -> tuple[str, str]:
    """A character device (/dev/null's numbers) named ``<tid>.png``; where mknod is not allowed (not root),
    a symbolic link to /dev/zero."""
    (root / f"{tid}.json").write_text(json.dumps(doc(tid)), encoding="utf-8")
    try:
        os.mknod(root / f"{tid}.png", stat.S_IFCHR | 0o600, os.makedev(1, 3))
    except PermissionError:
        (root / f"{tid}.png").symlink_to("/dev/zero")
        return tid, "bad image {tid}.png: a symbolic link, not a regular file"
    return tid, "bad image {tid}.png: a character device, not a regular file"


def _passwd_link(root: Path, tid: str, png: bytes) -> str:
    """``<tid>.png`` a hard link to /etc/passwd: a regular file, not the recognition system's. Where the link
    is refused (another file system), a hard link to a text file outside the directory."""
    (root / f"{tid}.json").write_text(json.dumps(doc(tid)), encoding="utf-8")
    try:
        os.link("/etc/passwd", root / f"{tid}.png")
    except OSError:
        outside = root.parent / f"{tid}-passwd"
        outside.write_text("root:x:0:0:root:/root:/bin/bash\n", encoding="utf-8")
        os.link(outside, root / f"{tid}.png")
    return tid


def _polygon_json(points: int) -> bytes:
    """The good document's JSON with a target polygon of ``points`` points, compact (6 bytes a point)."""
    head = json.dumps(doc("{tid}", target={"polygon": []}), separators=(",", ":"))
    return head.replace('"polygon":[]', '"polygon":[' + ",".join(["[1,1]"] * points) + "]").encode()


def _huge_polygon(points: int) -> Callable[[Path, str, bytes], tuple[str, str]]:
    """A target polygon of ``points`` points: refused by its point count, or by its bytes when over the cap."""

    def make(root: Path, tid: str, png: bytes) -> tuple[str, str]:
        data = _polygon_json(points).replace(b"{tid}", tid.encode())
        (root / f"{tid}.png").write_bytes(png)
        (root / f"{tid}.json").write_bytes(data)
        if len(data) > 1_000_000:  # spool.max_json_bytes
            return tid, f"malformed JSON in {{tid}}.json: {len(data)} bytes, more than spool.max_json_bytes (1000000)"
        return tid, f"target.polygon has {points} points, more than spool.max_polygon_points (4096)"

    return make


@cache
def _png_bomb() -> bytes:
    return grey1_png(30000, 30000)  # ~110 KB on disk, 900 MP (2.7 GB as BGR) decoded


def _lazy_image(data: Callable[[], bytes]) -> Callable[[Path, str, bytes], str]:
    def build(root: Path, tid: str, png: bytes) -> str:
        return _image_as(data())(root, tid, png)

    return build


def _jpeg_header_only(width: int, height: int) -> bytes:
    """Start-of-image, a baseline frame header of ``width`` x ``height`` (3 components), end-of-image."""
    sof = struct.pack(">BBHBHHB", 0xFF, 0xC0, 17, 8, height, width, 3) + bytes([1, 0x22, 0, 2, 0x11, 1, 3, 0x11, 1])
    return b"\xff\xd8" + sof + b"\xff\xd9"


# Beyond the one bad value of CASES: a wide document whose very last number is the bad one.
WIDE_NOTES = [0.5] * 59_999 + [NAN]
PNG_HEAD = b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", struct.pack(">IIBBBBB", W, H, 8, 2, 0, 0, 0))

LIVE_CASES: dict[str, Case] = {
    # image bombs: valid files whose header gives the size away before a byte is decoded
    "png-bomb-30000": special(
        _lazy_image(_png_bomb), "bad image {tid}.png: 30000x30000 is 900000000 pixels, more than spool.max_image_pixels"
    ),
    "jpeg-header-65000": special(
        _image_as(_jpeg_header_only(65000, 65000)), "bad image {tid}.png: 65000x65000 is 4225000000 pixels"
    ),
    "16-bit-png": special(
        _image_as(encoded(".png", GREY.astype(np.uint16) * 256)), "image must be 8-bit, the header says 16-bit"
    ),
    # files that grow while they are read
    "growing-image": special(
        _growing(".png", PNG_HEAD, bytes(GROW_CHUNK)), "unreadable image {tid}.png: PNG without its IEND chunk"
    ),
    "growing-json": special(
        _growing(".json", b'{"id": "x", "class": "gangue", "pad": "', b"a" * GROW_CHUNK), "malformed JSON in {tid}.json"
    ),
    # what is not a regular file
    "symlink-loop-json": special(
        _symlink_loop(".json"), "malformed JSON in {tid}.json: a symbolic link, not a regular file"
    ),
    "symlink-loop-image": special(_symlink_loop(".png"), "bad image {tid}.png: a symbolic link, not a regular file"),
    "socket-json": special(_socket_json, "malformed JSON in {tid}.json: a socket, not a regular file"),
    "device-image": _device_image,
    "passwd-hardlink-image": special(
        _passwd_link, "unreadable image {tid}.png: not a PNG, JPEG, BMP or TIFF file (it starts 72 6f 6f 74"
    ),
    # sizes from fstat, before a byte is read
    "sparse-json-2gb": special(
        _sparse(".json", 1 << 31),
        "malformed JSON in {tid}.json: 2147483648 bytes, more than spool.max_json_bytes (1000000)",
    ),
    "sparse-image-64gb": special(
        _sparse(".png", 1 << 36), "bad image {tid}.png: 68719476736 bytes, more than spool.max_image_bytes (67108864)"
    ),
    # huge documents
    "polygon-120k-points": _huge_polygon(120_000),
    "polygon-2m-points": _huge_polygon(2_000_000),
    "wide-json-nan-last": value_case("notes[59999] must be a finite number, got nan", notes=WIDE_NOTES),
    # names: refused by the id rule, filed under a safe name, quoted escaped in the reason
    "name-spaces": special(_named("a b c", "a_b_c"), "invalid target id in file name 'a b c.json'"),
    "name-greek": special(_named("κάρβουνο", "________"), "invalid target id in file name 'κάρβουνο.json'"),
    "name-bell": special(_named("\x07bell", "_bell"), "invalid target id in file name '\\x07bell.json'"),
    "name-ansi-escape": special(_named("\x1b[2Jclear", "__2Jclear"), "file name '\\x1b[2Jclear.json'"),
    "name-carriage-return": special(_named("ok\rforged", "ok_forged"), "file name 'ok\\rforged.json'"),
    "name-leading-dash": special(_named("-rf", "-rf"), "invalid target id in file name '-rf.json'"),
    "name-250-bytes": special(_named("b" * 250, "b" * 64), "invalid target id in file name 'bbbbbbbbbbbbbbbbbbbb"),
    "name-not-utf8": special(
        _named(os.fsdecode(b"\xff\xfejunk"), "__junk"), "invalid target id in file name '\\udcff\\udcfejunk.json'"
    ),
}


def _json_only(data: bytes) -> Callable[[Path, str, bytes], str]:
    def build(root: Path, tid: str, png: bytes) -> str:
        (root / f"{tid}.json").write_bytes(data.replace(b"{tid}", tid.encode()))
        return tid

    return build


def junk_cases(count: int, seed: int = 0) -> dict[str, Case]:
    """``count`` junk pairs of four kinds in turn: random bytes as the JSON, a JSON whose image never comes,
    random bytes as the image, the good image cut short at a random length."""
    rng = np.random.default_rng(seed)
    cases: dict[str, Case] = {}
    for n in range(count):
        noise = b"\x00" + rng.integers(0, 256, int(rng.integers(16, 4096)), dtype=np.uint8).tobytes()
        kind = n % 4
        if kind == 0:
            case = words(pair(noise), "malformed JSON in {tid}.json")
        elif kind == 1:
            case = special(_json_only(json.dumps(doc("{tid}")).encode()), "missing image {tid}.png")
        elif kind == 2:
            case = special(_image_as(noise), "unreadable image {tid}.png: not a PNG, JPEG, BMP or TIFF file")
        else:
            keep = float(rng.uniform(0.05, 0.95))
            case = special(_truncated(".png", keep), "unreadable image {tid}.png: PNG without its IEND chunk")
        cases[f"junk-{n:03d}"] = case
    return cases
