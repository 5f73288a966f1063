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


def _locator(**geometry: float) -> Locator:
    base = LocatorSettings()
    # The networks' own fits, at the match threshold of session 20 (0.02): since session 21 (threshold 0, weak
    # matches within 2.5 px) the fits of both absent pairs below fail before the check (perspective on GD-ST,
    # few_inliers on GD-OT), so the check is shown where a fit passes everything else: there, and with the
    # recognition mask grown by 6 px as until session 22 (inside the outline only, both fail: few_inliers).
    onnx = dataclasses.replace(base.imssp.onnx, match_threshold=0.02)
    imssp = dataclasses.replace(base.imssp, second_opinion="", onnx=onnx)
    grown = dataclasses.replace(base.geometry, **{"mask_dilate_px": 6, **geometry})
    return open_locator(dataclasses.replace(base, imssp=imssp, geometry=grown))


@pytest.fixture(scope="module")
def checked() -> Locator:
    return _locator()


@pytest.fixture(scope="module")
def unchecked() -> Locator:
    return _locator(min_appearance=0.0)


# Absent targets: the recognition image of one scene against the sorting image of another (seed 1), where
# no rock is the target. Without the check a similarity through 15-20 clustered matches "found" a rock
# (appearance 0.02-0.09: another rock's texture); a grasp there would pick the wrong rock.
@pytest.mark.parametrize(("dataset", "level", "index"), [("GD-ST", "0.3alpha", 4), ("GD-OT", "80cm", 16)])
def test_another_rock_is_not_taken_for_the_target(
    checked: Locator, unchecked: Locator, dataset: str, level: str, index: int
) -> None:
    target, elsewhere = make_pair(dataset, level, index, 0), make_pair(dataset, level, index, 1)
    args = (target.recognition, target.recognition_outline, elsewhere.sorting, elsewhere.search_box)
    fooled = unchecked.locate(*args, elsewhere.scale_hint)
    assert fooled.found and fooled.appearance is None  # what the check is for: the fit passes everything else
    result = checked.locate(*args, elsewhere.scale_hint)
    assert not result.found and result.reason == "appearance", result.summary()
    assert result.appearance is not None and result.appearance < 0.3
    assert result.summary()["appearance"] == round(result.appearance, 3)


def test_a_found_target_carries_its_appearance(checked: Locator) -> None:
    pair = make_pair("GD-CX", "mixed", 1)
    result = checked.locate(pair.recognition, pair.recognition_outline, pair.sorting, pair.search_box, pair.scale_hint)
    assert result.found and result.appearance is not None and result.appearance > 0.8, result.summary()
    assert "appearance" in result.timings_ms
