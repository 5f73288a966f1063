"""The appearance check: a fit is refused when the found place does not look like the target."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from appliance.locator import Locator, open_locator
from appliance.locator.geometry import appearance_agreement
from appliance.locator.settings import LocatorSettings
from simulator.datasets import make_pair


def grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)


def shifted(h: np.ndarray, dx: float, dy: float) -> np.ndarray:
    return np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1]], np.float64) @ h


@pytest.mark.parametrize(("dataset", "level"), [("GD-OT", "80cm"), ("GD-ST", "0.3alpha"), ("GD-CX", "mixed")])
def test_the_true_homography_agrees_and_a_wrong_one_does_not(dataset: str, level: str) -> None:
    pair = make_pair(dataset, level, 1)
    rec, outline = grey(pair.recognition), pair.recognition_outline
    # Under the true homography the rock looks like itself: light, blur, noise and JPEG differ, texture does not.
    assert appearance_agreement(rec, outline, pair.sorting, pair.homography) > 0.8  # type: ignore[operator]
    # The same outline 30 sorting px off (or turned by 90 degrees about its centre) lies on other texture.
    off = appearance_agreement(rec, outline, pair.sorting, shifted(pair.homography, 30.0, -20.0))
    assert off is not None and off < 0.4
    c = pair.sorting_outline.mean(axis=0)
    turn = cv2.getRotationMatrix2D((float(c[0]), float(c[1])), 90.0, 1.0)
    turned = appearance_agreement(rec, outline, pair.sorting, np.vstack([turn, [0, 0, 1]]) @ pair.homography)
    assert turned is not None and turned < 0.4


def test_a_target_out_of_view_abstains() -> None:
    pair = make_pair("GD-OT", "80cm", 1)
    far = shifted(pair.homography, 5000.0, 0.0)  # projected beyond the frame's right edge
    assert appearance_agreement(grey(pair.recognition), pair.recognition_outline, pair.sorting, far) is None


def test_a_featureless_place_abstains() -> None:
    pair = make_pair("GD-OT", "80cm", 1)
    flat = np.full_like(pair.sorting, 90)
    assert appearance_agreement(grey(pair.recognition), pair.recognition_outline, flat, pair.homography) is None


@pytest.fixture(scope="module")
def checked() -> Locator:
    return open_locator(LocatorSettings())  # the defaults: the check is on


def test_a_fit_whose_appearance_agrees_less_than_min_appearance_is_refused(checked: Locator) -> None:
    """The check is a gate on the measured agreement: the same pair, found by the defaults, is refused with reason
    'appearance' (its fit kept) by a locator that asks for more agreement than the found place has; with the check
    off (0) the agreement is not measured. (That a wrong place agrees far less than the threshold is the
    appearance_agreement tests above.)"""
    pair = make_pair("GD-CX", "mixed", 1)
    args = (pair.recognition, pair.recognition_outline, pair.sorting, pair.search_box, pair.scale_hint)
    found = checked.locate(*args)
    assert found.found and found.appearance is not None, found.summary()
    base = LocatorSettings()
    strict = open_locator(
        dataclasses.replace(base, geometry=dataclasses.replace(base.geometry, min_appearance=1.0))
    ).locate(*args)
    assert not strict.found and strict.reason == "appearance", strict.summary()
    assert strict.appearance == pytest.approx(found.appearance)
    assert strict.polygon is not None  # the fit itself passed: only the appearance refused it
    unchecked = open_locator(dataclasses.replace(base, geometry=dataclasses.replace(base.geometry, min_appearance=0.0)))
    fooled = unchecked.locate(*args)
    assert fooled.found and fooled.appearance is None and "appearance" not in fooled.timings_ms


def test_a_found_target_carries_its_appearance(checked: Locator) -> None:
    pair = make_pair("GD-CX", "mixed", 1)
    result = checked.locate(pair.recognition, pair.recognition_outline, pair.sorting, pair.search_box, pair.scale_hint)
    assert result.found and result.appearance is not None and result.appearance > 0.8, result.summary()
    assert "appearance" in result.timings_ms
