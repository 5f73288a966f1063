"""The log of every ``gangue`` command: one event per line; under systemd, journal entries with fields.

``log_target`` (``gangue run``'s configuration): ``auto`` writes journal entries through journald's native
protocol (``appliance/service/journald.py``: TARGET_ID, REASON, ... as fields) when stderr is the journal
(systemd's ``JOURNAL_STREAM`` rule), plain lines on stderr otherwise; ``journal`` and ``stderr`` choose.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Literal

from appliance.service.journald import JOURNAL_SOCKET, JournalHandler, journal_stream_is_stderr, priority

LogTarget = Literal["auto", "journal", "stderr"]


class _JournaldPriority(logging.Filter):
    """stderr is the journal stream: prefix each line with its syslog priority, ``<3>`` etc."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.priority = priority(record.levelno)
        return True


class _OneEventPerLine(logging.Filter):
    """Folds a multi-line message into one line. pymodbus appends the last frames it sent and received, as
    hex, to each error it logs ("\n>>>>> send: 0x14 ..."): frames from before the failure, one line each, 60
    lines per PLC outage in the journal; they are cut (set log_level DEBUG to have pymodbus log every frame)."""

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        if "\n" in msg:
            if record.name.startswith("pymodbus"):
                msg = msg.split("\n>>>>>", 1)[0]
            record.msg, record.args = msg.replace("\n", " | "), None
        return True


def setup_logging(level: str, target: LogTarget = "auto", journal_socket: str | Path = JOURNAL_SOCKET) -> str:
    """Route the root logger to the journal or stderr (``target``); returns which: ``journal`` or ``stderr``."""
    # One event per line: journald and plain log files both read it well. When stderr is the journal
    # stream, the journal stamps the time and reads the <priority> prefix.
    stream = logging.StreamHandler(sys.stderr)
    stream.addFilter(_OneEventPerLine())
    if journal_stream_is_stderr():
        stream.addFilter(_JournaldPriority())
        stream.setFormatter(logging.Formatter("<%(priority)d>%(levelname)s %(name)s: %(message)s"))
    else:
        stream.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler: logging.Handler = stream
    chosen = "journal" if target == "journal" or (target == "auto" and journal_stream_is_stderr()) else "stderr"
    if chosen == "journal":
        handler = JournalHandler(journal_socket, fallback=stream)  # what the journal refuses goes to stderr
        handler.addFilter(_OneEventPerLine())
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(level=getattr(logging, level, logging.INFO), handlers=[handler], force=True)
    return chosen
