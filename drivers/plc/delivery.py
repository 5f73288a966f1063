"""The delivery machinery both PLC transports share: outbox, events, status words, shutdown.

``DeliveryLink`` owns what does not depend on the wire: the bounded, journalled outbox that
``submit`` fills under a lock, the queue of delivery events that only the link thread emits, the
status / fault words sent with the heartbeat, the PLC's command word (its ``enable`` bit holds
delivery), ``wait_idle`` and an orderly shutdown that says what stayed undelivered. A transport
(``drivers.plc.modbus``, ``drivers.plc.can``) adds its link thread and a few small methods:
``_check_target`` (range check in the caller), ``_in_flight_locked`` (how many targets wait for
an ack), ``_stop_transport``, ``_adopt`` (take over what the journal held) and, where needed,
``_wake_thread`` / ``_join_timeout_s``.

The link thread calls ``_expire`` every time round its loop and while it waits (at least every
quarter second): that is its beat (``thread_age_s``, watched by the service like its own threads),
and where a failing journal is retried (``Outbox.maintain``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from abc import abstractmethod
from collections import deque
from collections.abc import Mapping
from pathlib import Path

from appliance.base.errors import PlcConnectionError
from appliance.base.storage import open_storage
from drivers.plc.base import DeliveryEvent, GraspTarget, PlcLink, PlcLinkStats
from drivers.plc.outbox import Dropped, Outbox, Replay
from drivers.plc.settings import PlcSettings

SEQ_MAX = 0xFFFF
# A protocol_version that differs for this long while the PLC is there raises the protocol fault (the
# delivery is held at once): a PLC that writes its registers a moment after it connects is not a fault.
PROTOCOL_GRACE_S = 1.0


def next_seq(seq: int) -> int:
    """1..65535, wrapping past 0 (0 means "never used" on the PLC)."""
    return seq % SEQ_MAX + 1


class ProtocolCheck:
    """The PLC's ``protocol_version`` against the register map's ``version``.

    The link thread calls ``check`` with each value heard and ``reset`` at each new connection (the PLC
    heard again); a mismatch holds delivery at once and is logged with both versions, once per connection
    and per change. ``mismatch`` (any thread) is True once it has lasted ``PROTOCOL_GRACE_S`` while the
    PLC is there: the service's ``protocol`` fault bit."""

    def __init__(self, expected: int, map_file: str, where: str, logger: logging.Logger) -> None:
        self.expected = expected
        self.map_file = map_file
        self.where = where
        self._log = logger
        self._lock = threading.Lock()
        self.ok: bool | None = None  # None: not heard on this connection (delivery held)
        self.version: int | None = None
        self._since: float | None = None  # time.monotonic() the mismatch began on this connection
        self._connected_at = 0.0

    def reset(self, now: float) -> None:
        with self._lock:
            self.ok, self._since, self._connected_at = None, None, now

    def check(self, version: int | None, now: float) -> bool:
        """True when delivery may resume after a mismatch (the caller sends what is in flight again)."""
        ok = version == self.expected
        with self._lock:
            before, self.version = self.ok, version
            if ok == before:
                return False
            self.ok = ok
            self._since = None if ok else max(now, self._connected_at)
        if not ok:
            self._log.error(
                "PLC %s holds protocol_version %s, the register map %s is version %d: no target is written until "
                "they agree (fault bit protocol)",
                self.where,
                version,
                self.map_file,
                self.expected,
            )
            return False
        if before is False:
            self._log.warning("PLC %s holds protocol_version %d now, as the register map: delivery resumes",
                              self.where, version)  # fmt: skip
            return True
        return False

    def mismatch(self, present: bool, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        with self._lock:
            since = self._since
        return present and since is not None and now - since >= PROTOCOL_GRACE_S


class DeliveryLink(PlcLink):
    """A ``PlcLink`` whose own thread (``_run``) delivers the outbox; see the module docstring."""

    def __init__(self, settings: PlcSettings, *, journal_path: Path | None = None) -> None:
        super().__init__(settings, journal_path=journal_path)
        # The transport's module logger, so log lines keep naming the transport.
        self._log = logging.getLogger(type(self).__module__)
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._stop_requested = False
        self._thread: threading.Thread | None = None
        self._enable_mask = 0  # the transport sets it from its map: 0 = the PLC cannot hold delivery
        # Guarded by _lock:
        self._outbox = Outbox(
            limit=settings.outbox_limit,
            max_age_s=settings.max_target_age_s,
            backend=self.backend_name,
            journal_path=journal_path,
            storage=open_storage(settings.journal_storage) if journal_path is not None else None,
            retry_s=settings.journal_retry_s,
            retry_max_s=settings.journal_retry_max_s,
        )
        self._beat_at = 0.0  # time.monotonic() of the link thread's last time round its loop
        self._pending_events: deque[DeliveryEvent] = deque()
        self._written = self._acked = self._reconnects = 0
        self._status = 0
        self._faults = 0
        self._error_code = 0
        self._counters: dict[str, int] = {}
        self._plc_heartbeat: int | None = None
        self._plc_command: int | None = None

    # ------------------------------------------------------------------------- transport's part

    @abstractmethod
    def _run(self) -> None:
        """The link thread: connect, cycle, reconnect with backoff until ``_stop_requested``."""

    @abstractmethod
    def _check_target(self, target: GraspTarget) -> None:
        """Raise at once (in the caller) if a field of ``target`` does not fit the wire format."""

    @abstractmethod
    def _in_flight_locked(self) -> int:
        """Under the lock: targets handed to the PLC and not yet acknowledged."""

    @abstractmethod
    def _stop_transport(self) -> None:
        """After the thread has stopped: close the connection or bus."""

    @abstractmethod
    def _adopt(self, replay: Replay) -> None:
        """Take over the journal's targets that had a seq (at start, or on the link thread when a journal
        that could not be read at start is read at last; nothing new was written meanwhile)."""

    def _wake_thread(self) -> None:
        """Cut the link thread's wait short (a target was submitted, or shutdown)."""

    def _join_timeout_s(self) -> float:
        return 10.0

    # ---------------------------------------------------------------------------------------- API

    def start(self) -> None:
        if self._closed:
            raise PlcConnectionError("link is shut down", backend=self.backend_name)
        if self._thread is not None:
            return
        self._beat_at = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"plc-{self.backend_name}", daemon=True)
        self._thread.start()

    def thread_age_s(self, now: float | None = None) -> float | None:
        """Seconds since the link thread last came round its loop; ``math.inf`` once it has died; None
        before ``start`` and after ``shutdown``."""
        th = self._thread
        if th is None or self._stop_requested:
            return None
        if not th.is_alive():
            return math.inf
        now = time.monotonic() if now is None else now
        return max(0.0, now - self._beat_at)

    def submit(self, target: GraspTarget, *, recovered: bool = False) -> bool:
        self._check_target(target)
        with self._lock:
            if self._closed:
                raise PlcConnectionError("link is shut down", backend=self.backend_name)
            accepted, dropped = self._outbox.put(target, recovered=recovered)
            self._queue_drops(dropped)
        self._wake_thread()
        return accepted

    def _stats_locked(
        self,
        *,
        connected: bool,
        protocol_version: int | None = None,
        protocol_mismatch: bool = False,
        **transport: int,
    ) -> PlcLinkStats:
        """Under the lock: the stats every transport reports, plus ``transport``'s own counters."""
        ob = self._outbox
        return PlcLinkStats(
            connected=connected,
            queued=len(ob),
            in_flight=self._in_flight_locked(),
            written=self._written,
            acked=self._acked,
            dropped=ob.dropped,
            reconnects=self._reconnects,
            expired=ob.expired,
            held=self._held_locked(),
            duplicates_ignored=ob.duplicates,
            replayed=ob.replayed,
            journal_ok=ob.journal_ok,
            journal_errors=ob.journal_errors,
            protocol_version=protocol_version,
            protocol_mismatch=protocol_mismatch,
            **transport,
        )

    def wait_idle(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while len(self._outbox) or self._in_flight_locked():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._changed.wait(remaining)
            return True

    def set_status(self, status: int, faults: int) -> None:
        """Status word and fault bits (register-map bits) sent with the next heartbeat."""
        for name, value in (("status", status), ("faults", faults)):
            if not 0 <= value <= 0xFFFF:
                raise ValueError(f"{name} must fit 16 bits, got {value}")
        with self._lock:
            self._status, self._faults = status, faults

    def set_counters(self, error_code: int, counters: Mapping[str, int]) -> None:
        """Error code and counters sent with the next heartbeat; a counter is sent modulo 2**32 (it wraps)."""
        if not 0 <= error_code <= 0xFFFF:
            raise ValueError(f"error code must fit 16 bits, got {error_code}")
        wrapped = {name: int(value) & 0xFFFF_FFFF for name, value in counters.items()}
        with self._lock:
            self._error_code, self._counters = error_code, wrapped

    @property
    def plc_heartbeat(self) -> int | None:
        """Last PLC heartbeat counter heard; None before the first."""
        with self._lock:
            return self._plc_heartbeat

    @property
    def plc_command(self) -> int | None:
        """Last PLC command word heard; None before the first."""
        with self._lock:
            return self._plc_command

    def _shutdown(self) -> None:
        self._stop_requested = True
        self._wake_thread()
        if self._thread is not None:
            self._thread.join(timeout=self._join_timeout_s())
            if self._thread.is_alive():
                self._log.error("link thread did not stop")
        self._stop_transport()
        with self._lock:
            queued, in_flight = len(self._outbox), self._in_flight_locked()
            journal_ok = self._outbox.journal_ok
            self._outbox.close()
            self._changed.notify_all()
        if queued or in_flight:
            kept = "kept in the journal" if self.journal_path is not None and journal_ok else "NOT journalled"
            self._log.warning(
                "shutdown with %d target(s) queued and %d in flight undelivered (%s)", queued, in_flight, kept
            )

    # ------------------------------------------------------------------------ link-thread helpers

    def _held_locked(self) -> bool:
        """Under the lock: the PLC's enable bit is 0 (delivery held)."""
        cmd = self._plc_command
        return bool(self._enable_mask) and cmd is not None and not cmd & self._enable_mask

    def _held(self) -> bool:
        with self._lock:
            return self._held_locked()

    def _queue_drops(self, dropped: list[Dropped]) -> None:
        """Under the lock. Emitted by the link thread: listeners are promised that thread only."""
        now = time.monotonic()
        for d in dropped:
            e = d.entry
            self._pending_events.append(
                DeliveryEvent("dropped", e.target, e.seq or 0, now, reason=d.reason, replayed=e.replayed)
            )
        if dropped:
            self._changed.notify_all()

    def _expire(self) -> None:
        """Link thread, every time round and while waiting: beat, retry a failing journal, age the queue."""
        self._beat_at = time.monotonic()
        with self._lock:
            replay = self._outbox.maintain(self._beat_at)
            if replay is not None:
                self._adopt(replay)
            self._queue_drops(self._outbox.expire())

    def _flush_events(self) -> None:
        while True:
            with self._lock:
                if not self._pending_events:
                    return
                event = self._pending_events.popleft()
            self._notify(event)

    def _notify(self, event: DeliveryEvent) -> None:
        try:
            self._emit(event)
        except Exception:  # a listener's bug must not stop deliveries
            self._log.exception("delivery listener failed on %s target_id=%s", event.kind, event.target.target_id)
