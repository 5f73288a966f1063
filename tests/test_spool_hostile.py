"""appliance.spool under hostile input: every bad pair ends in failed/ with a reason naming the file and
the field, nothing stays in claimed/, no exception leaves poll(), and the next good pair comes through."""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from spool_hostile_cases import CASES, LIVE_CASES, encoded, good_png, grey1_png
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
    return good_png()


@pytest.fixture()
def spool(tmp_path: Path) -> SpoolDirectory:
    return SpoolDirectory(SpoolSettings(directory=tmp_path / "spool", image_wait_s=0.0), CLASSES)


def names(directory: Path) -> set[str]:
    return {p.name for p in directory.iterdir()}


EVERY_CASE = {**CASES, **LIVE_CASES}


@pytest.mark.parametrize("case", list(EVERY_CASE), ids=list(EVERY_CASE))
def test_hostile_pair_fails_with_a_reason_and_the_next_good_pair_comes_through(
    spool: SpoolDirectory, png: bytes, case: str
) -> None:
    root = spool.root
    tid = "hostile"
    failed_as, expected = EVERY_CASE[case](root, tid, png)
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
