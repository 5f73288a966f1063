"""The live view: the last targets the service handled, with what the cameras saw, for the page at ``/``.

``LiveView`` is a listener of the service's target events (``Service.add_listener``). The events carry
weak references to the recognition target and the sorting frame (``appliance/service/pipeline.py``); on
the pipeline's threads the listener only files references and numbers under a lock, never copies or
encodes an image:

- ``claimed``: the recognition target is remembered (weakly) until its outcome;
- ``located`` / ``not_found`` / ``failed``: the target enters the ring, newest first, with its recognition
  image, the sorting frame and search box, the outline found and the grasp on the belt, or the reason;
- ``written`` / ``acked`` / ``dropped``: the target's delivery state and latency are updated.

The ring holds at most ``live_view.targets`` targets and ``live_view.max_mb`` of image memory (each
target's arrays and encoded pictures); beyond either the oldest targets go. The live view's own thread
(``gangue-live``) cuts each target's sorting crop out of its frame, so that a full frame is held only
until then, and writes the pictures to ``save_dir`` as ``save_images`` asks (``save_max_mb`` /
``save_max_age_days`` retention, oldest first). Pictures for the page are drawn and JPEG-encoded on the
HTTP worker that asks for them, once per target and picture (kept with the target).
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
import urllib.parse
import weakref
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from appliance.config import LiveViewSettings

if TYPE_CHECKING:
    from appliance.service.pipeline import Service, TargetEvent

log = logging.getLogger("appliance.service.live_view")

PICTURES = ("recognition", "crop")
OUTCOMES = ("located", "not_found", "failed")
DELIVERY = ("written", "acked", "dropped")
PENDING_MAX = 4096  # claimed targets awaiting their outcome (weak references: a few bytes each)
RATE_WINDOW_S = 10.0  # rates on the page: outcomes per second over this window
LATENCY_SAMPLES = 200  # latency and match-time percentiles over the last this many targets
DISPLAY_MAX_PX = 480  # a picture's long side on the page (larger ones are scaled down before encoding)
JPEG_QUALITY = 80  # a readable picture at a few tens of kilobytes
OUTLINE_BGR = (0, 220, 0)  # the outline the locator found (green)
GRASP_BGR = (0, 80, 255)  # the grasp rectangle handed to the PLC (orange)
RECOGNITION_BGR = (0, 220, 255)  # the outline the recognition system sent (yellow)


@dataclass
class LiveTarget:
    """One target in the ring. Arrays are the service's own (never written to) or the crop cut from them."""

    target_id: str
    order: int  # ring position: larger is newer
    state: str  # located, not_found, failed, written, acked, dropped
    wall_time: float
    class_name: str = ""
    reason: str = ""
    detail: str = ""
    inliers: int | None = None
    pose: dict[str, float] | None = None  # the grasp on the belt: x_mm, y_mm, angle_deg, length_mm, width_mm
    latency_ms: float | None = None
    match_ms: float | None = None
    recognition: np.ndarray | None = None
    recognition_outline: np.ndarray | None = None  # recognition pixels
    frame: np.ndarray | None = None  # the whole sorting frame, until the crop is cut
    box: tuple[int, int, int, int] | None = None  # the search box in sorting pixels (x0, y0, x1, y1)
    crop: np.ndarray | None = None  # frame[box], cut by the live view's thread
    outline: np.ndarray | None = None  # sorting pixels
    grasp_px: np.ndarray | None = None  # the grasp rectangle's corners in sorting pixels
    jpeg: dict[str, bytes] = field(default_factory=dict)
    version: int = 0  # changes whenever what the page shows of it changes

    @property
    def nbytes(self) -> int:
        arrays = (self.recognition, self.frame, self.crop)
        return sum(a.nbytes for a in arrays if a is not None) + sum(len(b) for b in self.jpeg.values())


def _deref(value: Any) -> Any:
    return value() if isinstance(value, weakref.ref) else None


def _percentile(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 1) if values else None


def grasp_corners(pose: dict[str, float]) -> np.ndarray:
    """The four corners (belt mm) of the grasp rectangle ``pose``."""
    a = np.radians(pose["angle_deg"])
    u = np.array([np.cos(a), np.sin(a)]) * pose["length_mm"] / 2.0
    v = np.array([-np.sin(a), np.cos(a)]) * pose["width_mm"] / 2.0
    c = np.array([pose["x_mm"], pose["y_mm"]])
    return np.array([c - u - v, c + u - v, c + u + v, c - u + v])


def _bgr(image: np.ndarray) -> np.ndarray:
    """A copy of ``image`` in BGR, to draw on."""
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image.copy()


def _draw(image: np.ndarray, outlines: list[tuple[np.ndarray | None, tuple[int, int, int]]]) -> np.ndarray:
    """``image`` scaled to at most DISPLAY_MAX_PX, in BGR, with ``outlines`` (pixels of ``image``) drawn."""
    h, w = image.shape[:2]
    scale = min(1.0, DISPLAY_MAX_PX / max(h, w, 1))
    out = _bgr(image) if scale == 1.0 else _bgr(cv2.resize(image, (max(1, round(w * scale)), max(1, round(h * scale)))))
    thickness = max(1, round(max(out.shape[:2]) / 240))
    for pts, colour in outlines:
        if pts is not None and len(pts) >= 2:
            poly = np.round(np.asarray(pts, np.float64).reshape(-1, 2) * scale).astype(np.int32)
            cv2.polylines(out, [poly], True, colour, thickness, cv2.LINE_AA)
    return out


def encode_jpeg(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError(f"cannot encode a {image.shape} {image.dtype} picture as JPEG")
    return buf.tobytes()


class LiveView:
    """The ring of the last targets, fed by ``attach``-ed services' events; read by the HTTP workers."""

    def __init__(self, settings: LiveViewSettings, state_dir: Path) -> None:
        self.settings = settings
        self.max_bytes = int(settings.max_mb * 1e6)
        self.save_dir = settings.save_dir or state_dir / "images"
        self.service: Service | None = None
        self._belt_to_pixels: Callable[[np.ndarray], np.ndarray] | None = None
        self._lock = threading.Lock()
        self._ring: OrderedDict[str, LiveTarget] = OrderedDict()  # oldest first
        self._pending: OrderedDict[str, tuple[Any, float]] = OrderedDict()  # id -> (weakref of target, claimed at)
        self._bytes = 0
        self._order = 0
        self._version = 0
        self._outcomes: deque[tuple[float, str]] = deque(maxlen=4096)  # (monotonic, kind) for the rates
        self._latency: deque[float] = deque(maxlen=LATENCY_SAMPLES)
        self._match: deque[float] = deque(maxlen=LATENCY_SAMPLES)
        self.evicted = 0  # targets that left the ring
        self.skipped = 0  # crops not cut (the live view's thread was behind): the frame stays until evicted
        self.saved_files = 0
        self.save_errors = 0
        self._work: queue.Queue[str | None] = queue.Queue(maxsize=settings.targets)
        self._thread: threading.Thread | None = None
        self._saved: deque[tuple[float, Path, int]] = deque()  # (mtime, path, size), oldest first
        self._saved_bytes = 0

    # -- wiring ---------------------------------------------------------------------------------
    def attach(self, service: Service) -> None:
        """Listen to ``service``'s target events (a restarted service replaces the one before)."""
        self.service = service
        self._belt_to_pixels = service.geometry.belt_to_pixels
        service.add_listener(self.on_event)

    def start(self) -> None:
        if self.settings.save_images != "none":
            self._load_saved()
        self._thread = threading.Thread(target=self._run, name="gangue-live", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._thread is not None:
            self._work.put(None)
            self._thread.join(timeout=5.0)
            self._thread = None

    # -- the listener (pipeline threads: references and numbers only) -----------------------------
    def on_event(self, ev: TargetEvent) -> None:
        kind, tid, data = ev.kind, ev.target_id, ev.data
        if kind == "claimed":
            with self._lock:
                self._pending[tid] = (data.get("target"), ev.host_time)
                while len(self._pending) > PENDING_MAX:
                    self._pending.popitem(last=False)
            return
        if kind in OUTCOMES:
            self._outcome(ev)
        elif kind in DELIVERY:
            with self._lock:
                self._outcomes.append((ev.host_time, kind))
                entry = self._ring.get(tid)
                if entry is None:
                    return
                entry.state = kind
                if "latency_ms" in data:
                    entry.latency_ms = round(float(data["latency_ms"]), 1)
                    if kind == "acked":
                        self._latency.append(float(data["latency_ms"]))
                if kind == "dropped":
                    entry.reason = str(data.get("reason", ""))
                self._touch(entry)

    def _outcome(self, ev: TargetEvent) -> None:
        data = ev.data
        with self._lock:
            pending = self._pending.pop(ev.target_id, None)
        target = _deref(pending[0]) if pending else None
        image = _deref(data.get("image"))
        entry = LiveTarget(ev.target_id, 0, ev.kind, time.time(), reason=str(data.get("reason", "")))
        entry.detail = str(data.get("detail", ""))
        if target is not None:
            entry.class_name = target.class_name
            entry.recognition = target.image
            entry.recognition_outline = target.polygon
        if "inliers" in data:
            entry.inliers = int(data["inliers"])
        if image is not None and data.get("box") is not None:
            entry.frame, entry.box = image, tuple(int(v) for v in data["box"])  # type: ignore[assignment]
        entry.outline = data.get("polygon")
        grasp = data.get("grasp")
        if grasp is not None:
            entry.pose = {k: round(float(getattr(grasp, k)), 1) for k in ("x_mm", "y_mm", "angle_deg")}
            entry.pose |= {k: round(float(getattr(grasp, k)), 1) for k in ("length_mm", "width_mm")}
        timings = data.get("timings_ms")
        if isinstance(timings, dict) and "total" in timings:
            entry.match_ms = round(float(timings["total"]), 1)
        with self._lock:
            self._outcomes.append((ev.host_time, ev.kind))
            if entry.match_ms is not None:
                self._match.append(entry.match_ms)
            self.add(entry)
        if entry.frame is not None or self._saves(entry):
            try:
                self._work.put_nowait(entry.target_id)
            except queue.Full:
                self.skipped += 1

    # -- the ring -------------------------------------------------------------------------------
    def add(self, entry: LiveTarget) -> None:
        """File ``entry`` as the newest target (under the lock); the oldest go beyond the count or bytes."""
        old = self._ring.pop(entry.target_id, None)
        if old is not None:
            self._bytes -= old.nbytes
        self._order += 1
        entry.order = self._order
        self._ring[entry.target_id] = entry
        self._bytes += entry.nbytes
        self._touch(entry)
        while len(self._ring) > self.settings.targets or (self._bytes > self.max_bytes and len(self._ring) > 1):
            _, gone = self._ring.popitem(last=False)
            self._bytes -= gone.nbytes
            self.evicted += 1
        if self._bytes > self.max_bytes:  # the newest alone is too big: it stays, without pictures
            self._drop_pictures(entry)

    def _drop_pictures(self, entry: LiveTarget) -> None:
        self._bytes -= entry.nbytes
        entry.recognition = entry.frame = entry.crop = None
        entry.jpeg.clear()
        self._bytes += entry.nbytes
        self._touch(entry)

    def _touch(self, entry: LiveTarget) -> None:
        self._version += 1
        entry.version = self._version

    def _resize(self, entry: LiveTarget, change: Callable[[], None]) -> None:
        """Apply ``change`` to ``entry`` (under the lock) keeping the byte count; over budget, trim the ring."""
        if self._ring.get(entry.target_id) is not entry:
            return  # left the ring meanwhile
        self._bytes -= entry.nbytes
        change()
        self._bytes += entry.nbytes
        while self._bytes > self.max_bytes and len(self._ring) > 1:
            _, gone = self._ring.popitem(last=False)
            self._bytes -= gone.nbytes
            self.evicted += 1

    @property
    def nbytes(self) -> int:
        with self._lock:
            return self._bytes

    def ids(self) -> list[str]:
        """Target ids in the ring, newest first."""
        with self._lock:
            return list(reversed(self._ring))

    # -- the live view's thread -----------------------------------------------------------------
    def _run(self) -> None:
        while (tid := self._work.get()) is not None:
            try:
                self._cut(tid)
                with self._lock:
                    entry = self._ring.get(tid)
                if entry is not None and self._saves(entry):
                    self._save(entry)
            except Exception:  # a picture must never take the live view down
                log.exception("live view: target %s", tid)

    def _cut(self, tid: str) -> None:
        with self._lock:
            entry = self._ring.get(tid)
            frame, box = (entry.frame, entry.box) if entry is not None else (None, None)
        if entry is None or frame is None or box is None:
            return
        x0, y0, x1, y1 = box
        crop = np.ascontiguousarray(frame[y0:y1, x0:x1])

        def keep_crop() -> None:
            entry.crop, entry.frame = crop, None

        with self._lock:
            self._resize(entry, keep_crop)

    def _saves(self, entry: LiveTarget) -> bool:
        mode = self.settings.save_images
        return mode == "all" or (mode == "failed" and entry.state in ("not_found", "failed"))

    # -- pictures (HTTP workers, and the live view's thread for save_images) ----------------------
    def picture(self, tid: str, which: str) -> bytes | None:
        """The JPEG of ``which`` (recognition or crop) of target ``tid``; None when there is none."""
        if which not in PICTURES:
            return None
        with self._lock:
            entry = self._ring.get(tid)
            if entry is None:
                return None
            cached = entry.jpeg.get(which)
            if cached is not None:
                return cached
            if which == "recognition":
                source, outlines = entry.recognition, [(entry.recognition_outline, RECOGNITION_BGR)]
            else:
                source, outlines = self._crop_source(entry)
        if source is None:
            return None
        jpeg = encode_jpeg(_draw(source, outlines))

        def keep_jpeg() -> None:
            entry.jpeg[which] = jpeg

        with self._lock:
            self._resize(entry, keep_jpeg)
        return jpeg

    def _crop_source(self, entry: LiveTarget) -> tuple[np.ndarray | None, list[Any]]:
        """The sorting crop and its outlines in crop pixels: the outline found, the grasp rectangle."""
        if entry.box is None:
            return None, []
        x0, y0, x1, y1 = entry.box
        source = (
            entry.crop if entry.crop is not None else (entry.frame[y0:y1, x0:x1] if entry.frame is not None else None)
        )
        origin = np.array([x0, y0], np.float64)
        outlines: list[Any] = []
        if entry.outline is not None:
            outlines.append((np.asarray(entry.outline, np.float64).reshape(-1, 2) - origin, OUTLINE_BGR))
        if entry.pose is not None and self._belt_to_pixels is not None:
            if entry.grasp_px is None:
                entry.grasp_px = self._belt_to_pixels(grasp_corners(entry.pose))
            outlines.append((entry.grasp_px - origin, GRASP_BGR))
        return source, outlines

    # -- saved pictures ---------------------------------------------------------------------------
    def _save(self, entry: LiveTarget) -> None:
        self.save_dir.mkdir(parents=True, exist_ok=True)
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in entry.target_id)
        files: list[tuple[Path, bytes]] = []
        for which in PICTURES:
            jpeg = self.picture(entry.target_id, which)
            if jpeg is not None:
                files.append((self.save_dir / f"{safe}.{which}.jpg", jpeg))
        files.append((self.save_dir / f"{safe}.json", (json.dumps(self.describe(entry), indent=1) + "\n").encode()))
        for path, data in files:
            try:
                tmp = path.with_name(f".{path.name}.tmp")
                tmp.write_bytes(data)
                os.replace(tmp, path)
            except OSError as exc:
                self.save_errors += 1
                if self.save_errors == 1 or self.save_errors % 100 == 0:
                    log.error("live view: cannot save %s (%d failures): %s", path, self.save_errors, exc)
                return
            self.saved_files += 1
            self._saved.append((time.time(), path, len(data)))
            self._saved_bytes += len(data)
        self._retain(time.time())

    def _load_saved(self) -> None:
        """The files already in save_dir, oldest first, for the retention."""
        try:
            found = [(p.stat().st_mtime, p, p.stat().st_size) for p in self.save_dir.iterdir() if p.is_file()]
        except OSError:
            found = []
        for item in sorted(found):
            self._saved.append(item)
            self._saved_bytes += item[2]
        self._retain(time.time())

    def _retain(self, now: float) -> None:
        """Delete the oldest saved files beyond save_max_mb or save_max_age_days."""
        max_bytes = self.settings.save_max_mb * 1e6
        oldest = now - self.settings.save_max_age_days * 86400.0
        while self._saved and (self._saved_bytes > max_bytes or self._saved[0][0] < oldest):
            _, path, size = self._saved.popleft()
            self._saved_bytes -= size
            try:
                path.unlink(missing_ok=True)
            except OSError as exc:
                log.warning("live view retention: cannot delete %s: %s", path, exc)

    # -- what the page reads --------------------------------------------------------------------
    def describe(self, entry: LiveTarget) -> dict[str, Any]:
        quoted = urllib.parse.quote(entry.target_id, safe="")
        with self._lock:
            have = {
                "recognition": entry.recognition is not None or "recognition" in entry.jpeg,
                "crop": entry.box is not None
                and (entry.frame is not None or entry.crop is not None or "crop" in entry.jpeg),
            }
        return {
            "id": entry.target_id,
            "state": entry.state,
            "time": round(entry.wall_time, 3),
            "class": entry.class_name,
            "reason": entry.reason,
            "detail": entry.detail,
            "inliers": entry.inliers,
            "pose": entry.pose,
            "latency_ms": entry.latency_ms,
            "match_ms": entry.match_ms,
            "pictures": {w: f"/live/{quoted}/{w}.jpg?v={entry.order}" for w, ok in have.items() if ok},
        }

    def state(self) -> dict[str, Any]:
        """The document of ``GET /live.json``: status and faults, rates and latency, the targets newest first."""
        now = time.monotonic()
        with self._lock:
            entries = list(reversed(self._ring.values()))
            recent = [k for t, k in self._outcomes if now - t <= RATE_WINDOW_S]
            latency, match = list(self._latency), list(self._match)
            version, nbytes = self._version, self._bytes
        ok, health = self.service.health() if self.service is not None else (False, {})
        span = max(1.0, min(RATE_WINDOW_S, float(health.get("uptime_s") or RATE_WINDOW_S)))
        rates = {f"{k}_per_s": round(recent.count(k) / span, 2) for k in ("located", "acked", "not_found", "failed")}
        doc: dict[str, Any] = {
            "version": version,
            "rates": rates,
            "latency_ms": {"p50": _percentile(latency, 50), "p95": _percentile(latency, 95), "n": len(latency)},
            "match_ms": {"p50": _percentile(match, 50), "p95": _percentile(match, 95), "n": len(match)},
            "ring": {"targets": len(entries), "max_targets": self.settings.targets, "bytes": nbytes},
            "targets": [self.describe(e) for e in entries],
        }
        if health:
            keep = ("status", "degraded", "stalled_threads", "fault_bits", "status_bits", "belt", "camera_ok")
            doc["health"] = {k: health.get(k) for k in keep} | {"ok": ok, "counters": health.get("counters", {})}
            doc["health"]["plc"] = {k: health.get("plc", {}).get(k) for k in ("backend", "connected", "held")}
        return doc
