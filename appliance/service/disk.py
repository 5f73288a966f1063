"""The disk watch: free space on the spool's and the journal's file systems, and the spool's retention.

``check`` runs on the service's ``disk`` thread (once a second, watched like the pipeline threads):

- retention first, at start and then every ``spool.prune_interval_s``: ``SpoolDirectory.prune``
  deletes outcomes in ``done/`` and ``failed/`` past their age and beyond their size, oldest first;
- then the free bytes of both file systems (``gangue_disk_free_bytes``). Below ``spool.min_free_mb``
  on either, ``low`` says where and how much: the service raises the ``disk`` fault bit, ``/health``
  reports it, and the spool claims nothing new until there is room again. Pairs wait in the inbox
  untouched and nothing already claimed is dropped: what the service holds is finished (``done/``,
  ``failed/`` with its reason, the journal) in the room the threshold keeps for it.
"""

from __future__ import annotations

import logging
from pathlib import Path

from appliance.base.storage import Storage
from appliance.spool import SpoolDirectory

log = logging.getLogger("appliance.service.disk")

FILE_SYSTEMS = ("spool", "state")  # the spool directory; state_dir (the PLC delivery journal)


class DiskWatch:
    def __init__(self, spool: SpoolDirectory, state_dir: Path, journal_storage: Storage) -> None:
        self.spool = spool
        self._where = {"spool": (spool.root, spool.storage), "state": (state_dir, journal_storage)}
        self.free: dict[str, int] = {}  # file system -> free bytes at the last check
        self.low = ""  # where space is short, in words; "" when it is not
        self._next_prune = 0.0
        self._errors: set[str] = set()  # file systems whose statvfs failed (logged once)

    def check(self, now: float) -> None:
        """Prune when due, then measure the free space and pause or resume the spool's claims."""
        if now >= self._next_prune:
            self._next_prune = now + self.spool.settings.prune_interval_s
            self.spool.prune()
        min_free_mb = self.spool.settings.min_free_mb
        short: list[str] = []
        for name, (path, storage) in self._where.items():
            try:
                free = storage.free_bytes(_existing(path))
            except OSError as exc:
                if name not in self._errors:
                    log.error("cannot read the free space of %s: %s", path, exc)
                    self._errors.add(name)
                continue
            self._errors.discard(name)
            self.free[name] = free
            if free < min_free_mb * 1e6:
                short.append(f"{free / 1e6:.0f} MB free on {path} ({name}), below spool.min_free_mb ({min_free_mb:g})")
        low = "; ".join(short)
        if low != self.low:
            if low:
                log.error("disk space low: %s", low)
            else:
                log.warning("disk space above spool.min_free_mb (%g MB) again", min_free_mb)
        self.low = low
        self.spool.pause_claims(f"disk space low: {low}" if low else "")


def _existing(path: Path) -> Path:
    """``path``, or its nearest existing parent (state_dir before the journal's first write)."""
    for p in (path, *path.parents):
        if p.exists():
            return p
    return path
