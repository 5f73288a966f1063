"""The log format of every ``gangue`` command: one event per line, journald priorities under systemd."""

from __future__ import annotations

import logging
import os
import sys


class _JournaldPriority(logging.Filter):
    """Under systemd (``JOURNAL_STREAM`` set): prefix each line with its syslog priority, ``<3>`` etc."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.priority = {"DEBUG": 7, "INFO": 6, "WARNING": 4, "ERROR": 3, "CRITICAL": 2}.get(record.levelname, 6)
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


def setup_logging(level: str) -> None:
    # One event per line: journald and plain log files both read it well. Under journald (the
    # unit's stdout/stderr) the journal stamps the time and reads the <priority> prefix.
    handler = logging.StreamHandler(sys.stderr)
    handler.addFilter(_OneEventPerLine())
    if os.environ.get("JOURNAL_STREAM"):
        handler.addFilter(_JournaldPriority())
        handler.setFormatter(logging.Formatter("<%(priority)d>%(levelname)s %(name)s: %(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(level=getattr(logging, level, logging.INFO), handlers=[handler], force=True)
