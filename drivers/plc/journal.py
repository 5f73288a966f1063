"""Delivery journal: the grasp targets a PLC link holds that the PLC has not acknowledged, on disk.

After an appliance restart (a crash, a power cut, an update) the link replays them: a target that
already had a sequence number keeps it (and, on Modbus, its mailbox slot), so a PLC that remembers
the seqs it consumed never takes it twice; a target the PLC acknowledged before the crash is not
sent again (the link reads the acknowledgement back first); a target still queued goes out as new.

Format: JSON lines, append-only, UTF-8, one record per line. Each line is written whole, flushed and
fsync'ed before the link acts on it (a record is on disk before the PLC can see its effect):

=========  ==========================================================  ==============================
op         fields                                                      written when
=========  ==========================================================  ==============================
open       v (format version 1), backend, last_seq (int or null), t    first line, by compaction
done       id, t                                                       compaction: recently finished
submit     id, target (GraspTarget fields but the id), t              a target enters the outbox
assign     id, seq, slot (int or null)                                 before its first write to the PLC
ack        id, seq, t                                                  the PLC acknowledged it
drop       id, reason (outbox_full, too_old), t                        it was dropped (alarm raised)
=========  ==========================================================  ==============================

``t`` is wall-clock time (``time.time()``). At start the file is read, the state rebuilt, and
*compacted*: rewritten under a temporary name (open + done + submit/assign of what is pending),
fsync'ed and renamed over the old file; the owner compacts again (``rewrite``) every few thousand
records, so the journal never grows much beyond what is pending plus the ids finished within
``done_memory_s``. Lines that cannot be parsed (a write torn by a crash or a full disk, a
flipped bit) are skipped, logged and counted in ``JournalState.corrupt``; compaction drops them.

Writes go through a ``Storage`` writer (``appliance.base.storage``, ``plc.journal_storage``): every
append and every compaction is fsync'ed, the compaction's rename with its directory. A write that
fails closes the file and raises; the owner (``drivers.plc.outbox``) appends nothing more until a
compaction from its memory has replaced the file, so the file never holds a record after a gap.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from appliance.base.storage import AppendFile, Storage
from drivers.plc.base import GraspTarget

log = logging.getLogger("drivers.plc.journal")

FORMAT_VERSION = 1
_TARGET_FIELDS = tuple(f.name for f in dataclasses.fields(GraspTarget) if f.name != "target_id")
_INT_FIELDS = frozenset({"class_code", "encoder_count"})
_OPTIONAL_FIELDS = frozenset({"captured_at"})


@dataclass
class JournalEntry:
    """A target not yet acknowledged; ``seq`` once assigned, ``slot`` for slot-based links (Modbus)."""

    target: GraspTarget
    seq: int | None = None
    slot: int | None = None


@dataclass
class JournalState:
    """What a journal held at start: pending targets in submit order, the last seq handed out, the ids
    finished recently (id -> wall time) and how many lines were corrupt."""

    pending: list[JournalEntry] = field(default_factory=list)
    last_seq: int | None = None
    done: dict[str, float] = field(default_factory=dict)
    corrupt: int = 0


class JournalCorrupt(ValueError):
    """One line of the journal is not a valid record (internal: counted, never raised to callers)."""


class DeliveryJournal:
    """Append-only journal at ``path``. Not thread-safe: the owning link serialises the calls.

    Every method that writes raises ``OSError`` on failure and leaves the journal closed; the caller
    decides what that means (the outbox raises the journal fault bit, holds new writes to the PLC and
    retries with a compaction).
    """

    def __init__(
        self, path: Path, backend: str, *, done_memory_s: float = 3600.0, storage: Storage | None = None
    ) -> None:
        self.path = Path(path)
        self.backend = backend
        self.done_memory_s = done_memory_s
        self.storage = storage or Storage()
        self._file: AppendFile | None = None

    # ------------------------------------------------------------------------------------ start

    def open(self) -> JournalState:
        """Read, rebuild, compact, and open for appending. Raises ``OSError`` (with errno)."""
        state = self.read()
        self.rewrite(state)
        return state

    def read(self) -> JournalState:
        """Read and rebuild the state (the file stays closed). Raises ``OSError`` (with errno)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        state = self._read()
        if state.corrupt:
            log.warning("journal %s: skipped %d corrupt line(s)", self.path, state.corrupt)
        if state.pending:
            log.warning(
                "journal %s: %d target(s) not acknowledged by the PLC before the last stop: %s",
                self.path,
                len(state.pending),
                [e.target.target_id for e in state.pending],
            )
        return state

    def _read(self) -> JournalState:
        state = JournalState()
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return state
        pending: dict[str, JournalEntry] = {}
        for lineno, line in enumerate(raw.split(b"\n"), start=1):
            if not line.strip():
                continue
            try:
                self._apply(json.loads(line.decode("utf-8")), pending, state)
            except (UnicodeDecodeError, json.JSONDecodeError, JournalCorrupt, TypeError, ValueError) as exc:
                state.corrupt += 1
                log.warning("journal %s line %d: not a valid record (%s): %.80r", self.path, lineno, exc, line)
        horizon = time.time() - self.done_memory_s
        state.done = {tid: t for tid, t in state.done.items() if t >= horizon}
        state.pending = list(pending.values())
        return state

    def _apply(self, rec: Any, pending: dict[str, JournalEntry], state: JournalState) -> None:
        if not isinstance(rec, dict):
            raise JournalCorrupt("not an object")
        op = rec.get("op")
        if op == "open":
            if rec.get("v") != FORMAT_VERSION:
                raise JournalCorrupt(f"unknown format version {rec.get('v')!r}")
            last = rec.get("last_seq")
            if last is not None:
                state.last_seq = _seq(last)
            return
        tid = rec.get("id")
        if not isinstance(tid, str) or not tid:
            raise JournalCorrupt("missing id")
        if op == "submit":
            target = _target_from(tid, rec.get("target"))
            if tid not in pending:  # an id finished earlier and submitted again is a new target
                state.done.pop(tid, None)
                pending[tid] = JournalEntry(target)
        elif op == "assign":
            entry = pending.get(tid)
            seq = _seq(rec.get("seq"))
            slot = rec.get("slot")
            if slot is not None and (isinstance(slot, bool) or not isinstance(slot, int) or slot < 0):
                raise JournalCorrupt(f"bad slot {slot!r}")
            if entry is None:
                raise JournalCorrupt(f"assign of unknown target {tid!r}")
            entry.seq, entry.slot = seq, slot
            state.last_seq = seq
        elif op in ("ack", "drop", "done"):
            t = rec.get("t", 0.0)
            if isinstance(t, bool) or not isinstance(t, int | float):
                raise JournalCorrupt(f"bad time {t!r}")
            pending.pop(tid, None)
            state.done[tid] = float(t)
        else:
            raise JournalCorrupt(f"unknown op {op!r}")

    def rewrite(self, state: JournalState) -> None:
        """Replace the file by ``state`` (atomically: temporary file, fsync, rename, fsync of the directory)
        and open it for appending. On failure the old file stays as it was, the temporary one is gone."""
        self.close()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        lines = [{"op": "open", "v": FORMAT_VERSION, "backend": self.backend, "last_seq": state.last_seq,
                  "t": time.time()}]  # fmt: skip
        horizon = time.time() - self.done_memory_s
        done = sorted(((tid, t) for tid, t in state.done.items() if t >= horizon), key=lambda kv: kv[1])
        lines += [{"op": "done", "id": tid, "t": t} for tid, t in done]
        for e in state.pending:
            lines.append(_submit_record(e.target))
            if e.seq is not None:
                lines.append({"op": "assign", "id": e.target.target_id, "seq": e.seq, "slot": e.slot})
        text = "".join(json.dumps(rec, separators=(",", ":")) + "\n" for rec in lines)
        self.storage.write_atomic(self.path, text.encode("utf-8"))
        self._file = self.storage.open_append(self.path)

    # ---------------------------------------------------------------------------------- records

    def submitted(self, target: GraspTarget) -> None:
        self._append(_submit_record(target))

    def assigned(self, target_id: str, seq: int, slot: int | None) -> None:
        self._append({"op": "assign", "id": target_id, "seq": seq, "slot": slot})

    def acked(self, target_id: str, seq: int) -> None:
        self._append({"op": "ack", "id": target_id, "seq": seq, "t": time.time()})

    def dropped(self, target_id: str, reason: str) -> None:
        self._append({"op": "drop", "id": target_id, "reason": reason, "t": time.time()})

    def _append(self, record: dict[str, Any]) -> None:
        if self._file is None:
            raise OSError(f"journal {self.path} is not open")
        try:
            self._file.append((json.dumps(record, separators=(",", ":")) + "\n").encode("utf-8"))
        except OSError:
            self.close()  # what reached the file may be a torn line: nothing is appended after it
            raise

    @property
    def is_open(self) -> bool:
        return self._file is not None

    def close(self) -> None:
        """Close the file (safe twice)."""
        f, self._file = self._file, None
        if f is not None:
            f.close()


def _submit_record(target: GraspTarget) -> dict[str, Any]:
    fields = {name: getattr(target, name) for name in _TARGET_FIELDS}
    return {"op": "submit", "id": target.target_id, "target": fields, "t": time.time()}


def _target_from(tid: str, data: Any) -> GraspTarget:
    if not isinstance(data, dict):
        raise JournalCorrupt("submit without a target object")
    values: dict[str, Any] = {}
    for name in _TARGET_FIELDS:
        if name not in data:
            if name in _OPTIONAL_FIELDS:
                values[name] = None
                continue
            raise JournalCorrupt(f"target without {name}")
        v = data[name]
        if v is None and name in _OPTIONAL_FIELDS:
            values[name] = None
        elif name in _INT_FIELDS:
            if isinstance(v, bool) or not isinstance(v, int):
                raise JournalCorrupt(f"{name} must be an integer, got {v!r}")
            values[name] = v
        else:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise JournalCorrupt(f"{name} must be a finite number, got {v!r}")
            values[name] = float(v)
    return GraspTarget(target_id=tid, **values)


def _seq(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 0xFFFF:
        raise JournalCorrupt(f"bad seq {value!r}")
    return value
