"""appliance.spool: the recognition spool protocol with real PNG and JSON files on disk."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import skimage.data
from spool_support import CLASSES, WAIT_S, H, W, doc

from appliance.spool import RecognitionTarget, SpoolDirectory, SpoolSettings


@pytest.fixture(scope="module")
def photo() -> np.ndarray:
    """A real photo crop, BGR, 455x360 (the recognition image size)."""
    rgb = skimage.data.astronaut()[40 : 40 + H, 30 : 30 + W]
    return np.ascontiguousarray(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


@pytest.fixture()
def spool(tmp_path: Path) -> SpoolDirectory:
    return SpoolDirectory(SpoolSettings(directory=tmp_path / "spool", image_wait_s=2.0), CLASSES)


def drop(root: Path, tid: str, image: np.ndarray | None, document: Any, *, raw_json: str | None = None) -> None:
    """What the recognition system does: the image first, then the JSON (the commit marker)."""
    if image is not None:
        assert cv2.imwrite(str(root / f"{tid}.png"), image)
    text = raw_json if raw_json is not None else json.dumps(document)
    (root / f"{tid}.json").write_text(text, encoding="utf-8")


def names(directory: Path) -> set[str]:
    return {p.name for p in directory.iterdir() if p.is_file()}


def data_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix in {".png", ".json"})


def reason_text(root: Path, tid: str) -> str:
    return (root / "failed" / f"{tid}.reason").read_text(encoding="utf-8")


# -- the good path -----------------------------------------------------------------------------


def test_good_pair_is_claimed_parsed_and_finished(spool: SpoolDirectory, photo: np.ndarray) -> None:
    root = spool.root
    assert names(root) == set()
    assert {p.name for p in root.iterdir()} == {"claimed", "done", "failed"}
    drop(root, "t-001", photo, doc("t-001"))

    targets, failures = spool.poll(now=10.0, wait_s=WAIT_S)

    assert failures == []
    assert len(targets) == 1
    t = targets[0]
    assert isinstance(t, RecognitionTarget)
    assert t.target_id == "t-001"
    assert t.class_name == "gangue" and t.class_code == 1
    assert t.encoder_count == 123456
    assert t.belt_xy_mm == (812.5, -40.25)
    assert t.claimed_at == 10.0
    np.testing.assert_array_equal(t.polygon, [[100, 80], [300, 80], [300, 240], [100, 240]])
    assert t.polygon.dtype == np.float32
    assert t.image.shape == (H, W, 3) and t.image.dtype == np.uint8
    np.testing.assert_array_equal(t.image, photo)  # PNG is lossless, BGR order kept
    assert t.extra == {"size_mm": 180}
    assert names(root) == set()
    assert names(root / "claimed") == {"t-001.png", "t-001.json"}

    spool.finish("t-001", ok=True)
    assert names(root / "claimed") == set()
    assert names(root / "done") == {"t-001.png", "t-001.json"}
    assert names(root / "failed") == set()
    assert json.loads((root / "done" / "t-001.json").read_text())["id"] == "t-001"


def test_polygon_target_and_mapping_position(spool: SpoolDirectory, photo: np.ndarray) -> None:
    poly = [[50, 60], [400, 40], [420, 330], [30, 300], [20, 150]]
    d = doc("p7", **{"class": "coal", "belt_position_mm": {"x": 1.5, "y": 2}, "target": {"polygon": poly}})
    drop(spool.root, "p7", photo, d)
    targets, failures = spool.poll(now=0.0, wait_s=WAIT_S)
    assert failures == []
    (t,) = targets
    assert t.class_name == "coal" and t.class_code == 2
    assert t.belt_xy_mm == (1.5, 2.0)
    np.testing.assert_array_equal(t.polygon, np.array(poly, np.float32))


def test_id_is_optional_and_box_may_touch_the_image_border(spool: SpoolDirectory, photo: np.ndarray) -> None:
    d = doc("edge")
    del d["id"]
    d["target"] = {"box": [0, 0, W, H]}
    drop(spool.root, "edge", photo, d)
    (t,), failures = spool.poll(now=0.0, wait_s=WAIT_S)
    assert failures == []
    assert t.polygon.max(axis=0).tolist() == [W, H]


def test_encoder_count_range_limits_are_inclusive_exclusive(spool: SpoolDirectory, photo: np.ndarray) -> None:
    drop(spool.root, "lo", photo, doc("lo", encoder_count=0))
    drop(spool.root, "hi", photo, doc("hi", encoder_count=2**32 - 1))
    targets, failures = spool.poll(now=0.0, wait_s=WAIT_S)
    assert failures == []
    assert sorted(t.encoder_count for t in targets) == [0, 2**32 - 1]


def test_grayscale_png_is_accepted_as_bgr(spool: SpoolDirectory, photo: np.ndarray) -> None:
    gray = cv2.cvtColor(photo, cv2.COLOR_BGR2GRAY)
    drop(spool.root, "gray", gray, doc("gray"))
    (t,), failures = spool.poll(now=0.0, wait_s=WAIT_S)
    assert failures == []
    assert t.image.shape == (H, W, 3)
    for c in range(3):
        np.testing.assert_array_equal(t.image[:, :, c], gray)


def test_bgra_png_is_accepted_as_bgr(spool: SpoolDirectory, photo: np.ndarray) -> None:
    bgra = cv2.cvtColor(photo, cv2.COLOR_BGR2BGRA)
    drop(spool.root, "alpha", bgra, doc("alpha"))
    (t,), failures = spool.poll(now=0.0, wait_s=WAIT_S)
    assert failures == []
    np.testing.assert_array_equal(t.image, photo)


# -- malformed input ends in failed/ with a reason; the good pairs still come through ------------

BAD_CASES: list[tuple[str, dict[str, Any] | None, str | None, str]] = [
    # (case id, JSON document or None, raw JSON text or None, words the reason must contain)
    ("malformed", None, '{"id": "malformed", "class": ', "malformed JSON"),
    ("not-object", None, "[1, 2, 3]", "top level must be an object"),
    ("wrong-id", doc("someone-else"), None, "does not match the file name"),
    ("unknown-class", doc("x", **{"class": "granite"}), None, "'granite' is not one of coal, gangue"),
    ("no-class", {k: v for k, v in doc("x").items() if k != "class"}, None, "class None"),
    ("count-too-big", doc("x", encoder_count=2**32), None, "encoder_count must be an integer in [0, 4294967296)"),
    ("count-negative", doc("x", encoder_count=-1), None, "encoder_count must be an integer"),
    ("count-float", doc("x", encoder_count=12.0), None, "got 12.0"),
    ("count-bool", doc("x", encoder_count=True), None, "got True"),
    ("count-string", doc("x", encoder_count="77"), None, "got '77'"),
    ("position-short", doc("x", belt_position_mm=[1.0]), None, "belt_position_mm must be [x, y]"),
    ("position-nan", doc("x", belt_position_mm=[1.0, "nan"]), None, "belt_position_mm.y must be a finite number"),
    ("box-outside", doc("x", target={"box": [400, 300, 500, 380]}), None, "outside the 455x360 recognition image"),
    ("box-inverted", doc("x", target={"box": [300, 80, 100, 240]}), None, "empty or inverted"),
    ("box-three", doc("x", target={"box": [1, 2, 3]}), None, "target.box must be [x0, y0, x1, y1]"),
    ("polygon-two", doc("x", target={"polygon": [[0, 0], [10, 10]]}), None, "at least 3 [x, y] points"),
    ("polygon-flat", doc("x", target={"polygon": [[0, 0], [100, 0], [200, 0]]}), None, "area"),
    ("no-target", doc("x", target={"centre": [1, 2]}), None, "'box'"),
]


@pytest.mark.parametrize(("tid", "document", "raw", "words"), BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_bad_document_fails_and_the_good_pair_still_comes_through(
    spool: SpoolDirectory, photo: np.ndarray, tid: str, document: dict[str, Any] | None, raw: str | None, words: str
) -> None:
    root = spool.root
    if document is not None and document.get("id") == "x":
        document = {**document, "id": tid}
    drop(root, "aaa-good", photo, doc("aaa-good"))
    drop(root, tid, photo, document, raw_json=raw)
    drop(root, "zzz-good", photo, doc("zzz-good"))
    before = len(data_files(root))

    targets, failures = spool.poll(now=0.0, wait_s=WAIT_S)

    assert [t.target_id for t in targets] == ["aaa-good", "zzz-good"]
    assert [(f.target_id, words in f.reason) for f in failures] == [(tid, True)], failures
    assert names(root / "failed") == {f"{tid}.png", f"{tid}.json", f"{tid}.reason"}
    reason = reason_text(root, tid)
    assert words in reason
    assert "failed at" in reason
    assert names(root / "claimed") == {"aaa-good.png", "aaa-good.json", "zzz-good.png", "zzz-good.json"}
    assert names(root) == set()
    assert len(data_files(root)) == before  # nothing deleted


def test_oversized_json_fails(tmp_path: Path, photo: np.ndarray) -> None:
    spool = SpoolDirectory(SpoolSettings(directory=tmp_path / "s", max_json_bytes=256), CLASSES)
    drop(spool.root, "big", photo, doc("big", note="x" * 400))
    drop(spool.root, "small", photo, doc("small"))
    targets, failures = spool.poll(now=0.0, wait_s=WAIT_S)
    assert [t.target_id for t in targets] == ["small"]
    assert [f.target_id for f in failures] == ["big"]
    assert "562 bytes, more than spool.max_json_bytes (256)" in reason_text(spool.root, "big")


def test_corrupt_png_fails(spool: SpoolDirectory, photo: np.ndarray) -> None:
    root = spool.root
    ok, buf = cv2.imencode(".png", photo)
    assert ok
    data = bytearray(buf.tobytes())
    data[8:40] = b"\x00" * 32  # destroy the IHDR chunk
    (root / "broken.png").write_bytes(bytes(data[:2000]))
    (root / "broken.json").write_text(json.dumps(doc("broken")), encoding="utf-8")
    drop(root, "fine", photo, doc("fine"))
    targets, failures = spool.poll(now=0.0, wait_s=WAIT_S)
    assert [t.target_id for t in targets] == ["fine"]
    assert [f.target_id for f in failures] == ["broken"]
    assert "unreadable image broken.png" in reason_text(root, "broken")
    assert (root / "failed" / "broken.png").read_bytes() == bytes(data[:2000])


def test_text_file_named_png_fails(spool: SpoolDirectory) -> None:
    (spool.root / "txt.png").write_text("this is not an image", encoding="utf-8")
    (spool.root / "txt.json").write_text(json.dumps(doc("txt")), encoding="utf-8")
    targets, failures = spool.poll(now=0.0, wait_s=WAIT_S)
    assert targets == []
    assert "unreadable image" in failures[0].reason


def test_16_bit_png_fails(spool: SpoolDirectory, photo: np.ndarray) -> None:
    drop(spool.root, "deep", photo.astype(np.uint16) * 256, doc("deep"))
    targets, failures = spool.poll(now=0.0, wait_s=WAIT_S)
    assert targets == []
    assert [f.target_id for f in failures] == ["deep"]
    assert "8-bit" in reason_text(spool.root, "deep")


def test_invalid_id_in_file_name_fails_under_a_safe_name(spool: SpoolDirectory, photo: np.ndarray) -> None:
    drop(spool.root, "bad id!", photo, doc("bad id!"))
    targets, failures = spool.poll(now=0.0, wait_s=WAIT_S)
    assert targets == []
    assert [f.target_id for f in failures] == ["bad id!"]
    assert names(spool.root / "failed") == {"bad_id_.png", "bad_id_.json", "bad_id_.reason"}
    assert "invalid target id" in reason_text(spool.root, "bad_id_")


def test_json_whose_image_never_appears(spool: SpoolDirectory, photo: np.ndarray) -> None:
    root = spool.root
    (root / "orphan.json").write_text(json.dumps(doc("orphan")), encoding="utf-8")
    drop(root, "good-1", photo, doc("good-1"))

    targets, failures = spool.poll(now=100.0, wait_s=WAIT_S)  # first seen
    assert [t.target_id for t in targets] == ["good-1"] and failures == []
    assert names(root) == {"orphan.json"}

    targets, failures = spool.poll(now=101.9, wait_s=WAIT_S)  # still within image_wait_s
    assert targets == [] and failures == []
    assert names(root) == {"orphan.json"}

    drop(root, "good-2", photo, doc("good-2"))
    targets, failures = spool.poll(now=102.1, wait_s=WAIT_S)
    assert [t.target_id for t in targets] == ["good-2"]
    assert [(f.target_id, f.reason) for f in failures] == [("orphan", "missing image orphan.png")]
    assert names(root / "failed") == {"orphan.json", "orphan.reason"}
    assert reason_text(root, "orphan").startswith("missing image orphan.png\n")
    assert names(root) == set()


def test_image_that_arrives_late_but_in_time_is_claimed(spool: SpoolDirectory, photo: np.ndarray) -> None:
    root = spool.root
    (root / "late.json").write_text(json.dumps(doc("late")), encoding="utf-8")
    assert spool.poll(now=5.0, wait_s=WAIT_S) == ([], [])
    assert cv2.imwrite(str(root / "late.png"), photo)
    targets, failures = spool.poll(now=6.5, wait_s=WAIT_S)
    assert [t.target_id for t in targets] == ["late"] and failures == []
    # The wait clock of an id starts afresh after it was claimed.
    spool.finish("late", ok=True)
    (root / "late.json").write_text(json.dumps(doc("late")), encoding="utf-8")
    assert spool.poll(now=50.0, wait_s=WAIT_S) == ([], [])
    assert names(root) == {"late.json"}


def test_image_without_json_waits_untouched_within_orphan_after_s(spool: SpoolDirectory, photo: np.ndarray) -> None:
    assert cv2.imwrite(str(spool.root / "pending.png"), photo)
    assert spool.poll(now=0.0, wait_s=WAIT_S) == ([], [])
    assert spool.poll(now=spool.settings.orphan_after_s - 0.1, wait_s=WAIT_S) == ([], [])
    assert names(spool.root) == {"pending.png"}


def test_temporary_files_are_ignored(spool: SpoolDirectory, photo: np.ndarray) -> None:
    root = spool.root
    (root / ".x.json.tmp").write_text(json.dumps(doc("x")), encoding="utf-8")
    assert cv2.imwrite(str(root / ".x.png.tmp.png"), photo)
    (root / ".hidden.json").write_text(json.dumps(doc("hidden")), encoding="utf-8")
    (root / "y.json.tmp").write_text("{", encoding="utf-8")
    before = names(root)
    for now in (0.0, 10.0, spool.settings.orphan_after_s - 0.1):  # what stays longer: test_spool_strays.py
        assert spool.poll(now=now, wait_s=WAIT_S) == ([], [])
    assert names(root) == before
    for sub in ("claimed", "done", "failed"):
        assert names(root / sub) == set()


# -- nothing is deleted, nothing is overwritten, crashes are recovered ---------------------------


def test_nothing_is_ever_deleted(spool: SpoolDirectory, photo: np.ndarray) -> None:
    root = spool.root
    drop(root, "a", photo, doc("a"))
    drop(root, "b", photo, doc("b", encoder_count=-5))
    drop(root, "c", photo, doc("c"))
    (root / "d.json").write_text(json.dumps(doc("d")), encoding="utf-8")  # image never comes
    drop(root, "e", photo, None, raw_json="not json")
    count = len(data_files(root))
    assert count == 9

    targets, _ = spool.poll(now=0.0, wait_s=WAIT_S)
    assert len(data_files(root)) == count
    spool.finish(targets[0].target_id, ok=True)
    spool.finish(targets[1].target_id, ok=False, reason="not found: few_inliers (inliers 3)")
    spool.poll(now=10.0, wait_s=WAIT_S)
    assert len(data_files(root)) == count
    assert names(root) == set()
    assert names(root / "claimed") == set()
    assert names(root / "done") == {"a.png", "a.json"}
    assert names(root / "failed") == {
        *(f"{t}.{ext}" for t in ("b", "c", "e") for ext in ("png", "json", "reason")),
        "d.json",
        "d.reason",
    }
    assert reason_text(root, "c").startswith("not found: few_inliers (inliers 3)\n")


def test_second_outcome_of_the_same_id_gets_a_suffix(spool: SpoolDirectory, photo: np.ndarray) -> None:
    root = spool.root
    for n, reason in enumerate(("first try", "second try", "third try")):
        drop(root, "rock", photo, doc("rock", encoder_count=1000 + n))
        (t,), _ = spool.poll(now=float(n), wait_s=WAIT_S)
        assert t.encoder_count == 1000 + n
        spool.finish("rock", ok=False, reason=reason)
    failed = root / "failed"
    assert names(failed) == {f"rock{s}.{e}" for s in ("", ".1", ".2") for e in ("png", "json", "reason")}
    for suffix, n, reason in (("", 0, "first try"), (".1", 1, "second try"), (".2", 2, "third try")):
        assert json.loads((failed / f"rock{suffix}.json").read_text())["encoder_count"] == 1000 + n
        assert (failed / f"rock{suffix}.reason").read_text().startswith(reason + "\n")

    for n in range(2):
        drop(root, "rock", photo, doc("rock", encoder_count=2000 + n))
        spool.poll(now=10.0 + n, wait_s=WAIT_S)
        spool.finish("rock", ok=True)
    assert names(root / "done") == {"rock.png", "rock.json", "rock.1.png", "rock.1.json"}
    assert json.loads((root / "done" / "rock.json").read_text())["encoder_count"] == 2000
    assert json.loads((root / "done" / "rock.1.json").read_text())["encoder_count"] == 2001


def test_second_orphan_of_the_same_id_gets_a_suffix(spool: SpoolDirectory) -> None:
    root = spool.root
    for n, now in enumerate((0.0, 10.0)):
        (root / "lost.json").write_text(json.dumps(doc("lost", encoder_count=n)), encoding="utf-8")
        spool.poll(now=now, wait_s=WAIT_S)
        spool.poll(now=now + 5.0, wait_s=WAIT_S)
    assert names(root / "failed") == {"lost.json", "lost.reason", "lost.1.json", "lost.1.reason"}
    assert json.loads((root / "failed" / "lost.1.json").read_text())["encoder_count"] == 1


def test_same_id_dropped_again_while_still_claimed_overwrites_nothing(spool: SpoolDirectory, photo: np.ndarray) -> None:
    root = spool.root
    drop(root, "dup", photo, doc("dup", encoder_count=1))
    (first,), _ = spool.poll(now=0.0, wait_s=WAIT_S)
    drop(root, "dup", photo, doc("dup", encoder_count=2))
    count = len(data_files(root))

    targets, failures = spool.poll(now=1.0, wait_s=WAIT_S)

    assert len(data_files(root)) == count  # the claimed pair was not replaced by the new one
    assert json.loads((root / "claimed" / "dup.json").read_text())["encoder_count"] == 1
    assert targets == []
    assert [f.target_id for f in failures] == ["dup"]
    assert "dup" in failures[0].reason
    assert json.loads((root / "failed" / "dup.json").read_text())["encoder_count"] == 2
    spool.finish(first.target_id, ok=True)
    assert json.loads((root / "done" / "dup.json").read_text())["encoder_count"] == 1


def test_recover_returns_claimed_pairs_to_the_inbox(tmp_path: Path, photo: np.ndarray) -> None:
    settings = SpoolSettings(directory=tmp_path / "spool")
    spool = SpoolDirectory(settings, CLASSES)
    root = spool.root
    drop(root, "r1", photo, doc("r1"))
    drop(root, "r2", photo, doc("r2"))
    targets, _ = spool.poll(now=0.0, wait_s=WAIT_S)
    assert len(targets) == 2
    assert cv2.imwrite(str(root / "claimed" / "half.png"), photo)  # crash between the two renames
    assert names(root) == set()

    restarted = SpoolDirectory(settings, CLASSES)  # a new process after a crash
    assert restarted.recover() == ["r1", "r2"]
    assert names(root / "claimed") == set()
    assert names(root) == {"r1.png", "r1.json", "r2.png", "r2.json", "half.png"}

    again, failures = restarted.poll(now=0.0, wait_s=WAIT_S)
    assert [t.target_id for t in again] == ["r1", "r2"] and failures == []
    np.testing.assert_array_equal(again[0].image, photo)
    assert restarted.recover() == ["r1", "r2"]  # claimed again by poll, so recoverable again
    assert restarted.recover() == []


def test_recover_does_not_replace_a_newer_pair_of_the_same_id(tmp_path: Path, photo: np.ndarray) -> None:
    settings = SpoolSettings(directory=tmp_path / "spool")
    spool = SpoolDirectory(settings, CLASSES)
    root = spool.root
    drop(root, "same", photo, doc("same", encoder_count=1))
    drop(root, "other", photo, doc("other"))
    spool.poll(now=0.0, wait_s=WAIT_S)
    drop(root, "same", photo, doc("same", encoder_count=2))  # resent while the appliance was down
    count = len(data_files(root))

    restarted = SpoolDirectory(settings, CLASSES)
    assert restarted.recover() == ["other"]
    assert len(data_files(root)) == count
    assert json.loads((root / "same.json").read_text())["encoder_count"] == 2
    assert json.loads((root / "failed" / "same.json").read_text())["encoder_count"] == 1
    assert "duplicate target id" in reason_text(root, "same")
    targets, failures = restarted.poll(now=0.0, wait_s=WAIT_S)
    assert sorted(t.target_id for t in targets) == ["other", "same"] and failures == []
