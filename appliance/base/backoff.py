"""Bounded exponential backoff for reconnecting to a device (PLC link, CAN bus, camera)."""

from __future__ import annotations


class Backoff:
    """Waits between reconnect attempts: ``first_s``, doubled after every failure up to ``max_s``.

    ``next_wait`` records a failure and says how long to wait before the next attempt; ``reset``
    (after a success) starts again from ``first_s``. Not thread-safe: one owner, or its lock.
    """

    def __init__(self, first_s: float, max_s: float) -> None:
        self.first_s = first_s
        self.max_s = max_s
        self._delay = first_s
        self.failures = 0  # since the last reset: 0 means the link is (or was last) up

    def next_wait(self) -> float:
        """Record a failure; the wait before the next attempt (the one after waits twice as long, up to the cap)."""
        wait = self._delay
        self._delay = min(self._delay * 2, self.max_s)
        self.failures += 1
        return wait

    def reset(self) -> None:
        """A success: the next failure waits ``first_s`` again."""
        self._delay = self.first_s
        self.failures = 0
