"""Recognition source: the spool directory the upstream recognition system drops targets into.

Protocol (also in docs/integrator.md): the recognition system writes ``<id>.png`` and then ``<id>.json``
(each written under a temporary name and renamed, so a file that exists is complete). The JSON is
the commit marker. The appliance claims a pair by atomically renaming the JSON and then the image
into ``claimed/``; when a target is finished both go to ``done/``, or to ``failed/`` together with
``<id>.reason``. Nothing is deleted. On start, pairs left in ``claimed/`` by a crash go back to the
inbox so they are processed again.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from appliance.base.errors import RecognitionInputError
from appliance.base.settings import setting

log = logging.getLogger("appliance.spool")

ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
SUBDIRS = ("claimed", "done", "failed")


@dataclass(frozen=True)
class SpoolSettings:
    directory: Path = setting(doc="Spool directory the recognition system drops <id>.png then <id>.json into")
    poll_interval_s: float = setting(0.02, doc="How often the spool is scanned for new pairs", min=0.001, max=5)
    max_json_bytes: int = setting(1_000_000, doc="Larger recognition JSON files are refused", min=256)
    image_wait_s: float = setting(
        2.0, doc="A JSON whose image has not appeared after this long fails as 'missing image'", min=0
    )


@dataclass(frozen=True)
class RecognitionTarget:
    """One rock handed over by the recognition system.

    ``belt_xy_mm`` is the target position in the recognition camera's belt frame at
    ``encoder_count`` (raw counter value at recognition); ``polygon`` is the target outline in
    recognition-image pixels.
    """

    target_id: str
    class_name: str
    class_code: int
    encoder_count: int
    belt_xy_mm: tuple[float, float]
    polygon: np.ndarray
    image: np.ndarray
    claimed_at: float
    extra: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class SpoolFailure:
    target_id: str
    reason: str


class SpoolDirectory:
    def __init__(self, settings: SpoolSettings, classes: Mapping[str, int], encoder_bits: int = 32) -> None:
        self.settings = settings
        self.root = settings.directory
        self.classes = dict(classes)
        self.encoder_modulus = 1 << encoder_bits
        self._first_seen: dict[str, float] = {}
        for sub in SUBDIRS:
            (self.root / sub).mkdir(parents=True, exist_ok=True)

    # -- start-up -----------------------------------------------------------------------------
    def recover(self) -> list[str]:
        """Return pairs a crashed run left claimed to the inbox (image first, JSON last)."""
        recovered = []
        claimed = self.root / "claimed"
        for js in sorted(claimed.glob("*.json")):
            tid = js.stem
            png = claimed / f"{tid}.png"
            if (self.root / js.name).exists() or (self.root / png.name).exists():
                # A newer pair of this id arrived while we were down: moving back would replace it.
                self.finish(tid, ok=False, reason="duplicate target id: a newer target with this id is in the inbox")
                continue
            if png.exists():
                os.replace(png, self.root / png.name)
            os.replace(js, self.root / js.name)
            recovered.append(tid)
        for png in sorted(claimed.glob("*.png")):  # image claimed, JSON not yet: put it back too
            os.replace(png, self.root / png.name)
        if recovered:
            log.warning("recovered %d claimed targets from an earlier run: %s", len(recovered), recovered)
        return recovered

    # -- steady state -------------------------------------------------------------------------
    def poll(self, now: float | None = None) -> tuple[list[RecognitionTarget], list[SpoolFailure]]:
        """Claim every complete pair in the inbox. Malformed ones are moved to ``failed/``."""
        now = time.monotonic() if now is None else now
        targets: list[RecognitionTarget] = []
        failures: list[SpoolFailure] = []
        try:
            names = sorted(os.listdir(self.root))
        except OSError as exc:
            log.error("cannot list spool %s: %s", self.root, exc)
            return targets, failures
        for name in names:
            if not name.endswith(".json") or name.startswith("."):
                continue
            tid = name[: -len(".json")]
            json_path = self.root / name
            png_path = self.root / f"{tid}.png"
            if not ID_PATTERN.match(tid):
                failures.append(self._fail_unclaimed(tid, json_path, png_path, "invalid target id in file name"))
                continue
            if not png_path.exists():
                first = self._first_seen.setdefault(tid, now)
                if now - first < self.settings.image_wait_s:
                    continue
                failures.append(self._fail_unclaimed(tid, json_path, png_path, "missing image"))
                continue
            self._first_seen.pop(tid, None)
            claimed_json = self.root / "claimed" / name
            if claimed_json.exists() or (self.root / "claimed" / png_path.name).exists():
                # The claim rename would silently replace the earlier pair of this id still in work.
                reason = "duplicate target id: an earlier target with this id is still being processed"
                failures.append(self._fail_unclaimed(tid, json_path, png_path, reason))
                continue
            try:
                os.rename(json_path, claimed_json)  # the claim: atomic, only one claimer wins
            except FileNotFoundError:
                continue
            claimed_png = self.root / "claimed" / png_path.name
            os.rename(png_path, claimed_png)
            try:
                targets.append(self._parse(tid, claimed_json, claimed_png, now))
            except RecognitionInputError as exc:
                self.finish(tid, ok=False, reason=exc.message)
                failures.append(SpoolFailure(tid, exc.message))
        return targets, failures

    def finish(self, target_id: str, ok: bool, reason: str = "") -> None:
        """Move a claimed pair to ``done/`` or ``failed/`` (with ``<id>.reason``)."""
        dest = self.root / ("done" if ok else "failed")
        suffix = self._free_suffix(dest, target_id)
        for ext in (".png", ".json"):
            src = self.root / "claimed" / f"{target_id}{ext}"
            if src.exists():
                os.replace(src, dest / f"{target_id}{suffix}{ext}")
        if not ok:
            self._write_reason(dest / f"{target_id}{suffix}.reason", reason)
            log.warning("target %s failed: %s", target_id, reason)

    # -- internals ----------------------------------------------------------------------------
    def _fail_unclaimed(self, tid: str, json_path: Path, png_path: Path, reason: str) -> SpoolFailure:
        dest = self.root / "failed"
        safe = tid if ID_PATTERN.match(tid) else re.sub(r"[^A-Za-z0-9._-]", "_", tid)[:64] or "unnamed"
        suffix = self._free_suffix(dest, safe)
        for src, ext in ((png_path, ".png"), (json_path, ".json")):
            with contextlib.suppress(FileNotFoundError):
                os.rename(src, dest / f"{safe}{suffix}{ext}")
        self._write_reason(dest / f"{safe}{suffix}.reason", reason)
        self._first_seen.pop(tid, None)
        log.warning("target %s failed: %s", tid, reason)
        return SpoolFailure(tid, reason)

    @staticmethod
    def _free_suffix(dest: Path, tid: str) -> str:
        """Never overwrite an earlier outcome of the same id: add a numeric suffix instead."""
        suffix, n = "", 1
        while any((dest / f"{tid}{suffix}{ext}").exists() for ext in (".json", ".png", ".reason")):
            suffix = f".{n}"
            n += 1
        return suffix

    @staticmethod
    def _write_reason(path: Path, reason: str) -> None:
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        path.write_text(f"{reason}\nfailed at {stamp}\n", encoding="utf-8")

    def _parse(self, tid: str, json_path: Path, png_path: Path, now: float) -> RecognitionTarget:
        try:
            size = json_path.stat().st_size
            if size > self.settings.max_json_bytes:
                raise RecognitionInputError(tid, f"JSON is {size} bytes, more than {self.settings.max_json_bytes}")
            doc = json.loads(json_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise RecognitionInputError(tid, f"malformed JSON: {exc}") from exc
        return parse_recognition(
            doc, tid, _read_image(tid, png_path), self.classes, self.encoder_modulus, claimed_at=now
        )


def _read_image(tid: str, path: Path) -> np.ndarray:
    data = np.fromfile(path, dtype=np.uint8) if path.exists() else np.zeros(0, np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise RecognitionInputError(tid, f"unreadable image {path.name}")
    if image.dtype != np.uint8:
        raise RecognitionInputError(tid, f"image must be 8-bit, got {image.dtype}")
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    if min(image.shape[:2]) < 16:
        raise RecognitionInputError(tid, f"image too small: {image.shape[1]}x{image.shape[0]}")
    return image


def _number(tid: str, value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise RecognitionInputError(tid, f"{key} must be a finite number, got {value!r}")
    return float(value)


def parse_recognition(
    doc: Any,
    tid: str,
    image: np.ndarray,
    classes: Mapping[str, int],
    encoder_modulus: int = 1 << 32,
    claimed_at: float = 0.0,
) -> RecognitionTarget:
    """Validate one recognition document; every error names the key that is wrong."""
    if not isinstance(doc, dict):
        raise RecognitionInputError(tid, "JSON top level must be an object")
    if "id" in doc and str(doc["id"]) != tid:
        raise RecognitionInputError(tid, f"id {doc['id']!r} does not match the file name {tid!r}")
    cls = doc.get("class")
    if not isinstance(cls, str) or cls not in classes:
        raise RecognitionInputError(tid, f"class {cls!r} is not one of {', '.join(sorted(classes))}")
    count = doc.get("encoder_count")
    if isinstance(count, bool) or not isinstance(count, int) or not 0 <= count < encoder_modulus:
        raise RecognitionInputError(tid, f"encoder_count must be an integer in [0, {encoder_modulus}), got {count!r}")
    pos = doc.get("belt_position_mm")
    if isinstance(pos, dict):
        pos = [pos.get("x"), pos.get("y")]
    if not isinstance(pos, list) or len(pos) != 2:
        raise RecognitionInputError(tid, "belt_position_mm must be [x, y] or {x:, y:}")
    xy = (_number(tid, pos[0], "belt_position_mm.x"), _number(tid, pos[1], "belt_position_mm.y"))
    polygon = _target_polygon(tid, doc.get("target"), image.shape[1], image.shape[0])
    extra = {k: v for k, v in doc.items() if k not in {"id", "class", "encoder_count", "belt_position_mm", "target"}}
    return RecognitionTarget(
        target_id=tid,
        class_name=cls,
        class_code=classes[cls],
        encoder_count=count,
        belt_xy_mm=xy,
        polygon=polygon,
        image=image,
        claimed_at=claimed_at,
        extra=extra,
    )


def _target_polygon(tid: str, target: Any, width: int, height: int) -> np.ndarray:
    if not isinstance(target, dict) or not ({"box", "polygon"} & set(target)):
        raise RecognitionInputError(tid, "target must be an object with 'box' [x0, y0, x1, y1] or 'polygon'")
    if "polygon" in target:
        raw = target["polygon"]
        if not isinstance(raw, list) or len(raw) < 3 or not all(isinstance(p, list) and len(p) == 2 for p in raw):
            raise RecognitionInputError(tid, "target.polygon must be a list of at least 3 [x, y] points")
        pts = np.array([[_number(tid, v, "target.polygon") for v in p] for p in raw], dtype=np.float32)
    else:
        box = target["box"]
        if not isinstance(box, list) or len(box) != 4:
            raise RecognitionInputError(tid, "target.box must be [x0, y0, x1, y1]")
        x0, y0, x1, y1 = (_number(tid, v, "target.box") for v in box)
        if x1 <= x0 or y1 <= y0:
            raise RecognitionInputError(tid, f"target.box is empty or inverted: {box}")
        pts = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float32)
    tol = 2.0  # a box edge on the last pixel column is fine
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if lo[0] < -tol or lo[1] < -tol or hi[0] > width + tol or hi[1] > height + tol:
        raise RecognitionInputError(tid, f"target lies outside the {width}x{height} recognition image")
    if abs(cv2.contourArea(pts)) < 16.0:
        raise RecognitionInputError(tid, "target area is below 16 px²")
    return pts
