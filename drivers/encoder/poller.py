"""A polled encoder read in a process of its own (``encoder.own_process``).

A polled sample is timestamped with the midpoint of its request, and is only as exact as that request's
round trip is short. In the appliance's process the poller's thread waits for the interpreter lock
whenever a matching thread holds it, so on a busy machine the round trips, and with them the samples'
uncertainty, grow until frames are refused (``stale_encoder``). In a process of its own the poller
takes its timestamps without waiting for anyone's lock; the monotonic clock is the machine's, the same in
both processes, so its samples mean the same to the tracker.

The child is ``python -m drivers.encoder.poller FD`` on one end of a socket pair (a ``multiprocessing``
connection): a new interpreter, nothing of the caller's threads copied. It receives the
``EncoderSettings``, opens the backend they name and reads it at ``poll_hz``, sending each sample as
``("sample", host_time, count, uncertainty_s)`` and each failed read as ``("error", message, errno,
stale)``; it stops when the connection closes or says ``None``. The parent's ``read()`` returns the
samples in order; a child that died is started again at the next read.
"""

from __future__ import annotations

import contextlib
import multiprocessing.connection
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import replace

from appliance.base.errors import EncoderError, EncoderStaleError
from drivers.encoder.base import EncoderSample, EncoderSource, open_encoder
from drivers.encoder.settings import EncoderSettings

STOP_WAIT_S = 2.0  # a child that has not exited this long after being told is killed
# A new interpreter importing pymodbus takes about a second, several on a loaded machine: until its first message
# a silent child is starting, not hung.
START_TIMEOUT_S = 30.0


class ProcessPolledEncoder(EncoderSource):
    """The backend of ``settings`` polled in a child process; ``read`` returns its samples in order."""

    # The child keeps the pace: the caller reads as fast as samples come, never sleeping between them.
    self_paced = True

    def __init__(self, settings: EncoderSettings) -> None:
        super().__init__(settings)
        self.backend_name = settings.backend
        self._proc: subprocess.Popen[bytes] | None = None
        self._conn: multiprocessing.connection.Connection | None = None
        self._io_lock = threading.Lock()
        self._started_at = 0.0
        self._heard = False  # the child has sent something since it was started
        self.starts = 0
        # Started now, not at the first read: its interpreter starts while the service warms its locator up.
        self._start()

    def _start(self) -> multiprocessing.connection.Connection:
        ours, theirs = socket.socketpair()
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p))
        with theirs:
            try:
                proc = subprocess.Popen(
                    [sys.executable, "-m", "drivers.encoder.poller", str(theirs.fileno())],
                    pass_fds=(theirs.fileno(),),
                    env=env,
                )
            except OSError as exc:
                ours.close()
                raise EncoderError(f"cannot start the encoder poller process: {exc}", errno=exc.errno) from exc
        conn = multiprocessing.connection.Connection(ours.detach())
        conn.send(replace(self.settings, own_process=False))
        self._proc, self._conn = proc, conn
        self._started_at, self._heard = time.monotonic(), False
        self.starts += 1
        return conn

    def _read(self) -> EncoderSample:
        with self._io_lock:
            conn = self._conn or self._start()
            # Longer than the child's longest wait (its 1 s back-off after failed reads, one request's
            # timeout, a few poll periods), so that only a dead or hung child ends it.
            timeout = 1.0 + 2 * self.settings.modbus.timeout_s + 5.0 / self.settings.poll_hz
            try:
                if not conn.poll(timeout):
                    starting = time.monotonic() - self._started_at
                    if not self._heard and starting < START_TIMEOUT_S:
                        raise EncoderError(f"encoder poller process starting ({starting:.1f} s)")
                    self._stop_child()
                    raise EncoderError(f"encoder poller process sent nothing for {timeout:g} s: restarted")
                msg = conn.recv()
            except (EOFError, OSError) as exc:
                rc = self._stop_child()
                raise EncoderError(f"encoder poller process ended (exit status {rc}): {exc or 'closed'}") from exc
            self._heard = True
        if msg[0] == "sample":
            return EncoderSample(host_time=msg[1], count=msg[2], uncertainty_s=msg[3])
        _, message, errno, stale = msg
        err = (EncoderStaleError if stale else EncoderError)(message)  # the child's message names backend, errno
        err.backend, err.errno = self.backend_name, errno
        raise err

    def _stop_child(self) -> int | None:
        conn, proc = self._conn, self._proc
        self._conn = self._proc = None
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.send(None)
            conn.close()
        if proc is None:
            return None
        try:
            return proc.wait(STOP_WAIT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()

    def _shutdown(self) -> None:
        with self._io_lock:
            self._stop_child()


def serve(conn: multiprocessing.connection.Connection) -> None:
    """The child: read the backend at ``poll_hz`` and send every sample and failed read until told to stop."""
    settings: EncoderSettings = conn.recv()
    source = open_encoder(settings)
    period = 1.0 / settings.poll_hz
    next_t = time.monotonic()
    failures = 0
    try:
        while True:
            try:
                s = source.read()
                conn.send(("sample", s.host_time, s.count, s.uncertainty_s))
                failures = 0
            except EncoderError as exc:
                failures += 1
                conn.send(("error", str(exc), exc.errno, isinstance(exc, EncoderStaleError)))
                time.sleep(min(1.0, period * failures))  # as the service's own encoder loop backs off
            if conn.poll(0):
                return  # None, or anything else: the parent has nothing more to ask
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.monotonic()
    except (BrokenPipeError, EOFError, ConnectionResetError):
        return  # the parent has gone
    finally:
        source.shutdown()


def main(argv: Sequence[str]) -> None:
    serve(multiprocessing.connection.Connection(int(argv[0])))


if __name__ == "__main__":
    main(sys.argv[1:])
