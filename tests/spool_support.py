"""Shared by the spool tests: the classes and a valid recognition document."""

from __future__ import annotations

from typing import Any

CLASSES = {"gangue": 1, "coal": 2}
W, H = 455, 360  # the recognition image size
WAIT_S = 10.0  # how long a poll waits for the reader thread (it takes milliseconds)


def doc(tid: str, **changes: Any) -> dict[str, Any]:
    """A valid recognition document for an image of W x H, with ``changes`` applied."""
    out: dict[str, Any] = {
        "id": tid,
        "class": "gangue",
        "encoder_count": 123456,
        "belt_position_mm": [812.5, -40.25],
        "target": {"box": [100, 80, 300, 240]},
        "size_mm": 180,
    }
    out.update(changes)
    return out
