"""The sorter service: wires recognition source -> tracker -> camera -> locator -> belt -> PLC link.

Threads, one job each:
- encoder: polls the encoder source and feeds the track;
- control: claims spool pairs, releases targets at the trigger line, triggers and grabs frames;
- locate: matches each captured target, converts to belt mm, hands the grasp to the PLC link;
- the PLC link's own thread (inside the driver) delivers with the handshake.
``gangue run`` and ``gangue demo`` both run this class; the demo only attaches simulated devices.
"""

from __future__ import annotations

import itertools
import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from appliance.belt import BeltGeometry, GraspPose
from appliance.config import ApplianceConfig
from appliance.errors import CameraError, EncoderError, GangueError
from appliance.locator import LocateResult, Locator, open_locator
from appliance.spool import RecognitionTarget, SpoolDirectory
from appliance.tracker import EncoderTrack, TrackedTarget, Tracker
from calibration.model import SortingCalibration, load_calibration
from drivers.camera import Camera, Frame, open_camera
from drivers.encoder import EncoderSource, open_encoder
from drivers.plc import DeliveryEvent, GraspTarget, PlcLink, open_plc_link

log = logging.getLogger("appliance.service")


@dataclass(frozen=True)
class TargetEvent:
    """``kind``: claimed, failed, triggered, located, not_found, written, acked, dropped."""

    kind: str
    target_id: str
    host_time: float
    data: dict[str, Any] = field(default_factory=dict)


@dataclass
class _Capture:
    frame: Frame
    targets: list[TrackedTarget]
    trigger_time: float


class Service:
    def __init__(
        self,
        config: ApplianceConfig,
        *,
        calibration: SortingCalibration | None = None,
        camera: Camera | None = None,
        encoder: EncoderSource | None = None,
        plc: PlcLink | None = None,
        locator: Locator | None = None,
    ) -> None:
        self.config = config
        # Everything that can refuse to start does so here, before any thread runs.
        self.calibration = calibration or load_calibration(config.calibration.file)
        self.geometry = BeltGeometry(self.calibration)
        self.spool = SpoolDirectory(config.spool, config.classes, config.tracking.encoder_bits)
        self.track = EncoderTrack(config.tracking.encoder_bits, speed_window_s=config.tracking.speed_window_s)
        self.tracker = Tracker(
            self.track,
            self.calibration.counts_per_mm,
            self.calibration.recognition_offset_mm,
            config.tracking.trigger_line_mm,
            config.tracking.max_target_age_s,
        )
        self.locator = locator or open_locator(config.locator)
        self._camera = camera
        self._encoder = encoder
        self._plc = plc
        self.counters: Counter[str] = Counter()
        self._listeners: list[Callable[[TargetEvent], None]] = []
        self._stop = threading.Event()
        self._claiming = threading.Event()
        self._claiming.set()
        # One worker, two kinds of job: captures first (the robot waits for them), then preparing the
        # recognition features of targets still on their way (so no capture pays for that).
        self._jobs: queue.PriorityQueue[tuple[int, int, _Capture | TrackedTarget | None]] = queue.PriorityQueue()
        self._job_seq = itertools.count()
        self._threads: list[threading.Thread] = []
        self._waiting: list[RecognitionTarget] = []  # claimed before the first encoder sample
        self._trigger_times: dict[str, float] = {}
        self._lock = threading.Lock()
        self._in_flight = 0

    # -- lifecycle ----------------------------------------------------------------------------
    @property
    def camera(self) -> Camera:
        assert self._camera is not None
        return self._camera

    @property
    def plc(self) -> PlcLink:
        assert self._plc is not None
        return self._plc

    def add_listener(self, callback: Callable[[TargetEvent], None]) -> None:
        self._listeners.append(callback)

    def start(self) -> None:
        self.spool.recover()
        if self._camera is None:
            self._camera = open_camera(self.config.camera)
        else:
            self._camera.open()
        if self._encoder is None:
            self._encoder = open_encoder(self.config.encoder)
        if self._plc is None:
            self._plc = open_plc_link(self.config.plc)
        self._plc.add_listener(self._on_delivery)
        self._plc.start()
        t0 = time.perf_counter()
        self.locator.warm_up()
        log.info("locator %s warmed up in %.0f ms", self.locator.backend_name, (time.perf_counter() - t0) * 1e3)
        for name, fn in (
            ("encoder", self._encoder_loop),
            ("control", self._control_loop),
            ("locate", self._locate_loop),
        ):
            th = threading.Thread(target=fn, name=f"gangue-{name}", daemon=True)
            th.start()
            self._threads.append(th)
        log.info("service started")

    def stop_claiming(self) -> None:
        """Stop taking new recognition targets; those already claimed are still processed."""
        self._claiming.clear()

    def idle(self) -> bool:
        """True when no claimed target is pending, captured or being located."""
        with self._lock:
            busy = self._in_flight or self._waiting
        return not busy and not self.tracker.pending() and self._jobs.empty()

    def stop(self, drain_timeout_s: float = 10.0) -> None:
        """Graceful stop: no new claims, finish what is in flight, flush the PLC outbox."""
        self.stop_claiming()
        deadline = time.monotonic() + drain_timeout_s
        while time.monotonic() < deadline and not self.idle():
            time.sleep(0.02)
        if self._plc is not None:
            self._plc.wait_idle(max(0.0, deadline - time.monotonic()))
        self._stop.set()
        self._jobs.put((9, next(self._job_seq), None))
        for th in self._threads:
            th.join(timeout=5.0)
        for dev in (self._plc, self._camera, self._encoder):
            if dev is not None:
                dev.shutdown()
        log.info("service stopped: %s", dict(self.counters))

    # -- events -------------------------------------------------------------------------------
    def _emit(self, kind: str, target_id: str, **data: Any) -> None:
        self.counters[kind] += 1
        event = TargetEvent(kind, target_id, time.monotonic(), data)
        for cb in self._listeners:
            cb(event)

    def _on_delivery(self, ev: DeliveryEvent) -> None:
        data: dict[str, Any] = {"seq": ev.seq}
        trig = self._trigger_times.get(ev.target.target_id)
        if trig is not None:
            data["latency_ms"] = (ev.host_time - trig) * 1000.0
        if ev.kind != "written":
            self._trigger_times.pop(ev.target.target_id, None)
        log.info("target %s %s seq=%d", ev.target.target_id, ev.kind, ev.seq)
        self._emit(ev.kind, ev.target.target_id, **data)

    # -- threads ------------------------------------------------------------------------------
    def _encoder_loop(self) -> None:
        assert self._encoder is not None
        period = 1.0 / self.config.encoder.poll_hz
        next_t = time.monotonic()
        failures = 0
        while not self._stop.is_set():
            try:
                self.track.add(self._encoder.read())
                if failures:
                    log.info("encoder link back after %d failed reads", failures)
                failures = 0
            except EncoderError as exc:
                failures += 1
                if failures == 1 or failures % 100 == 0:
                    log.error("encoder read failed (%d in a row): %s", failures, exc)
                self._stop.wait(min(1.0, period * failures))
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()

    def _control_loop(self) -> None:
        poll_every = self.config.spool.poll_interval_s
        next_poll = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                if self._claiming.is_set() and now >= next_poll:
                    next_poll = now + poll_every
                    self._claim(now)
                self._admit_waiting(now)
                for tracked in self.tracker.take_expired(now):
                    self._fail(tracked.target.target_id, "expired: never reached the trigger line")
                due = self.tracker.take_due(now)
                if due:
                    self._capture(due)
            except GangueError as exc:  # one bad step must not stop the service
                log.exception("control loop error: %s", exc)
            wait = poll_every
            nxt = self.tracker.seconds_to_next(time.monotonic())
            if nxt is not None:
                wait = min(wait, nxt)
            self._stop.wait(max(0.0005, wait))

    def _claim(self, now: float) -> None:
        targets, failures = self.spool.poll(now)
        for failure in failures:
            self._emit("failed", failure.target_id, reason=failure.reason)
        for target in targets:
            log.info("target %s claimed class=%s count=%d", target.target_id, target.class_name, target.encoder_count)
            self._emit("claimed", target.target_id)
            with self._lock:
                self._waiting.append(target)

    def _admit_waiting(self, now: float) -> None:
        if self.track.latest() is None:
            return
        with self._lock:
            waiting, self._waiting = self._waiting, []
        for target in waiting:
            tracked = self.tracker.add(target, now)
            self._jobs.put((1, next(self._job_seq), tracked))

    def _capture(self, due: list[TrackedTarget]) -> None:
        with self._lock:
            self._in_flight += len(due)
        try:
            trigger_time = self.camera.trigger()
            frame = self.camera.grab()
        except CameraError as exc:
            for t in due:
                self._fail(t.target.target_id, f"camera: {exc}")
            with self._lock:
                self._in_flight -= len(due)
            return
        for t in due:
            self._trigger_times[t.target.target_id] = trigger_time
            self._emit("triggered", t.target.target_id, frame_id=frame.frame_id)
        self._jobs.put((0, next(self._job_seq), _Capture(frame, due, trigger_time)))

    def _locate_loop(self) -> None:
        while True:
            _, _, job = self._jobs.get()
            if job is None:
                return
            if isinstance(job, TrackedTarget):
                if job.prepared is None:  # not already done inline by an early capture
                    try:
                        job.prepared = self.locator.prepare(job.target.image, job.target.polygon)
                    except Exception:  # the capture will try again and fail the target with the reason
                        log.exception("target %s: preparing recognition features failed", job.target.target_id)
                continue
            for tracked in job.targets:
                try:
                    self._locate_one(job.frame, tracked)
                except Exception as exc:  # a bug on one target must not kill the pipeline
                    log.exception("target %s: locate failed", tracked.target.target_id)
                    self._fail(tracked.target.target_id, f"internal error: {exc}")
                finally:
                    with self._lock:
                        self._in_flight -= 1

    def _capture_count(self, frame: Frame) -> float:
        # Interpolate between the samples around the exposure; wait briefly for the one after it.
        deadline = time.monotonic() + 0.2
        while not self.track.has_sample_after(frame.host_time) and time.monotonic() < deadline:
            time.sleep(0.001)
        return self.track.count_at(frame.host_time)

    def search_box(
        self, tracked: TrackedTarget, count: float, image_size: tuple[int, int]
    ) -> tuple[int, int, int, int]:
        """Sorting-pixel box around the predicted target, grown by the configured margin."""
        size = tracked.target.extra.get("size_mm")
        if isinstance(size, list) and size and all(isinstance(v, int | float) for v in size):
            extent = max(float(v) for v in size)
        else:
            extent = self.config.tracking.default_target_size_mm
        return self.geometry.search_box(
            self.tracker.predicted_xy(tracked, count), extent, self.config.tracking.search_margin_mm, image_size
        )

    def scale_hint(self, tracked: TrackedTarget, count: float) -> float | None:
        """Expected sorting pixels per recognition pixel: the JSON's mm_per_px, else the calibration's."""
        rec = tracked.target.extra.get("mm_per_px", self.calibration.recognition_mm_per_px)
        if not isinstance(rec, int | float) or rec <= 0:
            return None
        return float(rec) / self.geometry.mm_per_px_at(self.tracker.predicted_xy(tracked, count))

    def _locate_one(self, frame: Frame, tracked: TrackedTarget) -> None:
        target = tracked.target
        count = self._capture_count(frame)
        h, w = frame.image.shape[:2]
        box = self.search_box(tracked, count, (w, h))
        prepared = tracked.prepared or self.locator.prepare(target.image, target.polygon)
        result: LocateResult = self.locator.locate_prepared(
            prepared, frame.image, box, self.scale_hint(tracked, count)
        )
        if not result.found or result.polygon is None:
            self._emit("not_found", target.target_id, reason=result.reason, inliers=result.inliers)
            self._fail(target.target_id, f"not found: {result.reason} (inliers {result.inliers})", emit=False)
            return
        pose: GraspPose = self.geometry.grasp_from_polygon(result.polygon)
        grasp = GraspTarget(
            target_id=target.target_id,
            x_mm=pose.x_mm,
            y_mm=pose.y_mm,
            angle_deg=pose.angle_deg,
            length_mm=pose.length_mm,
            width_mm=pose.width_mm,
            class_code=target.class_code,
            encoder_count=self.track.wrap(count),
        )
        log.info(
            "target %s located x=%.1f y=%.1f angle=%.1f inliers=%d match_ms=%.1f",
            target.target_id,
            pose.x_mm,
            pose.y_mm,
            pose.angle_deg,
            result.inliers,
            result.timings_ms.get("total", 0),
        )
        self._emit(
            "located",
            target.target_id,
            grasp=grasp,
            inliers=result.inliers,
            timings_ms=result.timings_ms,
            predicted_xy=self.tracker.predicted_xy(tracked, count),
        )
        self.plc.submit(grasp)
        self.spool.finish(target.target_id, ok=True)

    def _fail(self, target_id: str, reason: str, emit: bool = True) -> None:
        self.spool.finish(target_id, ok=False, reason=reason)
        if emit:
            self._emit("failed", target_id, reason=reason)
