"""glibc malloc settings for a process that runs for months on camera frames.

With its defaults, glibc serves large blocks (a 1440 x 1080 frame is 4.7 MB) from ``mmap`` only until
the first such block is freed; from then on its "dynamic mmap threshold" rises and they come from the
heap arenas, one arena per thread up to 8 x cores. Frames freed in a different order than they were
allocated leave holes the arenas never give back, so the resident size creeps up step by step with
every burst (a slow PLC, slow matching, a restart). Measured with ``gangue demo --soak``: +34 % RSS in
10 minutes under faults with the defaults, about +2 % with the two settings below, which make every
block above 128 KiB an ``mmap`` of its own (returned to the system when freed) and keep two arenas.

``GANGUE_MALLOC_DEFAULTS=1`` in the environment leaves glibc as it is.
"""

from __future__ import annotations

import ctypes
import logging
import os
import platform

log = logging.getLogger("appliance.base.memory")

M_MMAP_THRESHOLD = -3
M_ARENA_MAX = -8
MMAP_THRESHOLD_BYTES = 128 * 1024
ARENA_MAX = 2


def tune_malloc() -> bool:
    """Apply the settings (glibc only; True when applied). Call early, before the threads start."""
    if os.environ.get("GANGUE_MALLOC_DEFAULTS") or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        ok = libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
        ok = libc.mallopt(M_ARENA_MAX, ARENA_MAX) == 1 and ok
    except (OSError, AttributeError) as exc:
        log.debug("mallopt unavailable: %s", exc)
        return False
    return ok
