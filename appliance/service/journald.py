"""Log records as systemd journal entries with fields: journald's native protocol, written here (stdlib only).

Each record is one datagram to journald's socket (``/run/systemd/journal/socket``; a namespace's is
``/run/systemd/journal.NAMESPACE/socket``): one ``KEY=VALUE`` line per field, or, for a value holding a
newline, ``KEY``, a newline, the value's length as a little-endian 64-bit integer, the value and a
newline. A payload too big for one datagram goes as a sealed memfd passed over the socket (SCM_RIGHTS),
as libsystemd's ``sd_journal_send`` does. The fields:

- ``MESSAGE`` (the formatted line, a traceback included), ``PRIORITY`` (syslog: 7 DEBUG ... 2 CRITICAL),
  ``SYSLOG_IDENTIFIER`` (``gangue``), ``LOGGER``, ``THREAD_NAME``, ``CODE_FILE``, ``CODE_LINE``,
  ``CODE_FUNC``;
- every upper-case attribute a log call passes with ``extra=``: ``TARGET_ID``, ``REASON``,
  ``TARGET_EVENT``, ``SEQ`` on the target events of the pipeline and the spool, so that
  ``journalctl -u gangue TARGET_ID=r-123`` finds one target's story.

journald stamps the time, the unit, the PID and the rest of its trusted ``_`` fields itself. A record
the journal does not take (no journald, a full socket) goes to the fallback handler, stderr, instead:
no line is lost. systemd says a service's stderr is connected to the journal when ``JOURNAL_STREAM``
holds stderr's ``device:inode`` (``journal_stream_is_stderr``); ``gangue run`` then logs through this
handler (``log_target: auto``).
"""

from __future__ import annotations

import array
import errno
import fcntl
import logging
import os
import re
import socket
import struct
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TextIO

JOURNAL_SOCKET = Path("/run/systemd/journal/socket")
IDENTIFIER = "gangue"
# The structured fields a log call may pass with extra=: journald's rule for a field name (upper-case
# letters, digits and underscores, at most 64, not starting with "_": those are journald's own).
FIELD_NAME = re.compile(r"[A-Z][A-Z0-9_]{0,63}")
PRIORITIES = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}
SEND_TIMEOUT_S = 0.5  # a journald that does not read: the record goes to stderr instead of stalling a thread
_OWN = frozenset(
    {"MESSAGE", "PRIORITY", "SYSLOG_IDENTIFIER", "LOGGER", "THREAD_NAME", "CODE_FILE", "CODE_LINE", "CODE_FUNC"}
)
_SEALS = fcntl.F_SEAL_SHRINK | fcntl.F_SEAL_GROW | fcntl.F_SEAL_WRITE | fcntl.F_SEAL_SEAL


def priority(levelno: int) -> int:
    """The syslog priority of a logging level (a level between two named ones takes the lower's)."""
    for level in sorted(PRIORITIES, reverse=True):
        if levelno >= level:
            return PRIORITIES[level]
    return 7


def journal_stream_is_stderr(environ: Mapping[str, str] | None = None, stream: TextIO | None = None) -> bool:
    """systemd's rule: stderr is the journal when ``JOURNAL_STREAM`` equals its ``st_dev:st_ino``."""
    value = (os.environ if environ is None else environ).get("JOURNAL_STREAM", "")
    if ":" not in value:
        return False
    try:
        st = os.fstat((sys.stderr if stream is None else stream).fileno())
    except (OSError, ValueError, AttributeError):  # closed, or not a real file (a test's capture)
        return False
    return value == f"{st.st_dev}:{st.st_ino}"


def encode(fields: Iterable[tuple[str, str]]) -> bytes:
    """The native protocol's payload of ``fields``: ``KEY=VALUE\\n``, or the length-prefixed binary form
    for a value with a newline."""
    out = bytearray()
    for key, value in fields:
        name = key.encode("ascii")
        data = value.encode("utf-8", "replace")
        if b"\n" in data:
            out += name + b"\n" + struct.pack("<Q", len(data)) + data + b"\n"
        else:
            out += name + b"=" + data + b"\n"
    return bytes(out)


def record_fields(record: logging.LogRecord, message: str, identifier: str = IDENTIFIER) -> list[tuple[str, str]]:
    """The journal fields of a record: the standard ones, then its upper-case ``extra=`` attributes."""
    own: list[tuple[str, object]] = [
        ("MESSAGE", message),
        ("PRIORITY", priority(record.levelno)),
        ("SYSLOG_IDENTIFIER", identifier),
        ("LOGGER", record.name),
        ("THREAD_NAME", record.threadName),
        ("CODE_FILE", record.pathname),
        ("CODE_LINE", record.lineno),
        ("CODE_FUNC", record.funcName),  # None in a record made by hand: left out
    ]
    extra = [(k, v) for k, v in record.__dict__.items() if k not in _OWN and FIELD_NAME.fullmatch(k)]
    return [(key, str(value)) for key, value in own + extra if value is not None]


class JournalHandler(logging.Handler):
    """A logging handler that writes each record as a journal entry (the module's docstring).

    ``fallback`` takes the records the journal does not (stderr in ``gangue run``): the socket missing,
    journald not reading within ``SEND_TIMEOUT_S``; without one, logging's own error report.
    """

    def __init__(
        self,
        socket_path: str | Path = JOURNAL_SOCKET,
        identifier: str = IDENTIFIER,
        fallback: logging.Handler | None = None,
    ) -> None:
        super().__init__()
        self.socket_path = str(socket_path)
        self.identifier = identifier
        self.fallback = fallback
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._sock.settimeout(SEND_TIMEOUT_S)

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.send(encode(record_fields(record, self.format(record), self.identifier)))
        except (OSError, ValueError):
            if self.fallback is None:
                self.handleError(record)
            else:
                self.fallback.handle(record)

    def send(self, payload: bytes) -> None:
        """One datagram, or a sealed memfd for a payload beyond the socket's datagram size."""
        try:
            self._sock.sendto(payload, self.socket_path)
        except OSError as exc:
            if exc.errno not in (errno.EMSGSIZE, errno.ENOBUFS):
                raise
            self._send_memfd(payload)

    def _send_memfd(self, payload: bytes) -> None:
        fd = os.memfd_create("journal-entry", os.MFD_CLOEXEC | os.MFD_ALLOW_SEALING)
        try:
            view = memoryview(payload)
            while view:
                view = view[os.write(fd, view) :]
            fcntl.fcntl(fd, fcntl.F_ADD_SEALS, _SEALS)  # journald maps only a sealed memfd
            rights = [(socket.SOL_SOCKET, socket.SCM_RIGHTS, array.array("i", [fd]).tobytes())]
            self._sock.sendmsg([], rights, 0, self.socket_path)
        finally:
            os.close(fd)

    def close(self) -> None:
        self._sock.close()
        super().close()
