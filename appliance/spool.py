"""Recognition source: the spool directory the upstream recognition system drops targets into.

Protocol (also in docs/integrator.md): the recognition system writes ``<id>.png`` and then ``<id>.json``
(each written under a temporary name and renamed, so a file that exists is complete). The JSON is
the commit marker. The appliance claims a pair by atomically renaming the JSON and then the image
into ``claimed/``; when a target is finished both go to ``done/``, or to ``failed/`` together with
``<id>.reason``. On start, pairs left in ``claimed/`` by a crash go back to the inbox so they are
processed again. What no pair takes (an image whose JSON has not come; any name but ``<id>.png`` /
``<id>.json``, a temporary name left behind, a directory or a FIFO among them) goes to ``failed/`` with a
``.reason`` once it has stood in the inbox unchanged for ``spool.orphan_after_s``, as ``<id>.png`` or
``<safe name>.junk``; it is judged by lstat alone, never opened or followed. Every rename is followed
by an fsync of the directories it changed, and every ``.reason`` file is fsync'ed with its directory
(``appliance.base.storage``), so a claim or an outcome that the service acted on survives a power cut.
A ``.reason`` that cannot be written (a full disk) is logged with the reason and counted in
``write_errors``; the pair still moves, and the caller's thread carries on (``finish`` never raises).

Retention (``prune``): ``done/`` and ``failed/`` keep outcomes up to an age and a total size each
(``spool.done_max_age_days`` / ``done_max_mb``, ``failed_...``); the oldest outcomes (by the newest
mtime of their files) go first, a directory refused whole with all it holds. ``pause_claims``: while
the disk is short of space the service claims nothing new (the pairs wait in the inbox, untouched)
and still finishes what it holds.

Every pair is hostile until proven otherwise. The caller's thread (the service's control thread) only
lists the inbox and renames: at most ``max_claims_per_poll`` pairs per poll, and no more while that
many are still being read. Reading, validating and decoding a claimed pair runs on the spool's reader
thread, so a slow or large pair never stalls the caller; its result comes back with a later
``poll``. Only regular files are read (never a symlink, FIFO, directory or device), with a
no-follow, non-blocking open checked again on the opened descriptor. Every size is capped before
the work it would cost: JSON bytes and nesting depth before parsing, image bytes before reading,
decoded pixels from the image header before decoding. Every number is finite and in range. Whatever
goes wrong with one pair, that pair goes to ``failed/`` with a reason naming the file and the field,
and nothing else is affected.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import queue
import re
import shutil
import stat
import struct
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from appliance.base.errors import RecognitionInputError
from appliance.base.settings import setting
from appliance.base.storage import Storage, StorageSettings, open_storage

log = logging.getLogger("appliance.spool")

ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")  # matched in full (re.fullmatch)
SUBDIRS = ("claimed", "done", "failed")
# Never taken for a stray file: the spool's own directories, and a file system's own when the spool is one.
NOT_STRAY = frozenset((*SUBDIRS, "lost+found"))
ID_CHARS = "1-64 characters of A-Z a-z 0-9 . _ -"  # what ID_PATTERN takes, as a reason says it
READER_IDLE_S = 1.0  # the reader thread ends after this long without work; the next claim starts it again
MIN_IMAGE_SIDE = 16  # a recognition image narrower than this holds no features to match
MAX_BELT_MM = 1e6  # a belt position beyond a kilometre is a unit or encoding error upstream
MAX_SIZE_MM = 1e4  # a rock larger than 10 m is a unit error upstream
MAX_MM_PER_PX = 1e3  # a recognition pixel wider than a metre is a unit error upstream
INT64 = 1 << 63  # integers anywhere in the JSON must fit a signed 64-bit value
MAX_INT_DIGITS = 100  # longer integer literals are refused unconverted (quadratic); shorter ones get a field check
SHOWN_CHARS = 60  # values quoted in a reason are cut to this length


@dataclass(frozen=True)
class SpoolSettings:
    # Given by the installation (systemd's StateDirectory); no default.
    directory: Path = setting(doc="Spool directory the recognition system drops <id>.png then <id>.json into")
    # 20 ms between scans: a new pair waits at most a fraction of the belt's travel to the sorting camera.
    poll_interval_s: float = setting(0.02, doc="How often the spool is scanned for new pairs", min=0.001, max=5)
    # The image is written before its JSON; 2 s covers a slow network file system.
    image_wait_s: float = setting(
        2.0, doc="A JSON whose image has not appeared after this long fails as 'missing image'", min=0
    )
    # A writer renames each file into place in milliseconds; a minute unchanged is a file nobody completes.
    orphan_after_s: float = setting(
        60.0,
        doc="An image whose JSON has not come, or a file that is not <id>.png / <id>.json (a temporary name "
        "included), left unchanged this long goes to failed/ with a reason (at most max_claims_per_poll a poll)",
        min=1,
    )
    # 8 per 20 ms poll is 400 pairs/s, far above any line rate; a backlog is taken a few images at a time.
    max_claims_per_poll: int = setting(
        8,
        doc="Pairs taken from the inbox per poll; no more are claimed while this many are still being read",
        min=1,
        max=1000,
    )
    # 1 MB is far above any real recognition JSON (about 300 bytes plus the polygon).
    max_json_bytes: int = setting(
        1_000_000, doc="Larger recognition JSON files are refused (failed/) before they are read", min=256, max=1 << 30
    )
    # The format needs 4 levels (target.polygon[i][j]); 16 leaves room for nested extra fields.
    max_json_depth: int = setting(
        16, doc="JSON nested deeper than this ([ and { levels) is refused before it is parsed", min=4, max=500
    )
    # A traced rock outline has a few hundred points; 4096 keeps the polygon checks in milliseconds.
    max_polygon_points: int = setting(4096, doc="target.polygon with more points is refused", min=3, max=10_000_000)
    # An uncompressed 8-bit BGR image of max_image_pixels is 60 MB: any honest image within the pixel cap fits.
    max_image_bytes: int = setting(
        64 << 20, doc="Larger image files are refused (failed/) before they are read", min=1024, max=1 << 31
    )
    # 20 MP is a 5472 x 3648 camera's frame; decoded as BGR it is 60 MB.
    max_image_pixels: int = setting(
        20_000_000,
        doc="Images of more pixels (width x height, read from the file's header) are refused before decoding",
        min=MIN_IMAGE_SIDE * MIN_IMAGE_SIDE,
        max=1 << 30,
    )
    # A week of done/ pairs covers any audit of a shift; at line rate (a pair is a few hundred KB) the size cap binds.
    done_max_age_days: float = setting(
        7.0, doc="Outcomes in done/ older than this are deleted (0: no age limit)", min=0
    )
    done_max_mb: float = setting(
        2048.0, doc="done/ is kept below this many MB, the oldest outcomes deleted first (0: no size limit)", min=0
    )
    # Refusals are what an integrator investigates: kept four times as long, in half the space.
    failed_max_age_days: float = setting(
        30.0, doc="Outcomes in failed/ older than this are deleted (0: no age limit)", min=0
    )
    failed_max_mb: float = setting(
        1024.0, doc="failed/ is kept below this many MB, the oldest outcomes deleted first (0: no size limit)", min=0
    )
    # A minute of line rate overshoots the size cap by little; a scan of done/ takes well under a second.
    prune_interval_s: float = setting(
        60.0, doc="How often done/ and failed/ are pruned (also once at start)", min=1, max=86400
    )
    # 256 MB is hours of journal and .reason files, and seconds of done/ pairs: room to finish what is held.
    min_free_mb: float = setting(
        256.0,
        doc="Below this much free space on the spool's or the journal's file system: the disk fault bit, and no "
        "new pair is claimed until there is room again",
        min=0,
    )
    storage: StorageSettings = field(default_factory=StorageSettings)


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


@dataclass(frozen=True)
class ImageHeader:
    """What an image file's header says, read before anything is decoded."""

    format: str  # PNG, JPEG, BMP or TIFF
    width: int
    height: int
    sample_bits: int = 8  # bits per colour sample (PNG, JPEG, TIFF)


@dataclass(frozen=True)
class PruneResult:
    removed: int  # files
    freed_bytes: int
    kept_bytes: dict[str, int]  # subdirectory -> bytes left


@dataclass(frozen=True)
class _Claim:
    tid: str
    json_path: Path
    image_path: Path
    claimed_at: float


class SpoolDirectory:
    def __init__(self, settings: SpoolSettings, classes: Mapping[str, int], encoder_bits: int = 32) -> None:
        self.settings = settings
        self.root = settings.directory
        self.classes = dict(classes)
        self.encoder_modulus = 1 << encoder_bits
        self._first_seen: dict[str, float] = {}
        # Inbox files that are not a pair's: name -> (first seen, lstat signature); the clock restarts on a change.
        self._strays: dict[str, tuple[float, tuple[int, ...]]] = {}
        self._claim_errors: set[str] = set()  # inbox names a claim failed for (logged once)
        # Claimed pairs go to the reader thread through _work; what it made of them comes back in _results.
        self._cond = threading.Condition()
        self._work: queue.SimpleQueue[_Claim] = queue.SimpleQueue()
        self._results: list[tuple[_Claim, RecognitionTarget | RecognitionInputError]] = []
        self._outstanding = 0  # claimed, result not yet taken by poll (under _cond)
        self._reader: threading.Thread | None = None  # under _cond
        self.storage: Storage = open_storage(settings.storage)
        self.write_errors = 0  # .reason files, renames and syncs that failed (logged), under _errors_lock
        self._errors_lock = threading.Lock()  # the reader, control, locate and disk threads all write
        self.pruned_files = 0
        self.pruned_bytes = 0
        self._paused = ""  # why claims are paused ("": they are not)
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
            if _lexists(self.root / js.name) or _lexists(self.root / png.name):
                # A newer pair of this id arrived while we were down: moving back would replace it.
                self.finish(tid, ok=False, reason="duplicate target id: a newer target with this id is in the inbox")
                continue
            if _lexists(png):
                os.replace(png, self.root / png.name)
            os.replace(js, self.root / js.name)
            recovered.append(tid)
        for png in sorted(claimed.glob("*.png")):  # image claimed, JSON not yet: put it back too
            os.replace(png, self.root / png.name)
        self.storage.sync_dirs(claimed, self.root)
        if recovered:
            log.warning("recovered %d claimed targets from an earlier run: %s", len(recovered), recovered)
        return recovered

    # -- steady state -------------------------------------------------------------------------
    def poll(self, now: float | None = None, wait_s: float = 0.0) -> tuple[list[RecognitionTarget], list[SpoolFailure]]:
        """Claim complete pairs from the inbox (at most ``max_claims_per_poll``) and return the pairs read
        since the last poll: the valid ones as targets, the others moved to ``failed/`` as failures.
        ``wait_s`` > 0 waits up to that long for every claimed pair to be read (tools and tests; the
        service polls without waiting and gets each pair at a later poll)."""
        now = time.monotonic() if now is None else now
        targets: list[RecognitionTarget] = []
        failures: list[SpoolFailure] = []
        self._collect(targets, failures, 0.0)
        self._scan(now, failures)
        self._collect(targets, failures, wait_s)
        return targets, failures

    def finish(self, target_id: str, ok: bool, reason: str = "") -> None:
        """Move a claimed pair to ``done/`` or ``failed/`` (with ``<id>.reason``), fsync'ed. Never raises:
        a pair that cannot be moved stays in ``claimed/`` (taken over again at the next start), a reason
        that cannot be written is in the log; both are counted in ``write_errors``."""
        dest = self.root / ("done" if ok else "failed")
        claimed = self.root / "claimed"
        if not ok:
            fields = {"TARGET_ID": target_id, "TARGET_EVENT": "failed", "REASON": reason}  # journal fields
            log.warning("target %s failed: %s", target_id, reason, extra=fields)
        try:
            suffix = self._free_suffix(dest, target_id)
            for ext in (".png", ".json"):
                src = claimed / f"{target_id}{ext}"
                if _lexists(src):
                    self.storage.rename(src, dest / f"{target_id}{suffix}{ext}")
        except OSError as exc:
            self._write_failed(f"target {target_id}: cannot move it to {dest.name}/", exc)
            return
        if not ok:
            try:
                self._write_reason(dest / f"{target_id}{suffix}.reason", reason)
            except OSError as exc:
                self._write_failed(f"target {target_id}: cannot write its reason in {dest.name}/", exc)
        try:
            self.storage.sync_dirs(claimed, dest)
        except OSError as exc:
            self._write_failed(f"target {target_id}: cannot sync {dest.name}/", exc)

    def pause_claims(self, reason: str) -> None:
        """Claim nothing new while ``reason`` is not empty (pairs wait in the inbox); ``poll`` still returns
        the pairs already claimed. ``""`` resumes."""
        if reason and not self._paused:
            log.error("spool %s: claims paused: %s (pairs wait in the inbox)", self.root, reason)
        elif self._paused and not reason:
            log.warning("spool %s: claims resumed", self.root)
        self._paused = reason

    @property
    def claims_paused(self) -> str:
        return self._paused

    def prune(self, now_wall: float | None = None) -> PruneResult:
        """Retention of ``done/`` and ``failed/``: delete outcomes past their age, then the oldest until the
        directory is within its size. Errors are logged and counted, never raised."""
        s = self.settings
        now_wall = time.time() if now_wall is None else now_wall
        removed = freed = 0
        kept: dict[str, int] = {}
        for sub, days, mb in (
            ("done", s.done_max_age_days, s.done_max_mb),
            ("failed", s.failed_max_age_days, s.failed_max_mb),
        ):
            groups = self._outcomes(self.root / sub)
            total = sum(size for _, size, _ in groups)
            horizon = now_wall - days * 86400.0 if days > 0 else -math.inf
            cap = mb * 1e6 if mb > 0 else math.inf
            for mtime, size, paths in groups:  # oldest first
                if mtime >= horizon and total <= cap:
                    break
                for path in paths:
                    try:
                        _remove(path)
                    except FileNotFoundError:
                        continue
                    except OSError as exc:
                        self._write_failed(f"retention: cannot delete {path}", exc)
                        continue
                    removed += 1
                total -= size
                freed += size
            kept[sub] = total
        self.pruned_files += removed
        self.pruned_bytes += freed
        if removed:
            log.info("retention: deleted %d file(s), %.1f MB from done/ and failed/", removed, freed / 1e6)
        return PruneResult(removed, freed, kept)

    @staticmethod
    def _outcomes(directory: Path) -> list[tuple[float, int, list[Path]]]:
        """The outcomes in ``directory`` (files sharing a stem: <id>[.n].png/.json/.reason) as (newest
        mtime, bytes, paths), oldest first."""
        groups: dict[str, list[Any]] = {}
        try:
            entries = list(os.scandir(directory))
        except OSError as exc:
            log.error("retention: cannot list %s: %s", directory, exc)
            return []
        for entry in entries:
            try:
                st = entry.stat(follow_symlinks=False)
            except OSError:
                continue
            stem = entry.name.rsplit(".", 1)[0] if "." in entry.name else entry.name
            g = groups.setdefault(stem, [0.0, 0, []])
            g[0] = max(g[0], st.st_mtime)
            # What the file holds on disk: a sparse file (a hostile pair can be one) counts its blocks, not the
            # size it claims, or one such file would make the size cap delete every other outcome.
            g[1] += min(st.st_size, st.st_blocks * 512)
            g[2].append(Path(entry.path))
        return sorted(((g[0], g[1], g[2]) for g in groups.values()), key=lambda g: g[0])

    def _write_failed(self, what: str, exc: OSError) -> None:
        with self._errors_lock:
            self.write_errors += 1
        log.error("spool %s: %s: %s (errno %s)", self.root, what, exc.strerror or exc, exc.errno)

    # -- the caller's thread: list, claim, hand over --------------------------------------------
    def _scan(self, now: float, failures: list[SpoolFailure]) -> None:
        if self._paused:
            return
        try:
            names = sorted(os.listdir(self.root))
        except OSError as exc:
            log.error("cannot list spool %s: %s", self.root, exc)
            return
        claims: list[_Claim] = []
        try:
            self._scan_names(names, now, failures, claims)
        finally:
            for claim in claims:  # the reader syncs the renames to disk before it reads the pair
                self._submit(claim)
        self._sweep(names, now, failures)

    def _scan_names(self, names: list[str], now: float, failures: list[SpoolFailure], claims: list[_Claim]) -> None:
        handled = 0
        for name in names:
            if handled >= self.settings.max_claims_per_poll:
                return
            with self._cond:
                if self._outstanding + len(claims) >= self.settings.max_claims_per_poll:
                    return  # the reader is behind: the rest waits in the inbox
            if not name.endswith(".json") or name.startswith("."):
                continue
            try:
                outcome = self._claim(name, now, claims)
            except OSError as exc:  # the file system refused a rename: skip the pair, try again next poll
                self._log_once(name, f"cannot claim {name!r}", exc)
                continue
            if outcome is None:
                continue
            handled += 1
            if isinstance(outcome, SpoolFailure):
                failures.append(outcome)

    def _claim(self, name: str, now: float, claims: list[_Claim]) -> SpoolFailure | bool | None:
        """One inbox JSON: None (nothing to do yet), a failure (moved to failed/ unclaimed) or True
        (claimed: added to ``claims``, handed to the reader once the renames are synced)."""
        tid = name[: -len(".json")]
        json_path = self.root / name
        png_path = self.root / f"{tid}.png"
        if not ID_PATTERN.fullmatch(tid):
            reason = f"invalid target id in file name {_show(name)}: {ID_CHARS}"
            return self._fail_unclaimed(tid, json_path, png_path, reason)
        if not _lexists(json_path):
            return None  # gone since the listing
        if not _lexists(png_path):
            first = self._first_seen.setdefault(tid, now)
            if now - first < self.settings.image_wait_s:
                return None
            return self._fail_unclaimed(tid, json_path, png_path, f"missing image {png_path.name}")
        self._first_seen.pop(tid, None)
        claimed_json = self.root / "claimed" / name
        claimed_png = self.root / "claimed" / png_path.name
        if _lexists(claimed_json) or _lexists(claimed_png):
            # The claim rename would silently replace the earlier pair of this id still in work.
            reason = "duplicate target id: an earlier target with this id is still being processed"
            return self._fail_unclaimed(tid, json_path, png_path, reason)
        try:
            os.rename(json_path, claimed_json)  # the claim: atomic, only one claimer wins
        except FileNotFoundError:
            return None
        with contextlib.suppress(FileNotFoundError):  # gone since the check: the reader reports it missing
            os.rename(png_path, claimed_png)
        claims.append(_Claim(tid, claimed_json, claimed_png, now))
        return True

    def _sweep(self, names: list[str], now: float, failures: list[SpoolFailure]) -> None:
        """Move to failed/ what no pair will take: an image whose JSON has not come and any file that is not
        ``<id>.png`` / ``<id>.json``, once unchanged for ``orphan_after_s``. Age is the spool's own clock since
        it first saw the file (an mtime can be kept by a copy or set by another host's clock), restarted when
        the file's lstat changes (still being written). lstat only: nothing is followed or opened."""
        present = set(names)
        strays = [n for n in names if _is_stray(n, present)]
        seen, self._strays = self._strays, {}
        moved, budget = 0, self.settings.max_claims_per_poll
        for name in strays:
            first = seen.get(name)
            if first is not None and (now - first[0] < self.settings.orphan_after_s or moved >= budget):
                self._strays[name] = first  # not old enough, or its turn comes at a later poll
                continue
            try:
                sig = _signature(os.lstat(self.root / name))
            except FileNotFoundError:
                continue  # gone since the listing
            except OSError as exc:
                self._log_once(name, f"cannot stat {name!r}", exc)
                continue
            if first is None or first[1] != sig:
                self._strays[name] = (now, sig)  # new, or changed since: the clock starts again
                continue
            tid = _image_id(name)
            if tid is not None and _lexists(self.root / f"{tid}.json"):
                continue  # its JSON came since the listing: the next poll claims the pair
            reason = _stray_reason(name, sig[0], now - first[0])
            try:  # only the file judged here moves: a JSON that comes later fails as 'missing image'
                if tid is not None:
                    failure = self._fail_files(tid, [(self.root / name, ".png")], reason)
                else:
                    failure = self._fail_files(name, [(self.root / name, ".junk")], reason)
            except OSError as exc:  # the file system refused the rename: tried again after another grace
                self._log_once(name, f"cannot move {name!r} to failed/", exc)
                self._strays[name] = (now, sig)
                continue
            if failure is not None:
                moved += 1
                failures.append(failure)

    def _log_once(self, name: str, what: str, exc: OSError) -> None:
        if name not in self._claim_errors:  # once per name, not at every poll
            log.error("spool %s: %s: %s", self.root, what, exc)
            self._claim_errors.add(name)

    def _submit(self, claim: _Claim) -> None:
        with self._cond:
            self._outstanding += 1
            self._work.put(claim)
            if self._reader is None or not self._reader.is_alive():
                self._reader = threading.Thread(target=self._read_loop, name="gangue-spool-reader", daemon=True)
                self._reader.start()

    def _collect(self, targets: list[RecognitionTarget], failures: list[SpoolFailure], wait_s: float) -> None:
        with self._cond:
            if wait_s > 0:
                self._cond.wait_for(lambda: len(self._results) >= self._outstanding, timeout=wait_s)
            results, self._results = self._results, []
            self._outstanding -= len(results)
        for claim, result in results:
            if isinstance(result, RecognitionTarget):
                targets.append(result)
                continue
            self.finish(claim.tid, ok=False, reason=result.message)  # logs and counts what it cannot do
            failures.append(SpoolFailure(claim.tid, result.message))

    # -- the reader thread: read, validate, decode -----------------------------------------------
    def _read_loop(self) -> None:
        while True:
            try:
                claim = self._work.get(timeout=READER_IDLE_S)
            except queue.Empty:
                with self._cond:
                    if self._work.empty():
                        self._reader = None
                        return
                continue
            result: RecognitionTarget | RecognitionInputError
            try:
                # The claim on disk before anything is done with the pair: after a power cut a pair whose
                # grasp was handed over comes back from claimed/ (flagged recovered), never from the inbox.
                self.storage.sync_dirs(self.root, self.root / "claimed")
            except OSError as exc:
                self._write_failed("cannot sync the claims", exc)
            try:
                result = self._read(claim)
            except RecognitionInputError as exc:
                result = exc
            except Exception as exc:  # a bug on one pair must not stop the reader: the pair fails, named
                log.exception("target %s: reading the pair failed", claim.tid)
                result = RecognitionInputError(claim.tid, f"internal error reading the pair: {exc!r}"[:300])
            with self._cond:
                self._results.append((claim, result))
                self._cond.notify_all()

    def _read(self, claim: _Claim) -> RecognitionTarget:
        s = self.settings
        tid, json_name, image_name = claim.tid, claim.json_path.name, claim.image_path.name
        data = read_regular_file(tid, claim.json_path, s.max_json_bytes, "max_json_bytes")
        doc = read_recognition_json(tid, json_name, data, s.max_json_depth)
        encoded = read_regular_file(tid, claim.image_path, s.max_image_bytes, "max_image_bytes")
        header = read_image_header(tid, image_name, encoded)
        check_image_header(tid, image_name, header, s.max_image_pixels)
        fields = check_recognition(
            doc, tid, (header.width, header.height), self.classes, self.encoder_modulus, s.max_polygon_points
        )
        image = decode_image(tid, image_name, encoded, header)
        return RecognitionTarget(image=image, claimed_at=claim.claimed_at, **fields)

    # -- internals ----------------------------------------------------------------------------
    def _fail_unclaimed(self, tid: str, json_path: Path, png_path: Path, reason: str) -> SpoolFailure | None:
        self._first_seen.pop(tid, None)
        return self._fail_files(tid, [(png_path, ".png"), (json_path, ".json")], reason)

    def _fail_files(self, tid: str, files: list[tuple[Path, str]], reason: str) -> SpoolFailure | None:
        """Move ``files`` (path, extension there) from the inbox to failed/ under one safe name beside
        ``<name>.reason``; what is gone already is skipped (None: all of them). Nothing is opened or deleted."""
        dest = self.root / "failed"
        safe = tid if ID_PATTERN.fullmatch(tid) else re.sub(r"[^A-Za-z0-9._-]", "_", tid).lstrip(".")[:64]
        safe = safe or "unnamed"
        suffix = self._free_suffix(dest, safe)
        moved = 0
        for src, ext in files:
            with contextlib.suppress(FileNotFoundError):
                os.rename(src, dest / f"{safe}{suffix}{ext}")
                moved += 1
        if not moved:
            return None  # all gone since the listing: nothing to give a reason for
        log.warning(
            "target %r failed: %s", tid, reason, extra={"TARGET_ID": tid, "TARGET_EVENT": "failed", "REASON": reason}
        )
        try:
            self._write_reason(dest / f"{safe}{suffix}.reason", reason)
        except OSError as exc:
            self._write_failed(f"target {tid!r}: cannot write its reason in failed/", exc)
        try:
            self.storage.sync_dirs(self.root, dest)
        except OSError as exc:
            self._write_failed("cannot sync failed/", exc)
        return SpoolFailure(tid, reason)

    @staticmethod
    def _free_suffix(dest: Path, tid: str) -> str:
        """Never overwrite an earlier outcome of the same id: add a numeric suffix instead."""
        suffix, n = "", 1
        while any(_lexists(dest / f"{tid}{suffix}{ext}") for ext in (".json", ".png", ".junk", ".reason")):
            suffix = f".{n}"
            n += 1
        return suffix

    def _write_reason(self, path: Path, reason: str) -> None:
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        text = f"{reason}\nfailed at {stamp}\n".encode("utf-8", errors="backslashreplace")
        self.storage.write_new(path, text, sync_dir=False)  # the caller syncs the directory with its renames


# -- reading one file -------------------------------------------------------------------------------

_OPEN_FLAGS = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0)
_READ_CHUNK = 1 << 20


def _lexists(path: Path) -> bool:
    """True for anything at ``path``, a dangling symlink included (Path.exists follows links)."""
    return os.path.lexists(path)


def _remove(path: Path) -> None:
    """Delete an outcome's file; a directory (a refused one, moved there whole) with all it holds."""
    try:
        os.unlink(path)  # a symlink is removed itself, never followed
    except IsADirectoryError:
        shutil.rmtree(path)  # never follows a link inside it


def _is_stray(name: str, present: set[str]) -> bool:
    """``name`` in the inbox is neither a JSON (claimed or refused by the claim) nor the image of one."""
    if name in NOT_STRAY:
        return False
    if name.endswith(".json") and not name.startswith("."):
        return False
    return not (name.endswith(".png") and f"{name[: -len('.png')]}.json" in present)


def _signature(st: os.stat_result) -> tuple[int, ...]:
    """What changes while a file is written, renamed over or replaced (lstat: a link is not followed)."""
    return (st.st_mode, st.st_ino, st.st_size, st.st_mtime_ns)


def _image_id(name: str) -> str | None:
    """The id of ``<id>.png``, None for any other name."""
    tid = name[: -len(".png")]
    return tid if name.endswith(".png") and ID_PATTERN.fullmatch(tid) else None


def _stray_reason(name: str, mode: int, age_s: float) -> str:
    kind = "" if stat.S_ISREG(mode) else f", {_file_kind(mode)}"
    tid = _image_id(name)
    if tid is not None:
        return f"image without its JSON for {age_s:.0f} s ({tid}.json never came{kind})"
    if name.startswith("."):
        why = f"a temporary name left unchanged for {age_s:.0f} s"
    elif name.endswith(".png"):
        why = f"an <id> is {ID_CHARS}"
    else:
        why = "the spool takes <id>.png and <id>.json only"
    return f"not a spool file name: {_show(name)} ({why}{kind})"


def _file_kind(mode: int) -> str:
    for test, kind in (
        (stat.S_ISLNK, "a symbolic link"),
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
    ):
        if test(mode):
            return kind
    return "not a plain file"


def _what(path: Path) -> str:
    """The reason's opening words for a problem with this file (JSON or image)."""
    return f"malformed JSON in {path.name}" if path.suffix == ".json" else f"bad image {path.name}"


def read_regular_file(tid: str, path: Path, limit: int, limit_name: str) -> bytes:
    """The bytes of ``path`` if it is a regular file of at most ``limit`` bytes. Symlinks, FIFOs,
    directories and devices are refused by lstat before any open, and again by fstat of the opened
    descriptor (no-follow, non-blocking), so nothing can be swapped in between."""
    what = _what(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        raise RecognitionInputError(
            tid, f"missing {'JSON' if path.suffix == '.json' else 'image'} {path.name}"
        ) from None
    except OSError as exc:
        raise RecognitionInputError(tid, f"{what}: cannot stat: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise RecognitionInputError(tid, f"{what}: {_file_kind(st.st_mode)}, not a regular file")
    try:
        fd = os.open(path, _OPEN_FLAGS)
    except OSError as exc:  # ELOOP: a symlink swapped in since the lstat
        raise RecognitionInputError(tid, f"{what}: cannot open: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise RecognitionInputError(tid, f"{what}: {_file_kind(st.st_mode)}, not a regular file")
        if st.st_size == 0:
            raise RecognitionInputError(tid, f"{what}: the file is empty")
        cap = f"spool.{limit_name} ({limit})"
        if st.st_size > limit:
            raise RecognitionInputError(tid, f"{what}: {st.st_size} bytes, more than {cap}")
        chunks: list[bytes] = []
        total = 0
        while total <= limit:  # the file may grow after the fstat: never read more than limit + 1
            chunk = os.read(fd, min(_READ_CHUNK, limit + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
        if total > limit:
            raise RecognitionInputError(tid, f"{what}: more bytes than {cap}")
        return b"".join(chunks)
    except OSError as exc:
        raise RecognitionInputError(tid, f"{what}: cannot read: {exc.strerror}") from None
    finally:
        os.close(fd)


# -- the JSON ----------------------------------------------------------------------------------------

# A JSON string, terminated or running to the end of the data: it always matches from its opening quote,
# so a search never backtracks over the rest of the data (linear time on any input).
_JSON_STRING = re.compile(rb'"(?:[^"\\]++|\\.)*+(?:"|\\?\Z)', re.DOTALL)
_OPEN = np.zeros(256, np.int8)
_OPEN[[ord("["), ord("{")]] = 1
_OPEN[[ord("]"), ord("}")]] = -1


def json_nesting_depth(data: bytes) -> int:
    """The deepest [ / { nesting of JSON text, outside strings, without parsing it (no recursion)."""
    skeleton = _JSON_STRING.sub(b"", data)
    steps = _OPEN[np.frombuffer(skeleton, np.uint8)]
    return int(np.cumsum(steps, dtype=np.int64).max(initial=0))


def read_recognition_json(tid: str, name: str, data: bytes, max_depth: int) -> Any:
    """Parse recognition JSON bytes; anything wrong raises RecognitionInputError naming ``name``."""
    what = f"malformed JSON in {name}"
    depth = json_nesting_depth(data)
    if depth > max_depth:
        raise RecognitionInputError(
            tid, f"{what}: nested {depth} levels deep, more than spool.max_json_depth ({max_depth})"
        )
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RecognitionInputError(tid, f"{what}: not UTF-8 ({exc.reason} at byte {exc.start})") from None

    def pairs(items: list[tuple[str, Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, value in items:
            if key in out:
                raise RecognitionInputError(tid, f"{what}: duplicate key {_show(key)}")
            out[key] = value
        return out

    def integer(literal: str) -> int:
        digits = len(literal.lstrip("-"))
        if digits > MAX_INT_DIGITS:
            raise RecognitionInputError(tid, f"{what}: an integer of {digits} digits (integers are at most 64-bit)")
        return int(literal)

    try:
        return json.loads(text, object_pairs_hook=pairs, parse_int=integer)
    except RecognitionInputError:
        raise
    except json.JSONDecodeError as exc:
        raise RecognitionInputError(tid, f"{what}: {exc}") from None
    except (ValueError, RecursionError) as exc:  # a number Python cannot convert; nesting (checked above)
        raise RecognitionInputError(tid, f"{what}: {_show(str(exc))}") from None


def _show(value: Any) -> str:
    """``repr`` of a value for a reason: escaped (no forged lines), cut to SHOWN_CHARS."""
    text = repr(value)
    return text if len(text) <= SHOWN_CHARS else text[: SHOWN_CHARS - 3] + "..."


def _path_text(path: tuple[str | int, ...]) -> str:
    out = ""
    for part in path:
        if isinstance(part, int):
            out += f"[{part}]"
        elif re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]{0,40}", part):
            out += f".{part}" if out else part
        else:
            out += f"[{_show(part)}]"
    return out or "top level"


def check_recognition(
    doc: Any,
    tid: str,
    image_size: tuple[int, int],
    classes: Mapping[str, int],
    encoder_modulus: int = 1 << 32,
    max_polygon_points: int = 4096,
    name: str = "",
) -> dict[str, Any]:
    """Validate one recognition document against an image of ``image_size`` (width, height): the
    RecognitionTarget fields except the image and claim time. Every error names the key that is wrong."""
    name = name or f"{tid}.json"

    def bad(message: str) -> RecognitionInputError:
        return RecognitionInputError(tid, f"bad value in {name}: {message}")

    def number(value: Any, key: str, lo: float = -math.inf, hi: float = math.inf) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise bad(f"{key} must be a finite number, got {_show(value)}")
        if isinstance(value, int) and not -INT64 <= value < INT64:
            raise bad(f"{key} is an integer outside the 64-bit range")
        if not math.isfinite(value):
            raise bad(f"{key} must be a finite number, got {_show(value)}")
        if not lo <= value <= hi:
            raise bad(f"{key} must lie in [{lo:g}, {hi:g}], got {_show(value)}")
        return float(value)

    if not isinstance(doc, dict):
        raise bad(f"JSON top level must be an object, got {type(doc).__name__}")
    if "id" in doc:
        given = doc["id"]
        if isinstance(given, bool) or not isinstance(given, str | int) or str(given) != tid:
            raise bad(f"id {_show(given)} does not match the file name {tid!r}")
    cls = doc.get("class")
    if not isinstance(cls, str) or cls not in classes:
        raise bad(f"class {_show(cls)} is not one of {', '.join(sorted(classes))}")
    count = doc.get("encoder_count")
    if isinstance(count, bool) or not isinstance(count, int) or not 0 <= count < encoder_modulus:
        raise bad(f"encoder_count must be an integer in [0, {encoder_modulus}), got {_show(count)}")
    pos = doc.get("belt_position_mm")
    if isinstance(pos, dict):
        pos = [pos.get("x"), pos.get("y")]
    if not isinstance(pos, list) or len(pos) != 2:
        raise bad("belt_position_mm must be [x, y] or {x:, y:}")
    xy = (
        number(pos[0], "belt_position_mm.x", -MAX_BELT_MM, MAX_BELT_MM),
        number(pos[1], "belt_position_mm.y", -MAX_BELT_MM, MAX_BELT_MM),
    )
    polygon = _target_polygon(doc.get("target"), image_size, max_polygon_points, bad, number)
    if "size_mm" in doc:
        size = doc["size_mm"]
        for i, v in enumerate(size if isinstance(size, list) and size else [size]):
            number(v, f"size_mm[{i}]" if isinstance(size, list) else "size_mm", 1e-3, MAX_SIZE_MM)
    if "mm_per_px" in doc:
        number(doc["mm_per_px"], "mm_per_px", 1e-6, MAX_MM_PER_PX)
    # Every other number anywhere in the document: finite, and integers within 64 bits.
    stack: list[tuple[tuple[str | int, ...], Any]] = [((), doc)]
    while stack:
        path, value = stack.pop()
        if isinstance(value, dict):
            stack.extend(((*path, k), v) for k, v in value.items())
        elif isinstance(value, list):
            stack.extend(((*path, i), v) for i, v in enumerate(value))
        elif isinstance(value, int | float) and not isinstance(value, bool):
            number(value, _path_text(path))
    extra = {k: v for k, v in doc.items() if k not in {"id", "class", "encoder_count", "belt_position_mm", "target"}}
    return {
        "target_id": tid,
        "class_name": cls,
        "class_code": classes[cls],
        "encoder_count": count,
        "belt_xy_mm": xy,
        "polygon": polygon,
        "extra": extra,
    }


def parse_recognition(
    doc: Any,
    tid: str,
    image: np.ndarray,
    classes: Mapping[str, int],
    encoder_modulus: int = 1 << 32,
    claimed_at: float = 0.0,
) -> RecognitionTarget:
    """Validate one recognition document for a decoded image; every error names the key that is wrong."""
    fields = check_recognition(doc, tid, (image.shape[1], image.shape[0]), classes, encoder_modulus)
    return RecognitionTarget(image=image, claimed_at=claimed_at, **fields)


def _target_polygon(target: Any, image_size: tuple[int, int], max_points: int, bad: Any, number: Any) -> np.ndarray:
    width, height = image_size
    if not isinstance(target, dict) or not ({"box", "polygon"} & set(target)):
        raise bad("target must be an object with 'box' [x0, y0, x1, y1] or 'polygon'")
    if "polygon" in target:
        raw = target["polygon"]
        if isinstance(raw, list) and len(raw) > max_points:
            raise bad(f"target.polygon has {len(raw)} points, more than spool.max_polygon_points ({max_points})")
        if not isinstance(raw, list) or len(raw) < 3 or not all(isinstance(p, list) and len(p) == 2 for p in raw):
            raise bad("target.polygon must be a list of at least 3 [x, y] points")
        pts = np.array(
            [[number(v, f"target.polygon[{i}][{j}]") for j, v in enumerate(p)] for i, p in enumerate(raw)],
            dtype=np.float32,
        )
    else:
        box = target["box"]
        if not isinstance(box, list) or len(box) != 4:
            raise bad("target.box must be [x0, y0, x1, y1]")
        x0, y0, x1, y1 = (number(v, f"target.box[{i}]") for i, v in enumerate(box))
        if x1 <= x0 or y1 <= y0:
            raise bad(f"target.box is empty or inverted: {_show(box)}")
        pts = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float32)
    tol = 2.0  # a box edge on the last pixel column is fine
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if lo[0] < -tol or lo[1] < -tol or hi[0] > width + tol or hi[1] > height + tol:
        raise bad(f"target lies outside the {width}x{height} recognition image")
    if abs(cv2.contourArea(pts)) < 16.0:
        raise bad("target area is below 16 px²")
    return pts


# -- the image ---------------------------------------------------------------------------------------

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"
# JPEG start-of-frame markers (baseline, extended, progressive, lossless; Huffman and arithmetic).
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_JPEG_STANDALONE = {0x01, *range(0xD0, 0xD8)}  # TEM, RST0-7: no length field
_JPEG_MAX_MARKERS = 1000  # real files have a few dozen segments before the frame header
_TIFF_SHORT, _TIFF_LONG = 3, 4


def read_image_header(tid: str, name: str, data: bytes) -> ImageHeader:
    """Format and size of an encoded image from its header alone (PNG IHDR, JPEG SOF, BMP info header,
    TIFF first IFD), and a check that a PNG or JPEG file is complete. Other formats are refused."""

    def unreadable(message: str) -> RecognitionInputError:
        return RecognitionInputError(tid, f"unreadable image {name}: {message}")

    try:
        if data.startswith(_PNG_SIGNATURE):
            header = _png_header(data, unreadable)
        elif data.startswith(b"\xff\xd8\xff"):
            header = _jpeg_header(data, unreadable)
        elif data.startswith(b"BM"):
            header = _bmp_header(data, unreadable)
        elif data.startswith((b"II*\x00", b"MM\x00*")):
            header = _tiff_header(data, unreadable)
        else:
            raise unreadable(f"not a PNG, JPEG, BMP or TIFF file (it starts {data[:8].hex(' ')})")
    except struct.error:
        raise unreadable("the header is cut short") from None
    if header.width <= 0 or header.height <= 0:
        raise unreadable(f"the header gives a size of {header.width}x{header.height}")
    return header


def _png_header(data: bytes, unreadable: Any) -> ImageHeader:
    length, kind, width, height, depth = struct.unpack_from(">I4sIIB", data, 8)
    if kind != b"IHDR" or length != 13:
        raise unreadable("PNG without its IHDR header chunk")
    if data.rfind(_PNG_END) < 33:
        raise unreadable("PNG without its IEND chunk (the file is cut short)")
    return ImageHeader("PNG", width, height, depth)


def _jpeg_header(data: bytes, unreadable: Any) -> ImageHeader:
    i = 2
    for _ in range(_JPEG_MAX_MARKERS):
        if i + 4 > len(data):
            break
        if data[i] != 0xFF:
            raise unreadable(f"JPEG marker expected at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _JPEG_STANDALONE:
            i += 2
            continue
        if marker in (0xD9, 0xDA):
            raise unreadable("JPEG without a frame header before its scan")
        (length,) = struct.unpack_from(">H", data, i + 2)
        if marker in _JPEG_SOF:
            precision, height, width, components = struct.unpack_from(">BHHB", data, i + 4)
            if components not in (1, 3):
                raise unreadable(f"JPEG of {components} colour components (grey or colour needed)")
            if data.rfind(b"\xff\xd9") < i:
                raise unreadable("JPEG without its end-of-image marker (the file is cut short)")
            return ImageHeader("JPEG", width, height, precision)
        if length < 2:
            raise unreadable(f"JPEG segment of length {length} at byte {i}")
        i += 2 + length
    if i + 4 > len(data):
        raise unreadable("JPEG without a frame header")
    raise unreadable(f"JPEG without a frame header in its first {_JPEG_MAX_MARKERS} markers")


def _bmp_header(data: bytes, unreadable: Any) -> ImageHeader:
    (offset,) = struct.unpack_from("<I", data, 10)
    (info_size,) = struct.unpack_from("<I", data, 14)
    if info_size == 12:
        width, height, _, bits = struct.unpack_from("<HHHH", data, 18)
        compression = 0
    elif info_size >= 40:
        width, height, _, bits, compression = struct.unpack_from("<iiHHI", data, 18)
        height = abs(height)  # negative: rows stored top-down
    else:
        raise unreadable(f"BMP with an info header of {info_size} bytes")
    if bits not in (1, 4, 8, 16, 24, 32):
        raise unreadable(f"BMP of {bits} bits per pixel")
    if compression in (0, 3) and width > 0:  # uncompressed: the pixel array's size is known
        row = (width * bits + 31) // 32 * 4
        if offset + row * height > len(data):
            raise unreadable("BMP pixel data is cut short")
    return ImageHeader("BMP", width, height)


def _tiff_header(data: bytes, unreadable: Any) -> ImageHeader:
    order = "<" if data.startswith(b"II") else ">"
    (ifd,) = struct.unpack_from(f"{order}I", data, 4)
    (entries,) = struct.unpack_from(f"{order}H", data, ifd)
    tags: dict[int, int] = {}
    for k in range(entries):
        entry = ifd + 2 + 12 * k
        tag, kind, count = struct.unpack_from(f"{order}HHI", data, entry)
        if tag not in (256, 257, 258) or kind not in (_TIFF_SHORT, _TIFF_LONG) or count < 1:
            continue
        fmt = f"{order}H" if kind == _TIFF_SHORT else f"{order}I"
        at = entry + 8  # the value itself if it fits 4 bytes, else the offset of the values
        if count * struct.calcsize(fmt) > 4:
            (at,) = struct.unpack_from(f"{order}I", data, at)
        (tags[tag],) = struct.unpack_from(fmt, data, at)  # the first value (BitsPerSample: per sample)
    if 256 not in tags or 257 not in tags:
        raise unreadable("TIFF without its image width and length")
    return ImageHeader("TIFF", tags[256], tags[257], tags.get(258, 1))


def check_image_header(tid: str, name: str, header: ImageHeader, max_pixels: int) -> None:
    """Refuse an image by its header size before a byte of it is decoded."""
    w, h = header.width, header.height
    if header.sample_bits > 8:
        raise RecognitionInputError(
            tid, f"bad image {name}: image must be 8-bit, the header says {header.sample_bits}-bit"
        )
    if w * h > max_pixels:
        raise RecognitionInputError(
            tid, f"bad image {name}: {w}x{h} is {w * h} pixels, more than spool.max_image_pixels ({max_pixels})"
        )
    if min(w, h) < MIN_IMAGE_SIDE:
        raise RecognitionInputError(tid, f"bad image {name}: image too small: {w}x{h}")


def decode_image(tid: str, name: str, data: bytes, header: ImageHeader) -> np.ndarray:
    """Decode an image whose header passed ``check_image_header``: 8-bit BGR of the header's size."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise RecognitionInputError(tid, f"unreadable image {name}: the {header.format} data does not decode")
    if image.dtype != np.uint8:
        raise RecognitionInputError(tid, f"bad image {name}: image must be 8-bit, got {image.dtype}")
    if image.shape[:2] != (header.height, header.width):
        raise RecognitionInputError(
            tid,
            f"unreadable image {name}: decoded {image.shape[1]}x{image.shape[0]}, "
            f"the header says {header.width}x{header.height}",
        )
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    elif image.shape[2] != 3:
        raise RecognitionInputError(tid, f"bad image {name}: {image.shape[2]} channels (grey or colour needed)")
    return image


def load_image(tid: str, path: Path, settings: SpoolSettings) -> np.ndarray:
    """A recognition image file read and decoded under the spool's caps (tools that read one pair)."""
    data = read_regular_file(tid, path, settings.max_image_bytes, "max_image_bytes")
    header = read_image_header(tid, path.name, data)
    check_image_header(tid, path.name, header, settings.max_image_pixels)
    return decode_image(tid, path.name, data, header)
