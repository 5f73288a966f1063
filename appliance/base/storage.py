"""Durable file writes for the spool and the delivery journal, behind a writer chosen in config.

Every write is fsync'ed, and so is the directory whose entries it changes (a new file, a rename), so
what a caller was told is on disk survives a power cut. A failed write never leaves a partial file
behind to hold the space a full disk needs back: it is removed before the error is raised.

Backends (``storage.backend``):

- ``os``: the file system.
- ``faulty``: fault injection for tests and drills: the writes fail (``storage.errno``, ENOSPC by
  default) once ``storage.fail_after_bytes`` bytes went through this writer, or while the file
  ``storage.fail_while`` exists; a write cut by the byte budget writes the part that fits first, as a
  full disk does. ``free_bytes`` reports 0 while it fails. Renames and directory syncs still work.
"""

from __future__ import annotations

import contextlib
import errno as errno_codes
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from appliance.base.registry import BackendRegistry
from appliance.base.settings import setting

ErrnoName = Literal["ENOSPC", "EIO", "EDQUOT", "EROFS"]


@dataclass(frozen=True)
class StorageSettings:
    backend: str = setting("os", doc="File writer: os (the file system) or faulty (fault injection: writes fail)")
    fail_after_bytes: int = setting(
        0, doc="faulty: writes fail once this many bytes went through this writer (0: not by count)", min=0
    )
    fail_while: Path | None = setting(None, doc="faulty: writes fail while this file exists (none: not by file)")
    errno: ErrnoName = setting("ENOSPC", doc="faulty: the error a failing write raises")


class AppendFile:
    """A file opened for appending; ``append`` returns once the bytes are on disk."""

    def __init__(self, storage: Storage, path: Path) -> None:
        self.path = path
        self._storage = storage
        self._fd: int | None = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o644)

    def append(self, data: bytes) -> None:
        if self._fd is None:
            raise OSError(errno_codes.EBADF, "closed", str(self.path))
        self._storage._write(self._fd, data)
        os.fsync(self._fd)

    def close(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)


class Storage:
    """The ``os`` writer. Thread-safe (no state of its own)."""

    name = "os"

    def __init__(self, settings: StorageSettings | None = None) -> None:
        self.settings = settings or StorageSettings()

    def write_new(self, path: Path, data: bytes, *, sync_dir: bool = True) -> None:
        """Create ``path`` (replacing any file there) with ``data``, fsync it and (``sync_dir``) its directory."""
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o644)
        try:
            self._write(fd, data)
            os.fsync(fd)
        except OSError:
            os.close(fd)
            with contextlib.suppress(OSError):
                os.unlink(path)  # give the space back: a full disk needs every byte
            raise
        os.close(fd)
        if sync_dir:
            self.sync_dirs(path.parent)

    def write_atomic(self, path: Path, data: bytes) -> None:
        """Replace ``path`` by ``data`` all at once: a temporary file, fsync, rename, fsync of the directory."""
        tmp = path.with_name(f".{path.name}.tmp")
        self.write_new(tmp, data, sync_dir=False)
        os.replace(tmp, path)
        self.sync_dirs(path.parent)

    def open_append(self, path: Path) -> AppendFile:
        return AppendFile(self, path)

    def rename(self, src: Path, dst: Path) -> None:
        """``os.replace`` (the caller syncs the directories, once for a batch of renames)."""
        os.replace(src, dst)

    @staticmethod
    def sync_dirs(*dirs: Path) -> None:
        """fsync each directory, so the renames and new files in it are on disk."""
        for d in dict.fromkeys(dirs):
            fd = os.open(d, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)

    def free_bytes(self, path: Path) -> int:
        """Bytes an unprivileged writer may still use on the file system of ``path``."""
        st = os.statvfs(path)
        return int(st.f_bavail * st.f_frsize)

    def _write(self, fd: int, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            view = view[n:]


class FaultyStorage(Storage):
    """The ``faulty`` writer (see the module docstring). Thread-safe."""

    name = "faulty"

    def __init__(self, settings: StorageSettings | None = None) -> None:
        super().__init__(settings)
        self.written = 0  # bytes that went through, under _lock
        self._lock = threading.Lock()

    def failing(self) -> bool:
        s = self.settings
        if s.fail_while is not None and os.path.lexists(s.fail_while):
            return True
        with self._lock:
            return bool(s.fail_after_bytes) and self.written >= s.fail_after_bytes

    def free_bytes(self, path: Path) -> int:
        if self.failing():
            return 0
        real = super().free_bytes(path)
        if not self.settings.fail_after_bytes:
            return real
        with self._lock:
            return max(0, min(real, self.settings.fail_after_bytes - self.written))

    def _error(self) -> OSError:
        code = getattr(errno_codes, self.settings.errno)
        return OSError(code, f"{os.strerror(code)} (storage.backend faulty)")

    def _write(self, fd: int, data: bytes) -> None:
        s = self.settings
        if s.fail_while is not None and os.path.lexists(s.fail_while):
            raise self._error()
        take = len(data)
        if s.fail_after_bytes:
            with self._lock:
                take = max(0, min(take, s.fail_after_bytes - self.written))
                self.written += take
        if take:
            super()._write(fd, data[:take])
        if take < len(data):
            raise self._error()


registry: BackendRegistry[Storage] = BackendRegistry(
    "storage", {"os": "appliance.base.storage:Storage", "faulty": "appliance.base.storage:FaultyStorage"}
)


def open_storage(settings: StorageSettings) -> Storage:
    return registry.load(settings.backend)(settings)
