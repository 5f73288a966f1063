"""Journal entries with fields (appliance/service/journald.py), read back from the real systemd-journald.

Each test that needs the journal starts Debian's own ``systemd-journald`` for a journal namespace of its own
(``systemd-journald NAMESPACE``: its socket is /run/systemd/journal.NAMESPACE/socket) and reads the entries
back with ``journalctl --namespace=NAMESPACE -o json``; the namespace's sockets and journal files are removed
afterwards. It needs root (journald's directories) and the systemd package: outside CI a test skips without
them, in CI it fails. The real ``gangue run`` is started as systemd starts it: stderr a file whose
``device:inode`` is in ``JOURNAL_STREAM``, so ``log_target: auto`` picks the journal.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import subprocess
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml
from service_process import GANGUE, StaticSorter, free_port

from appliance.service.journald import JournalHandler, encode, journal_stream_is_stderr, priority

JOURNALD = Path("/lib/systemd/systemd-journald")


def _require_journald() -> None:
    journalctl = shutil.which("journalctl")
    missing = [] if JOURNALD.is_file() and journalctl else ["systemd-journald and journalctl (Debian's systemd)"]
    if os.geteuid() != 0:
        missing.append("root (a journal namespace's directories)")
    if not missing:
        return
    why = "needs " + " and ".join(missing)
    if os.environ.get("CI"):
        pytest.fail(f"{why}: CI runs as root on Debian with systemd installed")
    pytest.skip(f"{why}; in CI this test fails instead of skipping")


@dataclass
class Journal:
    """A running journald of one namespace, and its entries as journalctl reads them."""

    namespace: str
    proc: subprocess.Popen[bytes]

    @property
    def socket(self) -> Path:
        return Path(f"/run/systemd/journal.{self.namespace}/socket")

    def entries(self, *matches: str) -> list[dict[str, Any]]:
        out = subprocess.run(
            ["journalctl", f"--namespace={self.namespace}", "-o", "json", "--all", "--no-pager", *matches],
            capture_output=True,
            text=True,
            timeout=30,
        )
        return [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]

    def wait_for(
        self, *matches: str, timeout_s: float = 20.0, until: Callable[[list[dict[str, Any]]], bool] = bool
    ) -> list[dict[str, Any]]:
        deadline = time.monotonic() + timeout_s
        while True:
            got = self.entries(*matches)
            if until(got) or time.monotonic() > deadline:
                return got
            time.sleep(0.2)


@pytest.fixture
def journal() -> Iterator[Journal]:
    _require_journald()
    namespace = f"gangue-test-{uuid.uuid4().hex[:12]}"
    proc = subprocess.Popen(
        [str(JOURNALD), namespace], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    j = Journal(namespace, proc)
    try:
        deadline = time.monotonic() + 15.0
        while not j.socket.exists():
            assert proc.poll() is None, f"systemd-journald {namespace} exited with {proc.returncode}"
            assert time.monotonic() < deadline, f"no {j.socket} within 15 s"
            time.sleep(0.05)
        yield j
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
        shutil.rmtree(j.socket.parent, ignore_errors=True)
        for root in (Path("/var/log/journal"), Path("/run/log/journal")):
            for files in root.glob(f"*.{namespace}"):
                shutil.rmtree(files, ignore_errors=True)


def test_the_native_protocol_encoding() -> None:
    """KEY=VALUE lines; a value with a newline as KEY, newline, 64-bit little-endian length, value, newline."""
    assert encode([("MESSAGE", "hello"), ("REASON", "two\nlines"), ("TARGET_ID", "ü")]) == (
        b"MESSAGE=hello\nREASON\n\x09\x00\x00\x00\x00\x00\x00\x00two\nlines\nTARGET_ID=\xc3\xbc\n"
    )
    assert [priority(lv) for lv in (logging.DEBUG, logging.INFO, logging.WARNING, logging.ERROR, 50)] == [7, 6, 4, 3, 2]


def test_journal_stream_is_stderr_by_systemds_rule(tmp_path: Path) -> None:
    with open(tmp_path / "stderr", "w") as stream, open(tmp_path / "other", "w") as other:
        st, so = os.fstat(stream.fileno()), os.fstat(other.fileno())
        assert journal_stream_is_stderr({"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}, stream)
        assert not journal_stream_is_stderr({"JOURNAL_STREAM": f"{so.st_dev}:{so.st_ino}"}, stream)
        assert not journal_stream_is_stderr({}, stream)
        assert not journal_stream_is_stderr({"JOURNAL_STREAM": "garbage"}, stream)


def test_records_become_entries_with_their_fields(journal: Journal) -> None:
    handler = JournalHandler(journal.socket, identifier="gangue-test")
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    log = logging.getLogger("gangue.test.journald")
    log.propagate = False
    log.addHandler(handler)
    log.setLevel(logging.DEBUG)
    big = "x" * 400_000  # beyond one datagram: passed as a sealed memfd
    try:
        log.warning(
            "target %s failed: %s", "r-7", "camera: no frame", extra={"TARGET_ID": "r-7", "REASON": "camera:\nno frame"}
        )
        try:
            raise ValueError("boom")
        except ValueError:
            log.exception("target %s: locate failed", "r-8", extra={"TARGET_ID": "r-8", "lower_case": "not a field"})
        log.info("big %s", big, extra={"TARGET_ID": "r-9"})
    finally:
        log.removeHandler(handler)
        handler.close()
    got = journal.wait_for("SYSLOG_IDENTIFIER=gangue-test", until=lambda e: len(e) >= 3)
    by_id = {e["TARGET_ID"]: e for e in got}
    assert sorted(by_id) == ["r-7", "r-8", "r-9"], got
    first = by_id["r-7"]
    assert first["MESSAGE"] == "WARNING gangue.test.journald: target r-7 failed: camera: no frame"
    assert first["REASON"] == "camera:\nno frame"  # the binary, length-prefixed form
    assert first["PRIORITY"] == "4" and first["LOGGER"] == "gangue.test.journald" and first["_TRANSPORT"] == "journal"
    assert first["CODE_FILE"] == __file__ and first["CODE_FUNC"] == "test_records_become_entries_with_their_fields"
    assert int(first["CODE_LINE"]) > 0 and first["_PID"] == str(os.getpid())
    second = by_id["r-8"]
    assert second["PRIORITY"] == "3" and "Traceback" in second["MESSAGE"] and "ValueError: boom" in second["MESSAGE"]
    assert "LOWER_CASE" not in second and "lower_case" not in second
    assert by_id["r-9"]["MESSAGE"].endswith(big)


def test_without_a_journal_the_records_go_to_the_fallback(tmp_path: Path) -> None:
    seen: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            seen.append(record)

    handler = JournalHandler(tmp_path / "no-journald.socket", fallback=Keep())
    record = logging.LogRecord("x", logging.WARNING, __file__, 1, "target %s failed", ("r-1",), None)
    handler.handle(record)
    handler.close()
    assert [r.getMessage() for r in seen] == ["target r-1 failed"]


def test_gangue_run_under_systemd_logs_target_events_as_entries(journal: Journal, tmp_path: Path) -> None:
    """stderr is the journal stream (JOURNAL_STREAM), log_target auto: the target events are journal entries
    with TARGET_ID, TARGET_EVENT, SEQ and REASON; stderr keeps none of them."""
    sorter = StaticSorter.build(tmp_path / "sorter")
    try:
        config = sorter.config(free_port())
        data = yaml.safe_load(config.read_text(encoding="utf-8"))
        data.update(log_target="auto", log_journal_socket=str(journal.socket))
        config.write_text(yaml.safe_dump(data), encoding="utf-8")
        stderr = tmp_path / "stderr.log"
        with open(stderr, "w") as err:
            st = os.fstat(err.fileno())
            env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
            env["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"
            proc = subprocess.Popen([str(GANGUE), "run", "--config", str(config)], stdout=err, stderr=err, env=env)
        try:
            sorter.write_target("ok0")
            (sorter.spool / "bad.png").write_bytes(b"\x89PNG")
            (sorter.spool / "bad.json").write_text("{not json", encoding="utf-8")
            acked = journal.wait_for("TARGET_ID=ok0", "TARGET_EVENT=acked", timeout_s=60)
            assert acked, stderr.read_text() + "\n" + json.dumps(journal.entries("SYSLOG_IDENTIFIER=gangue"))[-3000:]
            failed = journal.wait_for("TARGET_ID=bad", "TARGET_EVENT=failed")
        finally:
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=30)
    finally:
        sorter.stop()
    assert rc == 0, stderr.read_text()
    events = [e["TARGET_EVENT"] for e in journal.entries("TARGET_ID=ok0")]
    assert events[:2] == ["claimed", "located"] and {"written", "acked"} <= set(events), events
    (ack,) = acked
    assert ack["SEQ"].isdigit() and ack["SYSLOG_IDENTIFIER"] == "gangue" and ack["PRIORITY"] == "6"
    assert ack["MESSAGE"] == f"INFO appliance.service: target ok0 acked seq={ack['SEQ']}"
    assert ack["CODE_FILE"].endswith("appliance/service/pipeline.py") and ack["CODE_FUNC"] == "_on_delivery"
    (bad,) = failed
    assert bad["PRIORITY"] == "4" and bad["REASON"] and bad["REASON"] in bad["MESSAGE"], bad
    assert bad["LOGGER"] == "appliance.spool"
    assert "target ok0" not in stderr.read_text()  # the journal has them, not the stream
