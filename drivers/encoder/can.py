"""Belt encoder that is a CAN node: ENCODER_COUNT frames of ``config/gangue.dbc``, decoded by cantools.

A reader thread owns the bus and keeps the latest sample; ``read()`` hands it to the service's
encoder loop at ``encoder.poll_hz``. Each frame is timestamped on reception (python-can's message
timestamp, wall clock, mapped onto the monotonic clock the tracker uses). The counter is raw and
wraps modulo 2**32 (the tracker unwraps it).

Stale versus stopped: an encoder node on a stopped belt keeps sending frames (with the same count),
so ``read()`` still returns fresh samples and the tracker sees speed 0 ("stopped"); when no frame
arrived for ``encoder.can.timeout_s`` the link is dead and ``read()`` raises ``EncoderStaleError``
("stale"). Error frames are counted and logged; bus-off closes the bus and re-opens it with
exponential backoff; malformed ENCODER_COUNT frames are counted, logged and ignored.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import can

from appliance.base.backoff import Backoff
from appliance.base.errors import EncoderStaleError
from drivers.encoder.base import EncoderSample, EncoderSource
from drivers.encoder.settings import EncoderSettings
from drivers.plc.can import (
    BusDown,
    BusFactory,
    RateLimitedLog,
    check_interface,
    describe_error_frame,
    open_bus,
    shutdown_bus,
)
from drivers.plc.dbc import CAN_ERR_BUSOFF, EncoderCount, GangueDbc, MalformedFrameError, load_dbc

log = logging.getLogger("drivers.encoder.can")


def host_time_of(msg_timestamp: float, now_mono: float, now_wall: float) -> float:
    """A frame's wall-clock reception timestamp on the monotonic axis (receipt time if implausible)."""
    age = now_wall - msg_timestamp
    if not 0.0 <= age <= 1.0:
        return now_mono  # no timestamp, or a clock step: the moment we got it is the best we know
    return now_mono - age


class CanEncoder(EncoderSource):
    backend_name = "can"

    def __init__(
        self, settings: EncoderSettings, *, dbc: GangueDbc | None = None, bus_factory: BusFactory | None = None
    ) -> None:
        super().__init__(settings)
        self._cs = settings.can
        if bus_factory is None:
            check_interface(self._cs, self.backend_name)
        self._dbc = dbc if dbc is not None else load_dbc(self._cs.dbc, settings.modbus.register_map)
        self._frame_id = self._dbc.ids["ENCODER_COUNT"]
        self._extended = self._dbc.is_extended("ENCODER_COUNT")
        self._open_bus: BusFactory = bus_factory or open_bus
        self._state_lock = threading.Lock()
        self._latest: EncoderSample | None = None
        self._frames = self._malformed = self._bus_errors = self._reopens = 0
        self._stop = threading.Event()
        self._log_malformed = RateLimitedLog(log)
        self._log_bus_error = RateLimitedLog(log)
        self._thread = threading.Thread(target=self._run, name="encoder-can", daemon=True)
        self._thread.start()

    def counters(self) -> dict[str, int]:
        with self._state_lock:
            return {
                "frames": self._frames,
                "malformed": self._malformed,
                "bus_errors": self._bus_errors,
                "reopens": self._reopens,
            }

    def _read(self) -> EncoderSample:
        with self._state_lock:
            latest = self._latest
        if latest is None:
            raise EncoderStaleError("no ENCODER_COUNT frame received yet", backend=self.backend_name)
        age = time.monotonic() - latest.host_time
        if age > self._cs.timeout_s:
            raise EncoderStaleError(
                f"last ENCODER_COUNT frame {age:.3f}s ago (timeout {self._cs.timeout_s:g}s): encoder link dead",
                backend=self.backend_name,
            )
        return latest

    def _shutdown(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    # ------------------------------------------------------------------------------ reader thread

    def _run(self) -> None:
        cs = self._cs
        backoff = Backoff(cs.reopen_delay_s, cs.reopen_delay_max_s)  # resets on every frame received
        bus: Any = None
        opened_before = False
        try:
            while not self._stop.is_set():
                if bus is None:
                    try:
                        bus = self._open_bus(cs)
                    except (can.CanError, OSError, ValueError) as exc:
                        delay = backoff.next_wait()
                        log.warning("CAN bus %s/%s cannot be opened: %s; retry in %.2fs",
                                    cs.interface, cs.channel, exc, delay)  # fmt: skip
                        self._stop.wait(delay)
                        continue
                    if opened_before:
                        with self._state_lock:
                            self._reopens += 1
                    opened_before = True
                try:
                    msg = bus.recv(timeout=0.05)
                    if msg is not None:
                        self._on_frame(msg)
                        backoff.reset()
                except (BusDown, can.CanError, OSError) as exc:
                    delay = backoff.next_wait()
                    log.error("CAN bus %s/%s down: %s; re-open in %.2fs", cs.interface, cs.channel, exc, delay)
                    shutdown_bus(bus, log)
                    bus = None
                    self._stop.wait(delay)
        except Exception:
            log.exception("CAN encoder thread failed")
            raise
        finally:
            shutdown_bus(bus, log)

    def _on_frame(self, msg: Any) -> None:
        now_mono, now_wall = time.monotonic(), time.time()
        if msg.is_error_frame:
            with self._state_lock:
                self._bus_errors += 1
            what = describe_error_frame(msg)
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                raise BusDown(f"bus-off ({what})")
            self._log_bus_error(logging.WARNING, "CAN error frame: %s", what)
            return
        if msg.is_remote_frame or msg.arbitration_id != self._frame_id or bool(msg.is_extended_id) != self._extended:
            return
        try:
            decoded = self._dbc.decode(msg.arbitration_id, bytes(msg.data))
        except MalformedFrameError as exc:
            with self._state_lock:
                self._malformed += 1
            self._log_malformed(logging.WARNING, "malformed encoder frame ignored: %s [data %s]", exc,
                                bytes(msg.data).hex())  # fmt: skip
            return
        if not isinstance(decoded, EncoderCount):
            return
        sample = EncoderSample(host_time=host_time_of(float(msg.timestamp or 0.0), now_mono, now_wall),
                               count=decoded.count)  # fmt: skip
        with self._state_lock:
            self._frames += 1
            if self._latest is None or sample.host_time > self._latest.host_time:
                self._latest = sample
