"""Suite-wide fixtures."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import Any

import pytest


@pytest.fixture(autouse=True)
def _restore_root_logging() -> Iterator[None]:
    # `gangue` subcommands called in-process set up logging with a handler bound to the sys.stderr
    # of that moment, which pytest closes after the test; a thread of a later test that logs would
    # then print "--- Logging error --- I/O operation on closed file". Put the root logger back.
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        # Exactly StreamHandler: pytest's own capture handlers subclass it and pytest removes them.
        if type(h) is logging.StreamHandler and h not in handlers:
            root.removeHandler(h)
    root.setLevel(level)


@pytest.fixture
def cleanup() -> Iterator[list[Any]]:
    """Things with stop()/shutdown() to close at the end of the test (last first), even when it fails."""
    things: list[Any] = []
    yield things
    for thing in reversed(things):
        (getattr(thing, "shutdown", None) or thing.stop)()
