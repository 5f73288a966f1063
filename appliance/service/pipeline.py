"""The sorter service: wires recognition source -> tracker -> camera -> locator -> belt -> PLC link.

Threads, one job each:
- encoder: reads the encoder source and feeds the track (a ``plc_server`` encoder is fed by the PLC link's
  Modbus server, each write of ``encoder_count`` stamped at its arrival);
- control: claims spool pairs, releases targets at the trigger line and triggers the camera;
- grab: takes the triggered frames in trigger order (so waiting for a frame's exposure and transfer
  never delays the next trigger) and fixes each frame's encoder count at once, from the samples around
  its exposure (``tracking.max_count_gap_s``; none close enough: the targets are refused, ``stale_encoder``);
- locate (``service.locate_workers`` of them: locate, locate2, ...): matches each captured target, converts to
  belt mm, hands the grasp to the PLC link;
- prepare: prepares the recognition features of the pending target nearest the trigger line that can
  still be ready before it gets there (the capture prepares the others inline);
- status: every STATUS_PERIOD_S, the status word and latched fault bits, the error code and the target
  counters written through the PLC link (``appliance/service/status_words.py``), the belt state (no_data /
  stale / stopped / running) logged on change, and the PLC's reset_faults edge applied;
- disk: retention of the spool's done/ and failed/, and the free-space watch (``appliance/service/disk.py``):
  below ``spool.min_free_mb`` the ``disk`` fault bit is set and no new pair is claimed;
- the PLC link's own thread (inside the driver) delivers with the handshake.

Every pipeline thread beats (``progress``) each time round its loop, also while idle, and so does the
PLC link's thread (``plc-link``); one that has not beaten for ``service.watchdog_stall_s``, or has died,
counts as hung (``stalled``, the ``stalled`` fault bit): ``appliance/service/supervisor.py`` then
withholds the systemd watchdog pings and ``/health`` says so. ``metrics`` holds the Prometheus
counters and histograms fed by the target events (``appliance/service/metrics.py``).
``gangue run`` and ``gangue demo`` both run this class; the demo only attaches simulated devices.

PLC enable = 0 (``plc_command.enable``): the service keeps claiming, tracking and locating (so a
target found while the line is held is ready the moment it resumes) and the link holds delivery;
queued targets that pass the robot meanwhile are dropped by the link's age policy, with the
targets_dropped fault bit. ``delivery_held`` in the status word tells the PLC.

Load shedding: a target must be located before its deadline, its frame's exposure plus
``plc.max_target_age_s`` (after that it has passed the robot). At most ``service.max_queued_captures``
captures wait for the locator; a trigger beyond that, or a target that the measured locate time says
cannot be done by its deadline, is refused at once with reason ``overload`` (``failed/`` with
``.reason``, ``gangue_targets_failed_total{reason="overload"}``, the ``overload`` status bit for
OVERLOAD_HOLD_S). So the locator only ever works on targets it can still deliver, and every queue is
bounded: memory stays flat at any rate.
"""

from __future__ import annotations

import logging
import os
import queue
import sys
import threading
import time
import weakref
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from appliance.base.errors import CameraError, EncoderError, EncoderStaleError, GangueError
from appliance.base.storage import open_storage
from appliance.config import ApplianceConfig
from appliance.locator import LocateResult, Locator, open_locator
from appliance.service.disk import FILE_SYSTEMS, DiskWatch
from appliance.service.metrics import (
    INLIER_BUCKETS,
    LATENCY_BUCKETS,
    CallbackCounter,
    CounterMetric,
    GaugeMetric,
    HistogramMetric,
    LabelValues,
    MetricsRegistry,
)
from appliance.service.status_words import (
    FAULT_BITS,
    NOT_FOUND_CODE,
    STATUS_BITS,
    ErrorCodes,
    FaultLatch,
    LastError,
    StatusBits,
    StatusWords,
    wire_counters,
)
from appliance.spool import RecognitionTarget, SpoolDirectory
from appliance.tracker import BeltState, EncoderTrack, TrackedTarget, Tracker
from calibration.belt_geometry import BeltGeometry, GraspPose
from calibration.model import SortingCalibration, load_calibration
from drivers.camera import Camera, Frame, open_camera
from drivers.encoder import EncoderSource, open_encoder
from drivers.encoder.plc_server import PlcServerEncoder
from drivers.plc import DeliveryEvent, GraspTarget, PlcLink, open_plc_link
from drivers.plc.register_map import load_register_map

if TYPE_CHECKING:
    from appliance.service.opcua import ServiceOpcUa
    from appliance.service.telemetry import MqttTelemetry

log = logging.getLogger("appliance.service")

STATUS_PERIOD_S = 0.1
# At start, how long the pipeline waits for the encoder's first sample before it claims targets regardless (a dead
# encoder link must not keep the service from starting: it reports the encoder fault instead).
FIRST_SAMPLE_WAIT_S = 5.0
IDLE_BEAT_S = 0.5  # a thread waiting for work wakes this often to show it is alive
PREPARE_YIELD_MAX_S = 1.0  # a preparation waits at most this long per step for sorting-time matching
OVERLOAD_HOLD_S = 1.0  # the overload status bit stays set this long after the last overload refusal
# A located target hands over to the PLC link this long before its deadline at the latest: the link takes tens of
# ms to write it, and one it gets later would be dropped there as too old instead of refused here (overload).
WRITE_MARGIN_S = 0.1
COUNT_WAIT_EXTRA_S = 0.05  # a sample taken within max_count_gap_s of the exposure reaches the track this much later
ESTIMATE_WEIGHT = 0.2  # weight of the newest measurement in the running locate / prepare time estimates
REFUSALS = ("overload", "stale_encoder")  # targets refused with these reasons are never located
LINK_THREAD = "plc-link"  # the PLC link's own thread, in progress() and stalled() beside the pipeline's
DISK_PERIOD_S = 1.0  # free space measured this often (statvfs: microseconds)
EVENT_KINDS = ("claimed", "failed", "triggered", "located", "not_found", "written", "acked", "dropped")
STAGES = ("capture", "queue", "match", "write", "ack")


def failure_kind(reason: str) -> str:
    """Coarse class of a failure reason, for the metrics label (the full text is in failed/<id>.reason)."""
    for prefix, kind in (
        ("overload", "overload"),
        ("stale_encoder", "stale_encoder"),
        ("camera", "camera"),
        ("expired", "expired"),
        ("internal", "internal"),
        ("duplicate", "duplicate_id"),
        ("not found", "not_found"),
    ):
        if reason.startswith(prefix):
            return kind
    return "bad_input"  # the spool refused the recognition files (malformed JSON, image, values)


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
    grabbed_at: float
    count: float  # unwrapped encoder count at the exposure
    deadline: float  # host time by which a grasp must be handed to the PLC link (it reaches the robot)


class _RunningEstimate:
    """Exponentially weighted mean of measured durations (0 until the first measurement)."""

    def __init__(self) -> None:
        self.value = 0.0
        self._seen = False

    def add(self, seconds: float) -> None:
        self.value = seconds if not self._seen else self.value + ESTIMATE_WEIGHT * (seconds - self.value)
        self._seen = True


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
        self.disk = DiskWatch(self.spool, config.state_dir, open_storage(config.plc.journal_storage))
        self.track = EncoderTrack(
            config.tracking.encoder_bits,
            speed_window_s=config.tracking.speed_window_s,
            max_uncertainty_s=config.encoder.max_sample_uncertainty_s,
        )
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
        # Captures waiting for the locator, in trigger order; never more than service.max_queued_captures
        # (with those triggered and not yet grabbed): a trigger beyond that is refused (overload).
        self._jobs: queue.Queue[_Capture | None] = queue.Queue()
        self._queued_targets = 0  # targets in _jobs and being located (under _lock)
        self._locate_time = _RunningEstimate()  # seconds per target on a locate worker (prepare inline + match)
        # The locate workers' thread names: locate, locate2, ... (service.locate_workers).
        self._locate_workers = ["locate"] + [f"locate{k}" for k in range(2, config.service.locate_workers + 1)]
        self._prepare_time = _RunningEstimate()  # seconds per preparation on the prepare thread
        self._last_overload = float("-inf")
        # Preparing recognition features (enhancement, turned copies) runs in its own thread, so a capture
        # never waits behind the preparation of a target that is still on its way. It picks from the
        # tracker's pending targets (bounded by the belt between the cameras), woken by each admission.
        self._prepare_wake = threading.Event()
        # Triggered, not yet grabbed: (targets, trigger time), in trigger order.
        self._grabs: queue.Queue[tuple[list[TrackedTarget], float] | None] = queue.Queue()
        self._threads: list[threading.Thread] = []
        self._waiting: list[RecognitionTarget] = []  # claimed before the first encoder sample
        self._trigger_times: dict[str, float] = {}
        self._lock = threading.Lock()
        self._in_flight = 0
        # Status and faults (status thread; the event set is filled from any thread under _lock).
        rmap = load_register_map(config.plc.modbus.register_map)
        self.status_bits = StatusBits(rmap)
        self._map_version = rmap.version
        self._wire_counters = wire_counters(rmap)  # the counters the map puts on the wire (count_*)
        self._last_error = LastError(ErrorCodes(rmap))  # appliance_error; under _error_lock
        self._error_lock = threading.Lock()
        self._faults = FaultLatch()
        self._fault_events: set[str] = set()
        self._words = self.status_bits.words((), ())
        self._belt_state: BeltState = "no_data"
        self._camera_ok = True
        self._ready = False
        self._started_at = 0.0
        self._last_command: int | None = None
        self._last_held = False
        self._seen_errors: dict[str, int] = {}
        self._spool_ok = True
        self._next_spool_check = 0.0
        self._recovered: set[str] = set()  # ids the spool handed back after a crash
        self._beats: dict[str, float] = {}  # pipeline thread -> last time round its loop
        self._busy: dict[str, str] = {}  # pipeline thread -> what it is doing now (health document)
        self._written_at: dict[str, float] = {}
        self.metrics = MetricsRegistry()
        self._build_metrics()
        self.telemetry: MqttTelemetry | None = None  # telemetry.mqtt.url set: events and status to the broker
        if config.telemetry.mqtt.url:
            from appliance.service.telemetry import MqttTelemetry  # paho only where MQTT is configured

            self.telemetry = MqttTelemetry(config.telemetry.mqtt, status=lambda: self.health()[1])
            self.telemetry.add_metrics(self.metrics)
            self.add_listener(self.telemetry.on_event)
        self.opcua: ServiceOpcUa | None = None  # opcua.endpoint set: the read-only OPC UA server for SCADA
        if config.opcua.endpoint:
            from appliance.service.opcua import ServiceOpcUa  # asyncua only where OPC UA is configured

            self.opcua = ServiceOpcUa(self)
            self.add_listener(self.opcua.on_event)

    def journal_path(self) -> Path | None:
        """Where the PLC link journals (None: journal disabled)."""
        if not self.config.plc.journal:
            return None
        return self.config.state_dir / f"plc-{self.config.plc.backend}-journal.jsonl"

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
        sys.setswitchinterval(self.config.service.gil_switch_interval_ms / 1e3)
        self._recovered = set(self.spool.recover())
        if self.telemetry is not None:
            self.telemetry.start()
        if self.opcua is not None:
            self.opcua.start()
        if self._camera is None:
            self._camera = open_camera(self.config.camera)
        else:
            self._camera.open()
        if self._encoder is None:
            self._encoder = open_encoder(self.config.encoder)
        if self._plc is None:
            self._plc = open_plc_link(self.config.plc, journal_path=self.journal_path())
        self._feed_encoder_from_plc_server()
        self._plc.add_listener(self._on_delivery)
        self._plc.start()
        # The encoder first: its samples come while the locator warms up, so that no target is claimed before the
        # belt's position is known (a claimed target would wait, and reach the camera late).
        self._beats["encoder"] = time.monotonic()
        encoder_thread = threading.Thread(target=self._encoder_loop, name="gangue-encoder", daemon=True)
        encoder_thread.start()
        self._threads.append(encoder_thread)
        t0 = time.perf_counter()
        self.locator.warm_up()
        log.info("locator %s warmed up in %.0f ms", self.locator.backend_name, (time.perf_counter() - t0) * 1e3)
        give_up = time.monotonic() + FIRST_SAMPLE_WAIT_S
        while self.track.latest() is None and time.monotonic() < give_up and not self._stop.is_set():
            time.sleep(0.01)
        now = time.monotonic()
        self._log_belt_state(self._belt_state_at(now), now)  # READY's status then knows the first sample
        self._ready = True
        self._started_at = time.monotonic()
        workers = [(name, partial(self._locate_loop, name)) for name in self._locate_workers]
        loops: list[tuple[str, Callable[[], None]]] = [
            ("control", self._control_loop),
            ("grab", self._grab_loop),
            *workers,
            ("prepare", self._prepare_loop),
            ("status", self._status_loop),
            ("disk", self._disk_loop),
        ]
        for name, _ in loops:
            self._beats[name] = self._started_at
        for name, fn in loops:
            th = threading.Thread(target=fn, name=f"gangue-{name}", daemon=True)
            th.start()
            self._threads.append(th)
        log.info("service started")

    def _feed_encoder_from_plc_server(self) -> None:
        """The ``plc_server`` encoder takes every write of ``encoder_count`` into the PLC link's Modbus server."""
        enc = self._encoder
        if not isinstance(enc, PlcServerEncoder):
            return
        from drivers.plc.modbus import ModbusPlcLink  # pymodbus: only with a Modbus link
        from drivers.plc.modbus_server import ModbusServerTransport

        transport = self._plc.transport if isinstance(self._plc, ModbusPlcLink) else None
        if not isinstance(transport, ModbusServerTransport):
            raise EncoderError(
                "encoder.backend plc_server needs the PLC link to be the appliance's Modbus server "
                "(plc.backend modbus, plc.modbus.role server)",
                backend=enc.backend_name,
            )
        enc.listen_to(transport)
        log.info(
            "encoder: the PLC's writes of encoder_count into the appliance's %s, stamped at their arrival "
            "(uncertain by encoder.plc_write_latency_s %g ms, and by what each arrives late)",
            transport.where,
            enc.settings.plc_write_latency_s * 1e3,
        )

    def stop_claiming(self) -> None:
        """Stop taking new recognition targets; those already claimed are still processed."""
        self._claiming.clear()

    def idle(self) -> bool:
        """True when no claimed target is pending, captured or being located."""
        with self._lock:
            busy = self._in_flight or self._waiting
        return not busy and not self.tracker.pending() and self._jobs.empty()

    def stop(self, drain_timeout_s: float = 10.0) -> None:
        """Graceful stop: no new claims, finish what is in flight, flush the PLC outbox.

        ``drain_timeout_s = 0`` stops at once, as a crash would (the demo's appliance-restart fault):
        captures not yet located stay claimed in the spool, and what the PLC link holds stays in its
        journal; the next start takes both over.
        """
        self.stop_claiming()
        t0 = time.monotonic()
        deadline = t0 + drain_timeout_s
        if drain_timeout_s > 0:
            log.info("stopping: claims stopped; draining %s", self._pending_summary())
        while time.monotonic() < deadline and not self.idle():
            time.sleep(0.02)
        drained = self._plc is None or self._plc.wait_idle(max(0.0, deadline - time.monotonic()))
        if drain_timeout_s > 0:
            if drained and self.idle():
                took = time.monotonic() - t0
                log.info("drained in %.2f s: every target in flight finished, PLC outbox flushed", took)
            else:
                log.warning(
                    "drain timed out after %.1f s; left for the next start (spool claimed/, journal): %s",
                    drain_timeout_s,
                    self._pending_summary(),
                )
        self._stop.set()
        for _ in self._locate_workers:
            self._jobs.put(None)
        self._prepare_wake.set()
        self._grabs.put(None)
        for th in self._threads:
            th.join(timeout=5.0)
        for dev in (self._plc, self._camera, self._encoder):
            if dev is not None:
                dev.shutdown()
        if self.telemetry is not None:
            self.telemetry.stop()
        if self.opcua is not None:
            self.opcua.stop()  # after the drain: the final counts
        # Captures and targets left undone stay claimed in the spool (the next start takes them over);
        # let go of their frames and images now rather than whenever this object is collected.
        for q in (self._jobs, self._grabs):
            while True:
                try:
                    q.get_nowait()
                except queue.Empty:
                    break
        self.tracker.take_expired(float("inf"))
        log.info("service stopped: %s", dict(self.counters))

    def _pending_summary(self) -> str:
        with self._lock:
            waiting, in_flight = len(self._waiting), self._in_flight
        parts = [
            f"{len(self.tracker.pending()) + waiting} claimed on their way to the camera",
            f"{in_flight} being located",
        ]
        if self._plc is not None:
            st = self._plc.stats()
            parts.append(f"PLC outbox {st.queued} queued, {st.in_flight} written and not acknowledged")
        return ", ".join(parts)

    # -- events -------------------------------------------------------------------------------
    def _emit(self, kind: str, target_id: str, **data: Any) -> None:
        self.counters[kind] += 1
        self._count_reason(kind, data)
        self._count_metrics(kind, data)
        event = TargetEvent(kind, target_id, time.monotonic(), data)
        for cb in self._listeners:
            cb(event)

    def _on_delivery(self, ev: DeliveryEvent) -> None:
        data: dict[str, Any] = {"seq": ev.seq}
        if ev.replayed:
            data["replayed"] = True
            data["grasp"] = ev.target  # located before the restart: this run's listeners have not seen its pose
        tid = ev.target.target_id
        trig = self._trigger_times.get(tid)
        if trig is not None:
            data["latency_ms"] = (ev.host_time - trig) * 1000.0
            if ev.kind == "written":
                self._m_stage.observe(ev.host_time - trig, "write")
        if ev.kind == "written":
            self._written_at[tid] = ev.host_time
        else:
            self._trigger_times.pop(tid, None)
            written = self._written_at.pop(tid, None)
            if ev.kind == "acked" and written is not None:
                self._m_stage.observe(max(0.0, ev.host_time - written), "ack")
        if ev.kind == "dropped":
            data["reason"] = ev.reason
            self.counters[f"dropped_{ev.reason}"] += 1
            self._fault_event("targets_dropped")
            fields = {"TARGET_ID": tid, "TARGET_EVENT": "dropped", "REASON": ev.reason}  # journal fields
            log.warning("target %s dropped by the PLC link: %s", tid, ev.reason, extra=fields)
        else:
            note = " (replayed from the journal)" if ev.replayed else ""
            event = {"TARGET_ID": tid, "TARGET_EVENT": ev.kind, "SEQ": str(ev.seq)}
            log.info("target %s %s seq=%d%s", tid, ev.kind, ev.seq, note, extra=event)
        self._emit(ev.kind, ev.target.target_id, **data)

    # -- status -------------------------------------------------------------------------------
    def _fault_event(self, name: str) -> None:
        with self._lock:
            self._fault_events.add(name)

    def status(self) -> StatusWords:
        """The status word and latched faults last written to the PLC (names and words)."""
        with self._lock:
            return self._words

    @property
    def belt_state(self) -> BeltState:
        return self._belt_state

    def _disk_loop(self) -> None:
        while True:
            self._beat("disk")
            try:
                self.disk.check(time.monotonic())
            except Exception:  # the disk watch must never take the service down
                log.exception("disk check failed")
            if self._stop.wait(DISK_PERIOD_S):
                return

    def _status_loop(self) -> None:
        while not self._stop.wait(STATUS_PERIOD_S):
            self._beat("status")
            try:
                self.update_status(time.monotonic())
            except Exception:  # the status must never take the service down
                log.exception("status update failed")

    def update_status(self, now: float) -> StatusWords:
        """Compute status and faults now, apply a reset_faults edge, write both through the PLC link."""
        state = self._belt_state_at(now)
        self._log_belt_state(state, now)
        plc = self.plc
        stats = plc.stats()
        conditions: set[str] = set()
        stale_s = self.config.tracking.encoder_stale_s
        if state == "stale" or (state == "no_data" and now - self._started_at > stale_s):
            conditions.add("encoder")
        if not self._camera_ok:
            conditions.add("camera")
        if self.journal_path() is not None and not stats.journal_ok:
            conditions.add("journal")
        if now >= self._next_spool_check:
            self._next_spool_check = now + 1.0
            ok = os.access(self.spool.root, os.R_OK | os.W_OK | os.X_OK)
            if ok != self._spool_ok:
                level = logging.INFO if ok else logging.ERROR
                log.log(level, "spool %s %s", self.spool.root, "readable again" if ok else "unreadable")
            self._spool_ok = ok
        if not self._spool_ok:
            conditions.add("spool")
        if self.disk.low:
            conditions.add("disk")
        if self.stalled(now):
            conditions.add("stalled")
        if stats.protocol_mismatch:
            conditions.add("protocol")
        enc_counters = self._encoder.counters() if self._encoder is not None else {}
        for key, value, fault in (
            ("link_bus_errors", stats.bus_errors, "can_bus"),
            ("encoder_bus_errors", enc_counters.get("bus_errors", 0), "can_bus"),
            ("journal_errors", stats.journal_errors, "journal"),
            ("spool_write_errors", self.spool.write_errors, "disk"),
        ):
            if value > self._seen_errors.get(key, 0):
                self._fault_event(fault)
            self._seen_errors[key] = value
        cmd = plc.plc_command
        reset_edge = self.status_bits.command_bit(cmd, "reset_faults") and not self.status_bits.command_bit(
            self._last_command, "reset_faults"
        )
        self._last_command = cmd
        if stats.held != self._last_held:
            if stats.held:
                log.warning("PLC enable = 0: delivery held (targets are still located and queued)")
            else:
                log.info("PLC enable = 1: delivery resumed")
            self._last_held = stats.held
        with self._lock:
            events, self._fault_events = self._fault_events, set()
        before = frozenset(self._faults.latched)
        faults = self._faults.update(conditions, events, reset_edge)
        with self._error_lock:
            error_code = self._last_error.update(self._faults.raised(before), reset_edge, faults)
        status = {
            name
            for name, on in (
                ("running", stats.connected),
                ("ready", self._ready),
                ("encoder_ok", state in ("stopped", "running")),
                ("camera_ok", self._camera_ok),
                ("fault", bool(faults)),
                ("belt_moving", state == "running"),
                ("delivery_held", stats.held),
                ("overload", now - self._last_overload < OVERLOAD_HOLD_S),
            )
            if on
        }
        words = self.status_bits.words(status, faults)
        plc.set_status(words.status, words.faults)
        plc.set_counters(error_code, {name: self.counters[name] for name in self._wire_counters})
        with self._lock:
            self._words = words
        return words

    def _belt_state_at(self, now: float) -> BeltState:
        tr = self.config.tracking
        return self.track.state(now, tr.encoder_stale_s, tr.stopped_below_mm_s * self.calibration.counts_per_mm)

    def _log_belt_state(self, state: BeltState, now: float) -> None:
        old, self._belt_state = self._belt_state, state
        if state == old:
            return
        tr = self.config.tracking
        if state == "stale":
            last = self.track.latest()
            age = now - last[0] if last else float("nan")
            log.error("encoder link dead: no sample for %.2fs (stale, not a stopped belt)", age)
        elif state == "stopped":
            log.warning("belt stopped: encoder samples fresh, speed below %g mm/s", tr.stopped_below_mm_s)
        elif state == "running":
            log.info("belt running (encoder %s)", "back" if old == "stale" else "ok")

    # -- threads ------------------------------------------------------------------------------
    def _encoder_loop(self) -> None:
        assert self._encoder is not None
        period = 1.0 / self.config.encoder.poll_hz
        next_t = time.monotonic()
        failures = 0
        while not self._stop.is_set():
            self._beat("encoder")
            try:
                self.track.add(self._encoder.read())
                if failures:
                    log.info("encoder link back after %d failed reads", failures)
                failures = 0
            except EncoderError as exc:
                failures += 1
                if failures == 1 or failures % 100 == 0:
                    kind = "stale (no fresh encoder data)" if isinstance(exc, EncoderStaleError) else "failed"
                    log.error("encoder read %s (%d in a row): %s", kind, failures, exc)
                if not self._encoder.self_paced:  # else the source backs off itself
                    self._stop.wait(min(1.0, period * failures))
            if self._encoder.self_paced:
                continue  # the source waits for its next sample itself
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
            self._beat("control")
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
            log.info(
                "target %s claimed class=%s count=%d", target.target_id, target.class_name, target.encoder_count,
                extra={"TARGET_ID": target.target_id, "TARGET_EVENT": "claimed"},
            )  # fmt: skip
            self._emit("claimed", target.target_id, target=weakref.ref(target))
            with self._lock:
                self._waiting.append(target)

    def _admit_waiting(self, now: float) -> None:
        if self.track.latest() is None:
            return
        with self._lock:
            waiting, self._waiting = self._waiting, []
        for target in waiting:
            self.tracker.add(target, now)
        if waiting:
            self._prepare_wake.set()

    def _capture(self, due: list[TrackedTarget]) -> None:
        """Trigger now (control thread); the grab thread takes the frame. With the locator
        max_queued_captures behind, the targets are refused instead (overload), before any work."""
        behind = self._jobs.qsize() + self._grabs.qsize()
        if behind >= self.config.service.max_queued_captures:
            for t in due:
                self._refuse(t.target.target_id, "overload", f"{behind} captures already wait for the locator")
            return
        with self._lock:
            self._in_flight += len(due)
        try:
            trigger_time = self.camera.trigger()
        except CameraError as exc:
            self._camera_failed(due, exc)
            return
        self._grabs.put((due, trigger_time))

    def _camera_failed(self, due: list[TrackedTarget], exc: CameraError) -> None:
        if self._camera_ok:
            log.error("sorting camera failing: %s", exc)
        self._camera_ok = False
        for t in due:
            self._fail(t.target.target_id, f"camera: {exc}")
        with self._lock:
            self._in_flight -= len(due)

    def _grab_loop(self) -> None:
        while True:
            self._beat("grab")
            try:
                item = self._grabs.get(timeout=IDLE_BEAT_S)
            except queue.Empty:
                continue
            if item is None or self._stop.is_set():
                return  # stopped: what was not grabbed stays claimed in the spool for the next start
            due, trigger_time = item
            self._busy["grab"] = ",".join(t.target.target_id for t in due)
            try:
                frame = self.camera.grab()
            except CameraError as exc:
                self._camera_failed(due, exc)
                continue
            finally:
                self._busy.pop("grab", None)
            if not self._camera_ok:
                log.info("sorting camera answers again")
            self._camera_ok = True
            grabbed = time.monotonic()
            self._m_stage.observe(max(0.0, grabbed - trigger_time), "capture")
            for t in due:
                self._trigger_times[t.target.target_id] = trigger_time
                self._emit("triggered", t.target.target_id, frame_id=frame.frame_id)
            self._queue_capture(frame, due, trigger_time, grabbed)

    def _frame_count(self, frame: Frame) -> float | None:
        """The unwrapped encoder count at the frame's exposure, from the samples around it (waiting briefly
        for the one after it); None when there are no two within tracking.max_count_gap_s whose timestamps
        are certain to encoder.max_sample_uncertainty_mm of belt travel."""
        gap = self.config.tracking.max_count_gap_s
        max_error = self.config.encoder.max_sample_uncertainty_mm * self.calibration.counts_per_mm
        give_up = frame.host_time + gap + COUNT_WAIT_EXTRA_S
        while True:
            count = self.track.count_between_samples(frame.host_time, gap, max_error)
            if count is not None or time.monotonic() >= give_up or self._stop.is_set():
                return count
            time.sleep(0.001)

    def _queue_capture(self, frame: Frame, due: list[TrackedTarget], trigger_time: float, grabbed: float) -> None:
        """Grab thread: fix the frame's count, refuse what cannot be done in time, queue the rest."""
        count = self._frame_count(frame)
        keep: list[TrackedTarget] = []
        if count is None:
            gap = self.config.tracking.max_count_gap_s
            for t in due:
                detail = (
                    f"no encoder samples within {gap:g} s around the exposure of frame {frame.frame_id} with "
                    f"timestamps certain to {self.config.encoder.max_sample_uncertainty_mm:g} mm of belt travel"
                )
                self._refuse(t.target.target_id, "stale_encoder", detail)
        else:
            deadline = frame.host_time + self.config.plc.max_target_age_s
            per_target = self._locate_time.value / self._locating_threads()  # the threads share the queue
            with self._lock:
                ahead = self._queued_targets
            for t in due:
                done_at = time.monotonic() + (ahead + len(keep) + 1) * per_target
                if done_at > deadline:
                    detail = f"{ahead + len(keep)} targets ahead at {per_target:.3f} s each: done after its deadline"
                    self._refuse(t.target.target_id, "overload", detail)
                else:
                    keep.append(t)
        with self._lock:
            self._in_flight -= len(due) - len(keep)
            self._queued_targets += len(keep)
        if keep:
            assert count is not None
            self._jobs.put(_Capture(frame, keep, trigger_time, grabbed, count, deadline))
            self._prepare_wake.set()  # the prepare thread takes it if the locate workers are busy

    def _refuse(self, target_id: str, reason: str, detail: str) -> None:
        """A target not located on purpose (``REFUSALS``): failed/ with the reason, counted, never written."""
        if reason == "overload":
            self._last_overload = time.monotonic()
        self.counters[f"refused_{reason}"] += 1
        self._fail(target_id, f"{reason}: {detail}", emit=False)
        self._emit("failed", target_id, reason=reason, detail=detail)

    def _prepare_loop(self) -> None:
        while True:
            self._beat("prepare")
            if self._stop.is_set():
                return
            self._prepare_wake.clear()
            if self._take_waiting_capture():
                continue
            tracked = self._next_to_prepare(time.monotonic())
            if tracked is None:
                self._prepare_wake.wait(IDLE_BEAT_S)
                continue
            self._busy["prepare"] = tracked.target.target_id
            t0 = time.monotonic()
            try:
                prepared = self.locator.prepare(
                    tracked.target.image,
                    tracked.target.polygon,
                    self._yield_to_sorting,
                    self.capture_scale_hint(tracked),
                )
                if tracked.prepared is None:  # else the capture was quicker, inline
                    tracked.prepared = prepared
                self._prepare_time.add(time.monotonic() - t0)
            except Exception:  # the capture will try again and fail the target with the reason
                tracked.prepare_failed = True
                tid = tracked.target.target_id
                log.exception("target %s: preparing recognition features failed", tid, extra={"TARGET_ID": tid})
            finally:
                self._busy.pop("prepare", None)

    def _next_to_prepare(self, now: float) -> TrackedTarget | None:
        """The unprepared pending target nearest the trigger line that a preparation can still finish for
        before it gets there (those nearer are left to their capture)."""
        todo = [t for t in self.tracker.pending() if t.prepared is None and not t.prepare_failed]
        if not todo or self.track.latest() is None:
            return None
        count = self.track.count_at(now)
        speed = self._speed_mm_s()
        best: tuple[float, TrackedTarget] | None = None
        for t in todo:
            x = self.tracker.predicted_xy(t, count)[0]
            if speed > 0 and (self.tracker.trigger_line_mm - x) / speed < self._prepare_time.value:
                continue
            if best is None or x > best[0]:
                best = (x, t)
        return best[1] if best else None

    def _yield_to_sorting(self) -> None:
        """Between two units of a preparation: where a locate call keeps more than one core busy, wait while a
        capture is queued or being matched (at most PREPARE_YIELD_MAX_S), so that sorting-time matching gets
        them all. A preparation is needed only when its rock reaches the camera, seconds later; a capture is
        needed now. With one core per call the two run side by side: waiting would leave a core idle."""
        if self.locator.cores_per_call <= 1:
            return
        deadline = time.monotonic() + PREPARE_YIELD_MAX_S
        while (self._locating() or not self._jobs.empty()) and not self._stop.is_set():
            if time.monotonic() >= deadline:
                return
            self._beat("prepare")
            time.sleep(0.002)

    def _locating_threads(self) -> int:
        """Threads that take captures off the queue: the locate workers, and the prepare thread when it helps."""
        helps = self.config.service.prepare_thread_locates and self.locator.cores_per_call <= 1
        return len(self._locate_workers) + int(helps)

    def _locating(self) -> bool:
        """Whether a locate worker is on a target now."""
        return any(self._busy.get(name) for name in self._locate_workers)

    def _locate_loop(self, name: str) -> None:
        while True:
            self._beat(name)
            try:
                job = self._jobs.get(timeout=IDLE_BEAT_S)
            except queue.Empty:
                continue
            if job is None or self._stop.is_set():
                # Stopped (after the drain, if any): what is left stays claimed in the spool and is
                # returned to the inbox at the next start, as after a crash.
                return
            self._locate_job(name, job)

    def _take_waiting_capture(self) -> bool:
        """Prepare thread: locate a capture that waits for a locate worker, if there is one (True when it did).
        A capture is needed now, a preparation only when its rock reaches the camera; a target left
        unprepared is prepared by its capture, so the two cores both serve the sorting-time path when it is
        the one behind."""
        if not self.config.service.prepare_thread_locates or self.locator.cores_per_call > 1:
            return False
        if not all(self._busy.get(name) for name in self._locate_workers):
            return False  # a locate worker is free: the capture is its
        try:
            job = self._jobs.get_nowait()
        except queue.Empty:
            return False
        if job is None:  # a locate worker's stop: it is theirs
            self._jobs.put(None)
            return False
        self._locate_job("prepare", job)
        return True

    def _locate_job(self, name: str, job: _Capture) -> None:
        self._m_stage.observe(max(0.0, time.monotonic() - job.grabbed_at), "queue")
        for tracked in job.targets:
            self._beat(name)
            tid = tracked.target.target_id
            self._busy[name] = tid
            t0 = time.monotonic()
            try:
                if t0 + self._locate_time.value > job.deadline:
                    self._refuse(tid, "overload", "it could not be located before its deadline")
                else:
                    self._locate_one(job, tracked)
                    self._locate_time.add(time.monotonic() - t0)
            except Exception as exc:  # a bug on one target must not kill the pipeline
                log.exception("target %s: locate failed", tid, extra={"TARGET_ID": tid})
                self._fault_event("locator")
                self._fail(tid, f"internal error: {exc}")
            finally:
                self._busy.pop(name, None)
                with self._lock:
                    self._in_flight -= 1
                    self._queued_targets -= 1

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
        return self._scale_hint_at(tracked, self.tracker.predicted_xy(tracked, count))

    def capture_scale_hint(self, tracked: TrackedTarget) -> float | None:
        """The scale hint where the target will be captured (its predicted centre on the trigger line): what
        its recognition features are prepared for, before the rock reaches the camera."""
        return self._scale_hint_at(tracked, (self.tracker.trigger_line_mm, tracked.target.belt_xy_mm[1]))

    def _scale_hint_at(self, tracked: TrackedTarget, belt_xy_mm: tuple[float, float]) -> float | None:
        rec = tracked.target.extra.get("mm_per_px", self.calibration.recognition_mm_per_px)
        if not isinstance(rec, int | float) or rec <= 0:
            return None
        return float(rec) / self.geometry.mm_per_px_at(belt_xy_mm)

    def _locate_one(self, job: _Capture, tracked: TrackedTarget) -> None:
        target, frame, count = tracked.target, job.frame, job.count
        h, w = frame.image.shape[:2]
        box = self.search_box(tracked, count, (w, h))
        hint = self.scale_hint(tracked, count)
        # What the live view shows (weak references: a listener that keeps events keeps no frame, and no copy).
        seen: dict[str, Any] = {"image": weakref.ref(frame.image), "box": box}
        prepared = tracked.prepared
        if prepared is None:
            prepared = tracked.prepared = self.locator.prepare(target.image, target.polygon, scale_hint=hint)
        t_match = time.monotonic()
        result: LocateResult = self.locator.locate_prepared(prepared, frame.image, box, hint)
        self._m_stage.observe(time.monotonic() - t_match, "match")
        if not result.found or result.polygon is None:
            self._not_found(target.target_id, str(result.reason), result.inliers, result.detail, **seen)
            return
        pose: GraspPose = self.geometry.grasp_from_polygon(result.polygon, result.axis)
        predicted = self.tracker.predicted_xy(tracked, count)
        shift = float(np.hypot(pose.x_mm - predicted[0], pose.y_mm - predicted[1]))
        if shift > self.config.tracking.search_margin_mm:
            # The match lies farther from the prediction than a rock moves between the cameras: a neighbour.
            seen["polygon"] = result.polygon
            self._not_found(target.target_id, "far_from_prediction", result.inliers, f"{shift:.0f} mm off", **seen)
            return
        if time.monotonic() > job.deadline - WRITE_MARGIN_S:
            self._refuse(target.target_id, "overload", "located too near its deadline to be written before the robot")
            return
        grasp = GraspTarget(
            target_id=target.target_id,
            x_mm=pose.x_mm,
            y_mm=pose.y_mm,
            angle_deg=pose.angle_deg,
            length_mm=pose.length_mm,
            width_mm=pose.width_mm,
            class_code=target.class_code,
            encoder_count=self.track.wrap(count),
            captured_at=time.time() - (time.monotonic() - frame.host_time),  # wall clock: survives restarts
        )
        log.info(
            "target %s located x=%.1f y=%.1f angle=%.1f inliers=%d match_ms=%.1f%s",
            target.target_id,
            pose.x_mm,
            pose.y_mm,
            pose.angle_deg,
            result.inliers,
            result.timings_ms.get("total", 0),
            " by the second opinion" if result.second_opinion else "",
            extra={"TARGET_ID": target.target_id, "TARGET_EVENT": "located"},
        )
        self._emit(
            "located",
            target.target_id,
            grasp=grasp,
            inliers=result.inliers,
            second_opinion=result.second_opinion,
            timings_ms=result.timings_ms,
            predicted_xy=predicted,
            polygon=result.polygon,
            **seen,
        )
        recovered = target.target_id in self._recovered
        self._recovered.discard(target.target_id)
        if not self.plc.submit(grasp, recovered=recovered):
            # Known to the link (journal): handed over before a crash, the spool returned the pair.
            self.counters["duplicate_submit"] += 1
            log.warning(
                "target %s was handed to the PLC link before; not sent again", target.target_id,
                extra={"TARGET_ID": target.target_id},
            )  # fmt: skip
        self.spool.finish(target.target_id, ok=True)

    def _not_found(self, target_id: str, reason: str, inliers: int, detail: str = "", **seen: Any) -> None:
        self._emit("not_found", target_id, reason=reason, inliers=inliers, **seen)
        note = f", {detail}" if detail else ""
        self._fail(target_id, f"not found: {reason} (inliers {inliers}{note})", emit=False)

    def _fail(self, target_id: str, reason: str, emit: bool = True) -> None:
        self._recovered.discard(target_id)
        self._trigger_times.pop(target_id, None)  # never delivered: no latency to measure
        self.spool.finish(target_id, ok=False, reason=reason)
        if emit:
            self._emit("failed", target_id, reason=reason)

    # -- progress, health and metrics -----------------------------------------------------------
    def _beat(self, name: str) -> None:
        self._beats[name] = time.monotonic()

    def progress(self, now: float | None = None) -> dict[str, float]:
        """Seconds since each pipeline thread, and the PLC link's (``plc-link``, inf once it has died), last
        came round its loop (empty before start)."""
        now = time.monotonic() if now is None else now
        out = {name: max(0.0, now - t) for name, t in self._beats.items()}
        link_age = self._plc.thread_age_s(now) if self._plc is not None and self._beats else None
        if link_age is not None:
            out[LINK_THREAD] = link_age
        return out

    def stalled(self, now: float | None = None) -> list[str]:
        """Pipeline threads and the PLC link's that are hung (no beat for watchdog_stall_s) or have died."""
        if not self._ready or self._stop.is_set():
            return []
        limit = self.config.service.watchdog_stall_s
        out = [name for name, age in self.progress(now).items() if age > limit]
        out += [th.name.removeprefix("gangue-") for th in self._threads if not th.is_alive()]
        return sorted(set(out))

    def links_up(self) -> bool:
        """PLC link connected and a fresh encoder sample (the readiness condition besides the models)."""
        last = self.track.latest()
        fresh = last is not None and time.monotonic() - last[0] < self.config.tracking.encoder_stale_s
        return self._plc is not None and self._plc.stats().connected and fresh

    def degraded(self) -> list[str]:
        """What works less than it should, in words (STATUS line, /health); empty when all is well."""
        out: list[str] = []
        if not self._ready:
            return ["starting"]
        if self._plc is not None and not self._plc.stats().connected:
            out.append("PLC link down")
        elif self._plc is not None and self._plc.stats().protocol_mismatch:
            st = self._plc.stats()
            out.append(
                f"PLC holds protocol_version {st.protocol_version}, the register map is version {self._map_version}: "
                "no target is written"
            )
        if self._belt_state in ("stale", "no_data"):
            out.append(f"encoder {'link dead' if self._belt_state == 'stale' else 'no data'}")
        if not self._camera_ok:
            out.append("camera failing")
        if self._plc is not None and self.journal_path() is not None and not self._plc.stats().journal_ok:
            out.append("journal not writable")
        if not self._spool_ok:
            out.append("spool unreadable")
        if self.disk.low:
            out.append(f"disk space low, not claiming: {self.disk.low}")
        return out

    def health(self) -> tuple[bool, dict[str, Any]]:
        """(healthy, the JSON health document of ``GET /health``)."""
        now = time.monotonic()
        stalled, degraded = self.stalled(now), self.degraded()
        words = self.status()
        doc: dict[str, Any] = {
            "status": "hung" if stalled else ("degraded" if degraded else "ok"),
            "ready": self._ready,
            "claiming": self._claiming.is_set(),
            "uptime_s": round(now - self._started_at, 3) if self._started_at else 0.0,
            "locator": self.locator.backend_name,
            "degraded": degraded,
            "stalled_threads": stalled,
            "thread_age_s": {k: round(v, 3) for k, v in self.progress(now).items()},
            "busy": dict(self._busy),
            "belt": {"state": self._belt_state, "speed_mm_s": round(self._speed_mm_s(), 2)},
            "camera_ok": self._camera_ok,
            "disk": {
                "free_bytes": dict(self.disk.free),
                "low": self.disk.low,
                "claims_paused": bool(self.spool.claims_paused),
                "spool_write_errors": self.spool.write_errors,
            },
            "status_bits": sorted(words.status_bits),
            "fault_bits": sorted(words.fault_bits),
            "error": self._error_doc(),
            "counters": dict(self.counters),
        }
        if self.telemetry is not None:
            doc["telemetry"] = self.telemetry.stats()
        if self.opcua is not None:
            doc["opcua"] = self.opcua.server.stats()
        if self._plc is not None:
            st = self._plc.stats()
            doc["plc"] = {
                "backend": self.config.plc.backend,
                "connected": st.connected,
                "queued": st.queued,
                "in_flight": st.in_flight,
                "written": st.written,
                "acked": st.acked,
                "dropped": st.dropped,
                "reconnects": st.reconnects,
                "held": st.held,
                "journal_ok": st.journal_ok,
                "replayed": st.replayed,
                "protocol_version": st.protocol_version,
            }
        return not stalled and not degraded, doc

    def _error_doc(self) -> dict[str, Any]:
        """The ``appliance_error`` the PLC reads: its code and name."""
        with self._error_lock:
            return {"code": self._last_error.code, "name": self._last_error.name}

    def stage_means_ms(self) -> dict[str, float]:
        """Mean latency per stage since start, milliseconds (soak summary)."""
        return {k[0]: round(mean * 1000.0, 1) for k, (n, mean) in self._m_stage.means().items() if n}

    def _speed_mm_s(self) -> float:
        if self.track.latest() is None:
            return 0.0
        return self.track.speed_counts_per_s() / self.calibration.counts_per_mm

    def _build_metrics(self) -> None:
        m = self.metrics
        self._m_events = m.add(
            CounterMetric("gangue_targets_total", "Target events by kind", ["event"], [(k,) for k in EVENT_KINDS])
        )
        self._m_not_found = m.add(
            CounterMetric("gangue_targets_not_found_total", "Targets the locator did not find, by reason", ["reason"])
        )
        self._m_failed = m.add(
            CounterMetric(
                "gangue_targets_failed_total",
                "Targets moved to failed/ (other than not found), by kind of reason; overload and stale_encoder "
                "are the targets refused on purpose (no time left before the robot; no trusted encoder count)",
                ["reason"],
                [(r,) for r in REFUSALS],
            )
        )
        self._m_dropped = m.add(
            CounterMetric(
                "gangue_targets_dropped_total",
                "Located targets the PLC link dropped, by reason",
                ["reason"],
                [("outbox_full",), ("too_old",)],
            )
        )
        self._m_stage = m.add(
            HistogramMetric(
                "gangue_stage_latency_seconds",
                "Latency per stage: capture (trigger to frame), queue (frame to matching), match, write "
                "(trigger to data-valid written), ack (written to acknowledged)",
                LATENCY_BUCKETS,
                ["stage"],
                [(s,) for s in STAGES],
            )
        )
        self._m_inliers = m.add(
            HistogramMetric("gangue_match_inliers", "Verified homography inliers of located targets", INLIER_BUCKETS)
        )
        # A rising share found by the second opinion says the images got harder for the networks (light, dust,
        # a dirty lens) before targets start to be missed.
        self._m_located_by = m.add(
            CounterMetric(
                "gangue_targets_located_total",
                "Located targets by who found them: primary (the configured matching) or second_opinion",
                ["by"],
                [("primary",), ("second_opinion",)],
            )
        )

        def plc(attr: str) -> Callable[[], float]:
            return lambda: float(getattr(self.plc.stats(), attr))

        for name, attr, doc in (
            ("gangue_plc_link_up", "connected", "1 while the PLC link is connected"),
            ("gangue_plc_outbox_queued", "queued", "Targets waiting in the PLC outbox"),
            ("gangue_plc_in_flight", "in_flight", "Targets written to the PLC and not yet acknowledged"),
            ("gangue_plc_delivery_held", "held", "1 while the PLC holds delivery (enable = 0)"),
            ("gangue_plc_journal_ok", "journal_ok", "1 while the delivery journal is writable"),
        ):
            m.add(GaugeMetric(name, doc, plc(attr)))
        m.add(CallbackCounter("gangue_plc_reconnects_total", "PLC link reconnects since start", plc("reconnects")))
        m.add(
            CallbackCounter(
                "gangue_plc_journal_errors_total", "Journal write failures and corrupt lines", plc("journal_errors")
            )
        )
        m.add(
            GaugeMetric(
                "gangue_disk_free_bytes",
                "Free bytes on the spool's and the journal's (state_dir) file systems; below spool.min_free_mb: "
                "the disk fault bit and no new claims",
                lambda: {(fs,): float(self.disk.free[fs]) for fs in FILE_SYSTEMS if fs in self.disk.free},
                ["fs"],
            )
        )
        m.add(
            GaugeMetric(
                "gangue_spool_claims_paused",
                "1 while the spool claims nothing new (disk space low)",
                lambda: float(bool(self.spool.claims_paused)),
            )
        )
        m.add(
            CallbackCounter(
                "gangue_spool_write_errors_total",
                "Spool renames and .reason files that failed since start (the disk fault bit)",
                lambda: float(self.spool.write_errors),
            )
        )
        m.add(
            CallbackCounter(
                "gangue_spool_retention_deleted_files_total",
                "Files deleted from done/ and failed/ by retention since start",
                lambda: float(self.spool.pruned_files),
            )
        )
        m.add(
            GaugeMetric(
                "gangue_encoder_speed_meters_per_second",
                "Belt speed from the encoder",
                lambda: self._speed_mm_s() / 1e3,
            )
        )
        m.add(
            GaugeMetric(
                "gangue_belt_state",
                "Belt state (1 for the current one)",
                lambda: {(s,): float(s == self._belt_state) for s in ("no_data", "stale", "stopped", "running")},
                ["state"],
            )
        )
        m.add(GaugeMetric("gangue_ready", "1 once calibration and locator are loaded", lambda: float(self._ready)))
        m.add(GaugeMetric("gangue_camera_ok", "1 while the last capture worked", lambda: float(self._camera_ok)))
        m.add(
            GaugeMetric(
                "gangue_uptime_seconds",
                "Seconds since the pipeline started",
                lambda: time.monotonic() - self._started_at if self._started_at else 0.0,
            )
        )

        def bits(names: tuple[str, ...], attr: str) -> Callable[[], dict[LabelValues, float]]:
            return lambda: {(n,): float(n in getattr(self.status(), attr)) for n in names}

        status_bits = bits(STATUS_BITS, "status_bits")
        m.add(GaugeMetric("gangue_status_bit", "appliance_status bits written to the PLC", status_bits, ["bit"]))
        m.add(GaugeMetric("gangue_fault_bit", "Latched appliance_faults bits", bits(FAULT_BITS, "fault_bits"), ["bit"]))
        m.add(
            GaugeMetric(
                "gangue_pipeline_thread_age_seconds",
                "Seconds since each pipeline thread last came round its loop (watchdog input)",
                lambda: {(k,): v for k, v in self.progress().items()},
                ["thread"],
            )
        )

    def _count_reason(self, kind: str, data: dict[str, Any]) -> None:
        """Counters by reason (``failed_<kind>``, ``not_found_<reason>``) and the error code for the PLC."""
        if kind == "failed":
            reason = failure_kind(str(data.get("reason", "")))
            if reason not in REFUSALS:  # those count as refused_<reason>
                self.counters[f"failed_{reason}"] += 1
            fallback = None
        elif kind == "not_found":
            reason = str(data.get("reason") or NOT_FOUND_CODE)
            self.counters[f"not_found_{reason}"] += 1
            fallback = NOT_FOUND_CODE
        elif kind == "dropped":
            reason, fallback = str(data.get("reason", "")), None
        else:
            return
        with self._error_lock:
            self._last_error.note(reason, fallback=fallback)

    def _count_metrics(self, kind: str, data: dict[str, Any]) -> None:
        self._m_events.inc(kind)
        if kind == "not_found":
            self._m_not_found.inc(str(data.get("reason") or "unknown"))
        elif kind == "failed":
            self._m_failed.inc(failure_kind(str(data.get("reason", ""))))
        elif kind == "dropped":
            self._m_dropped.inc(str(data.get("reason") or "unknown"))
        elif kind == "located":
            self._m_inliers.observe(float(data.get("inliers", 0)))
            self._m_located_by.inc("second_opinion" if data.get("second_opinion") else "primary")
