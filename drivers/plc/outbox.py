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
  acknowledgement after it. ``assign`` returns False when the record cannot be put on disk: the
  link then gives the entry back and writes nothing to the PLC (see below).

Every drop is logged at warning level, counted, journalled and handed back to the link, which
emits a ``dropped`` event (the service raises the ``targets_dropped`` fault bit): never silent.

A delivery that cannot be journalled is not written to the PLC. When a journal write fails (a full
disk, EIO, an unwritable or unreadable state_dir) the error is logged with its errno, counted in
``journal_errors``, ``journal_ok`` turns False and the journal is closed. From then on the outbox
keeps everything in memory and appends nothing; ``maintain`` (the link thread calls it every
cycle) retries with bounded exponential backoff (``plc.journal_retry_s`` up to
``plc.journal_retry_max_s``): it reopens the journal by a compaction that writes the whole state
held in memory, so every record missed meanwhile is on disk again at once. Until that succeeds
``assign`` refuses: targets already in flight finish their handshake (their seq is journalled), new
ones wait in the outbox and age out as usual (``too_old``, counted, the targets_dropped fault bit).
Nothing is written that a restart could send again under another seq, and nothing is forgotten
without a count. A journal that could not even be read at start is read again by the same retries;
what it holds is then handed to the link (``maintain`` returns it) before anything new is written.
Corrupt lines found at start only count in ``journal_errors``.

Not thread-safe: the link's lock guards every call.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from appliance.base.backoff import Backoff
from appliance.base.storage import Storage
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
    recovered: bool = False  # submitted as handed back by the spool after a crash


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
        storage: Storage | None = None,
        retry_s: float = 0.1,
        retry_max_s: float = 5.0,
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
        self._journal = (
            DeliveryJournal(journal_path, backend, done_memory_s=done_memory_s, storage=storage)
            if journal_path
            else None
        )
        self._loaded = self._journal is None  # the journal's state of an earlier run is taken over
        self._dirty = False  # the file lacks records held in memory: nothing is appended until a compaction
        self._retry = Backoff(retry_s, max(retry_s, retry_max_s))
        self._retry_at = 0.0  # time.monotonic() of the next retry while dirty or not loaded
        self.journal_errors = 0
        self.dropped = 0
        self.expired = 0
        self.duplicates = 0
        self.replayed = 0

    # ---------------------------------------------------------------------------------- start

    @property
    def journal_ok(self) -> bool:
        """False while a journal is configured and does not hold what memory holds (writes failing)."""
        return self._loaded and not self._dirty

    def load(self) -> Replay:
        """Open the journal and take over what it holds (no-op without a journal). Never raises: a journal
        that cannot be read is retried by ``maintain``, one that cannot be compacted too."""
        if self._journal is None or self._loaded:
            return Replay([], None)
        try:
            state = self._journal.read()
        except OSError as exc:
            self._journal_failed("cannot read", exc)
            return Replay([], None)
        replay = self._take_over(state)
        self._compact()
        return replay

    def maintain(self, now: float | None = None) -> Replay | None:
        """Retry a failed journal when its backoff is due (link thread, every cycle, under the lock).

        A compaction from memory reopens it. Returns what a journal read only now holds (the link takes it
        over as at start), else None."""
        if self._journal is None or (self._loaded and not self._dirty):
            return None
        now = time.monotonic() if now is None else now
        if now < self._retry_at:
            return None
        replay: Replay | None = None
        if not self._loaded:
            try:
                state = self._journal.read()
            except OSError as exc:
                self._journal_failed("cannot read", exc)
                return None
            replay = self._take_over(state)
        self._compact()
        return replay

    def _take_over(self, state: JournalState) -> Replay:
        """Take over what a journal read holds; targets submitted while it was unreadable stay behind them."""
        self._loaded = True  # the caller compacts next: memory and file in step again
        if state.corrupt:  # an event (the service latches the journal fault), not a lasting condition
            self.journal_errors += state.corrupt
        done = dict(state.done)
        done.update(self._done)
        self._done = OrderedDict(sorted(done.items(), key=lambda kv: kv[1]))
        journalled = {je.target.target_id for je in state.pending}
        kept: deque[OutboxEntry] = deque()
        for e in self._queue:
            tid = e.target.target_id
            if tid in journalled or (e.recovered and self._recently_done(tid)):
                self.duplicates += 1
                self._open_ids.discard(tid)
                log.warning("ignored target_id=%s: the journal read after its submit holds it already", tid)
            else:
                kept.append(e)
        in_flight: list[OutboxEntry] = []
        replayed_queue: list[OutboxEntry] = []
        for je in state.pending:
            entry = OutboxEntry(je.target, je.seq, je.slot, replayed=True)
            self._open_ids.add(je.target.target_id)
            self.replayed += 1
            if je.seq is None:
                replayed_queue.append(entry)
            else:
                in_flight.append(entry)
                self._in_flight[je.target.target_id] = entry
        self._queue = deque(replayed_queue) + kept
        if state.last_seq is not None:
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
        self._queue.append(OutboxEntry(target, recovered=recovered))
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

    def assign(self, entry: OutboxEntry, seq: int, slot: int | None) -> bool:
        """Journal the seq (and slot) BEFORE the first write of the target to the PLC. False: the record is
        not on disk (the journal is failing); ``entry`` is left as it was and must not be written."""
        if self._journal is not None:
            if not self.journal_ok:
                return False
            try:
                self._journal.assigned(entry.target.target_id, seq, slot)
            except OSError as exc:
                self._journal_failed("cannot write assign record to", exc)
                return False
            self._appended += 1
        entry.seq, entry.slot = seq, slot
        self._in_flight[entry.target.target_id] = entry
        self._last_seq = seq
        if self._appended >= COMPACT_EVERY:
            self.compact()
        return True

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
        if self._journal is None or not self._loaded:
            return
        self._compact()

    def _compact(self) -> None:
        assert self._journal is not None
        pending = [JournalEntry(e.target, e.seq, e.slot) for e in self._in_flight.values()]
        pending += [
            JournalEntry(e.target, e.seq, e.slot) for e in self._queue if e.target.target_id not in self._in_flight
        ]
        state = JournalState(pending=pending, last_seq=self._last_seq, done=dict(self._done))
        self._appended = 0
        try:
            self._journal.rewrite(state)
        except OSError as exc:
            self._journal_failed("cannot compact", exc)
            return
        if self._dirty:
            log.warning("journal %s writable again (after %d error(s)): compacted from memory",
                        self._journal.path, self.journal_errors)  # fmt: skip
        self._dirty = False
        self._retry.reset()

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
        """Append one record; while the journal is failing the record stays in memory only (the
        compaction that reopens the journal writes it)."""
        if self._journal is None or not self.journal_ok:
            return
        try:
            fn(self._journal)
        except OSError as exc:
            self._journal_failed(f"cannot write {what} record to", exc)
            return
        self._appended += 1
        if self._appended >= COMPACT_EVERY:
            self.compact()

    def _journal_failed(self, what: str, exc: OSError) -> None:
        first = not self._dirty
        self._dirty = True
        self.journal_errors += 1
        if self._journal is not None:
            self._journal.close()
        delay = self._retry.next_wait()
        self._retry_at = time.monotonic() + delay
        level = logging.ERROR if first or self.journal_errors % 100 == 0 else logging.DEBUG
        path = self._journal.path if self._journal is not None else "?"
        log.log(
            level,
            "journal %s %s: %s (errno %s); no new target is written to the PLC until it is writable "
            "(retry in %.2f s, %d journal error(s))",
            what,
            path,
            exc.strerror or exc,
            exc.errno,
            delay,
            self.journal_errors,
        )
