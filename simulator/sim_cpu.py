"""CPU seconds of the simulator's own threads, so that a demo or soak can tell the appliance's CPU apart.

The demo and the soak run the appliance and the rest of the simulated sorter (recognition system, PLC
and robot, belt feed, fault injector) in one process. Every thread of the simulator is made by
``thread()``, which keeps its CPU clock readable while it runs and adds its total when it ends;
``seconds()`` is the sum. What the appliance does on a simulator thread (a new service built by the
``appliance-restart`` fault) runs under ``appliance_work()`` and is not counted. The process's CPU
(``time.process_time()``) minus the change of ``seconds()`` over a run is the appliance's: its
threads, ONNX Runtime's pools, its PLC link. The cameras render in processes of their own
(``simulator/camera_hardware.py``), which ``time.process_time()`` does not include.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator

_lock = threading.Lock()
_ended_s = 0.0  # CPU of simulator threads that have ended
_excluded_s = 0.0  # CPU spent under appliance_work() on simulator threads
_live: set[threading.Thread] = set()


def thread(target: Callable[[], object], name: str) -> threading.Thread:
    """A daemon thread of the simulator (not started) whose CPU ``seconds()`` counts."""

    def run() -> None:
        global _ended_s
        with _lock:
            _live.add(th)
        try:
            target()
        finally:
            with _lock:
                _ended_s += time.thread_time()
                _live.discard(th)

    th = threading.Thread(target=run, name=name, daemon=True)
    return th


@contextlib.contextmanager
def appliance_work() -> Iterator[None]:
    """The appliance's work done on a simulator thread: its CPU is not the simulator's."""
    global _excluded_s
    t0 = time.thread_time()
    try:
        yield
    finally:
        spent = time.thread_time() - t0
        with _lock:
            _excluded_s += spent


def seconds() -> float:
    """CPU seconds used so far by the simulator's threads in this process (ended ones included)."""
    with _lock:
        total = _ended_s - _excluded_s
        for th in _live:
            ident = th.ident
            assert ident is not None  # it added itself, running
            # A thread in _live has not passed its final bookkeeping (that takes _lock), so its clock
            # still exists.
            total += time.clock_gettime(time.pthread_getcpuclockid(ident))
        return total


class ApplianceCpu:
    """The appliance's CPU seconds over a run, measured in the process that also runs the simulator.

    ``start()`` once the service runs (its start-up and warm-up are not per-target work), on the thread
    that drives the run; ``main_done()`` when that thread's waiting loop ends (its CPU until then is the
    simulator's; the service's stop after it is the appliance's); ``stop()`` after the service stopped.
    """

    def __init__(self) -> None:
        self._proc0 = self._sim0 = self._main0 = 0.0
        self._main_s: float | None = None
        self.appliance_s = self.simulator_s = 0.0

    def start(self) -> None:
        self._main0 = time.thread_time()
        self._sim0 = seconds()
        self._proc0 = time.process_time()

    def main_done(self) -> None:
        self._main_s = time.thread_time() - self._main0

    def stop(self) -> float:
        """The appliance's CPU seconds since ``start()``."""
        proc = time.process_time() - self._proc0
        if self._main_s is None:
            self.main_done()
        assert self._main_s is not None
        self.simulator_s = seconds() - self._sim0 + self._main_s
        self.appliance_s = proc - self.simulator_s
        return self.appliance_s
