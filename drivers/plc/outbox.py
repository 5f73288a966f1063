"""The outbox a PLC link delivers from: bounded, age-limited, de-duplicated by target id, journalled.

Shared by every link (Modbus mailbox, CAN frames) so the delivery policy is the same on both:

- ``put``: a target id already queued or in flight is ignored (logged, counted), and so is a
  ``recovered`` one (a spool pair handed back after a crash) finished within ``done_memory_s``:
  its grasp reached the link before the crash. An id that merely repeats later is a new target.
  When the outbox is full the OLDEST queued target is dropped (``outbox_full``).
- ``take``: the next target to write; queued targets older than ``max_age_s`` since their sorting
  image (``GraspTarget.captured_at``) have passed the robot and are dropped (``too_old``) instead.
  A target already written to the PLC is never taken back: it is the PLC's until acknowledged.
- ``assign`` / ``finish``: the journal records the seq (and slot) before the first write, and the
  acknowledgement after it.

Every drop is logged at warning level, counted, journalled and handed back to the link, which
emits a ``dropped`` event (the service raises the ``targets_dropped`` fault bit): never silent.

A journal that cannot be opened or written does not stop deliveries: the error is logged with its
errno, counted in ``journal_errors`` and ``journal_ok`` is False until a write succeeds again (never,
when it could not be opened). Corrupt lines found at start only count in ``journal_errors``.

Not thread-safe: the link's lock guards every call.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from drivers.plc.base import DropReason, GraspTarget
from drivers.plc.journal import DeliveryJournal, JournalEntry, JournalState

log = logging.getLogger("drivers.plc.outbox")

DONE_MEMORY_S = 3600.0  # a recovered target id finished within this long is refused as a duplicate
DONE_LIMIT = 20_000
COMPACT_EVERY = 5_000  # journal records between two compactions


@dataclass
class OutboxEntry:
    """A target owned by the link until acknowledged; ``seq``/``slot`` once assigned."""

    target: GraspTarget
    seq: int | None = None
    slot: int | None = None
    replayed: bool = False


@dataclass(frozen=True)
class Dropped:
    entry: OutboxEntry
    reason: DropReason


@dataclass(frozen=True)
class Replay:
    """What the journal of an earlier run handed over: entries that had a seq (the link places them
    before anything new) and the last seq handed out (the link carries on after it)."""

    in_flight: list[OutboxEntry]
    last_seq: int | None


class Outbox:
    def __init__(
        self,
        *,
        limit: int,
        max_age_s: float,
        backend: str,
        journal_path: Path | None = None,
        done_memory_s: float = DONE_MEMORY_S,
    ) -> None:
        self.limit = limit
        self.max_age_s = max_age_s
        self.backend = backend
        self.done_memory_s = done_memory_s
        self._queue: deque[OutboxEntry] = deque()
        self._open_ids: set[str] = set()  # queued or in flight
        self._in_flight: dict[str, OutboxEntry] = {}  # id -> entry with a seq, until finished
        self._last_seq: int | None = None
        self._appended = 0
        self._done: OrderedDict[str, float] = OrderedDict()  # id -> wall time finished, oldest first
        self._journal = DeliveryJournal(journal_path, backend, done_memory_s=done_memory_s) if journal_path else None
        self.journal_ok = True
        self.journal_errors = 0
        self.dropped = 0
        self.expired = 0
        self.duplicates = 0
        self.replayed = 0

    # ---------------------------------------------------------------------------------- start

    def load(self) -> Replay:
        """Open the journal and take over what it holds (no-op without a journal)."""
        if self._journal is None:
            return Replay([], None)
        try:
            state = self._journal.open()
        except OSError as exc:
            self._journal_failed("cannot open", exc)
            self._journal = None
            return Replay([], None)
        if state.corrupt:  # an event (the service latches the journal fault), not a lasting condition
            self.journal_errors += state.corrupt
        for tid, t in sorted(state.done.items(), key=lambda kv: kv[1]):
            self._done[tid] = t
        in_flight: list[OutboxEntry] = []
        for je in state.pending:
            entry = OutboxEntry(je.target, je.seq, je.slot, replayed=True)
            self._open_ids.add(je.target.target_id)
            self.replayed += 1
            if je.seq is None:
                self._queue.append(entry)
            else:
                in_flight.append(entry)
                self._in_flight[je.target.target_id] = entry
        self._last_seq = state.last_seq
        return Replay(in_flight, state.last_seq)

    def close(self) -> None:
        if self._journal is not None:
            self._journal.close()

    # ------------------------------------------------------------------------------- the queue

    def __len__(self) -> int:
        return len(self._queue)

    def __iter__(self) -> Iterator[OutboxEntry]:
        return iter(list(self._queue))

    def put(self, target: GraspTarget, *, recovered: bool = False) -> tuple[bool, list[Dropped]]:
        """Queue ``target``; (False, []) for a duplicate, else (True, targets dropped to make room)."""
        tid = target.target_id
        if tid in self._open_ids:
            self.duplicates += 1
            log.warning("ignored target_id=%s: already queued or in flight (duplicate submit)", tid)
            return False, []
        if recovered and self._recently_done(tid):
            self.duplicates += 1
            log.warning("ignored target_id=%s: recovered after a crash, but the journal shows it was handed over", tid)
            return False, []
        dropped: list[Dropped] = []
        while len(self._queue) >= self.limit:
            dropped.append(self._drop(self._queue.popleft(), "outbox_full"))
        self._queue.append(OutboxEntry(target))
        self._open_ids.add(tid)
        self._journal_call("submit", lambda j: j.submitted(target))
        return True, dropped

    def push_front(self, entry: OutboxEntry) -> None:
        """Give back an entry taken but not written (it keeps its place at the head)."""
        self._queue.appendleft(entry)

    def take(self, now_wall: float | None = None) -> tuple[OutboxEntry | None, list[Dropped]]:
        """The next entry to write, dropping the ones that have passed the robot on the way."""
        now_wall = time.time() if now_wall is None else now_wall
        dropped: list[Dropped] = []
        while self._queue:
            entry = self._queue.popleft()
            if self._too_old(entry, now_wall):
                dropped.append(self._drop(entry, "too_old"))
                continue
            return entry, dropped
        return None, dropped

    def expire(self, now_wall: float | None = None) -> list[Dropped]:
        """Drop every queued entry that has passed the robot (called every cycle, also while offline)."""
        now_wall = time.time() if now_wall is None else now_wall
        if not any(self._too_old(e, now_wall) for e in self._queue):
            return []
        old = [e for e in self._queue if self._too_old(e, now_wall)]
        self._queue = deque(e for e in self._queue if not self._too_old(e, now_wall))
        return [self._drop(e, "too_old") for e in old]  # out of the queue first: a compaction must not see them

    # ------------------------------------------------------------------------ the handshake

    def assign(self, entry: OutboxEntry, seq: int, slot: int | None) -> None:
        """Journal the seq (and slot) BEFORE the first write of the target to the PLC."""
        entry.seq, entry.slot = seq, slot
        self._in_flight[entry.target.target_id] = entry
        self._last_seq = seq
        self._journal_call("assign", lambda j: j.assigned(entry.target.target_id, seq, slot))

    def finish(self, entry: OutboxEntry) -> None:
        """The PLC acknowledged ``entry``."""
        tid = entry.target.target_id
        self._open_ids.discard(tid)
        self._in_flight.pop(tid, None)
        self._remember_done(tid)
        seq = entry.seq or 0
        self._journal_call("ack", lambda j: j.acked(tid, seq))

    def compact(self) -> None:
        """Rewrite the journal with what is pending now (done every COMPACT_EVERY records)."""
        if self._journal is None:
            return
        pending = [JournalEntry(e.target, e.seq, e.slot) for e in self._in_flight.values()]
        pending += [JournalEntry(e.target, e.seq, e.slot) for e in self._queue]
        state = JournalState(pending=pending, last_seq=self._last_seq, done=dict(self._done))
        try:
            self._journal.rewrite(state)
        except OSError as exc:
            self._journal_failed("cannot compact", exc)
        self._appended = 0

    # ------------------------------------------------------------------------------ internals

    def _too_old(self, entry: OutboxEntry, now_wall: float) -> bool:
        cap = entry.target.captured_at
        return cap is not None and now_wall - cap > self.max_age_s

    def _drop(self, entry: OutboxEntry, reason: DropReason) -> Dropped:
        tid = entry.target.target_id
        self._open_ids.discard(tid)
        self._remember_done(tid)
        self.dropped += 1
        if reason == "too_old":
            self.expired += 1
            age = time.time() - (entry.target.captured_at or 0.0)
            log.warning(
                "dropped target_id=%s reason=too_old age=%.2fs max_target_age_s=%g (passed the robot)",
                tid,
                age,
                self.max_age_s,
            )
        else:
            log.warning("dropped target_id=%s reason=%s limit=%d", tid, reason, self.limit)
        self._journal_call("drop", lambda j: j.dropped(tid, reason))
        return Dropped(entry, reason)

    def _recently_done(self, tid: str) -> bool:
        t = self._done.get(tid)
        return t is not None and time.time() - t <= self.done_memory_s

    def _remember_done(self, tid: str) -> None:
        self._done[tid] = time.time()
        self._done.move_to_end(tid)
        while len(self._done) > DONE_LIMIT:
            self._done.popitem(last=False)

    def _journal_call(self, what: str, fn: Callable[[DeliveryJournal], None]) -> None:
        if self._journal is None:
            return
        try:
            fn(self._journal)
        except OSError as exc:
            self._journal_failed(f"cannot write {what} record to", exc)
        else:
            if not self.journal_ok:
                log.info("journal %s writable again", self._journal.path)
            self.journal_ok = True
            self._appended += 1
            if self._appended >= COMPACT_EVERY:
                self.compact()

    def _journal_failed(self, what: str, exc: OSError) -> None:
        self.journal_ok = False
        self.journal_errors += 1
        level = logging.ERROR if self.journal_errors == 1 or self.journal_errors % 100 == 0 else logging.DEBUG
        path = self._journal.path if self._journal is not None else "?"
        log.log(
            level,
            "journal %s %s: %s (errno %s); delivering from memory only (%d journal error(s))",
            what,
            path,
            exc.strerror or exc,
            exc.errno,
            self.journal_errors,
        )
