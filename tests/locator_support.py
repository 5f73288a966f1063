"""Locating one benchmark pair with a few settings changed: the tests that show why a setting has its value."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from appliance.locator import LocateResult, open_locator
from appliance.locator.settings import LocatorSettings
from simulator.datasets import Pair


def locate_pair_with(pair: Pair, **sections: dict[str, Any]) -> tuple[LocateResult, float]:
    """The default locator with ``sections`` (``geometry={"confidence": 0.999}``, ...) changed, run on ``pair``:
    the result, found, and how far its outline lies from the true one (max, sorting px)."""
    settings = LocatorSettings()
    changes = {name: dataclasses.replace(getattr(settings, name), **values) for name, values in sections.items()}
    result = open_locator(dataclasses.replace(settings, **changes)).locate(
        pair.recognition, pair.recognition_outline, pair.sorting, pair.search_box, pair.scale_hint
    )
    assert result.found and result.polygon is not None, result.summary()
    return result, float(np.abs(result.polygon - pair.sorting_outline).max())
