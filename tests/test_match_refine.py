"""Sub-pixel match refinement (normalised cross-correlation at sorting resolution) on a real photo."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import skimage.data

from appliance.base.settings import build
from appliance.locator import open_locator
from appliance.locator.fit import refine_fit
from appliance.locator.geometry import HomographyFit, _parabola, ncc_maps, project, refine_matches_ncc
from appliance.locator.settings import GeometrySettings, LocatorSettings, MatchRefineSettings
from appliance.locator.types import PreparedTarget

# Recognition -> sorting: about 2 sorting pixels per recognition pixel, turned 20 degrees, shifted.
ANGLE = np.deg2rad(20.0)
H_TRUE = np.array(
    [
        [1.9 * np.cos(ANGLE), -1.9 * np.sin(ANGLE), 400.0],
        [1.9 * np.sin(ANGLE), 1.9 * np.cos(ANGLE), 150.0],
        [2e-5, -1e-5, 1.0],
    ]
)


@pytest.fixture(scope="module")
def images() -> tuple[np.ndarray, np.ndarray]:
    photo = cv2.cvtColor(skimage.data.astronaut(), cv2.COLOR_RGB2BGR)
    recognition = cv2.resize(photo, (455, 360), interpolation=cv2.INTER_AREA)
    # The sorting camera sees the scene at its own, higher resolution: warp the full photo, not the small copy.
    up = np.array([[455 / 512, 0, 0], [0, 360 / 512, 0], [0, 0, 1]])
    sorting = cv2.warpPerspective(photo, H_TRUE @ up, (1440, 1080), flags=cv2.INTER_CUBIC)
    gain = cv2.convertScaleAbs(sorting, alpha=0.8, beta=20)  # another camera: gain and offset
    return recognition, gain


def grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)


def test_parabola_vertex() -> None:
    # y = -(x - 0.25)^2 sampled at -1, 0, 1
    a, b, c = (np.array([-((x - 0.25) ** 2), 1.0 - x * x, x * x]) for x in (-1.0, 0.0, 1.0))
    # a vertex at +0.25; a symmetric peak; a minimum (no offset)
    np.testing.assert_allclose(_parabola(a, b, c), [0.25, 0.0, 0.0])


def test_ncc_maps_are_opencvs_tm_ccoeff_normed(images: tuple[np.ndarray, np.ndarray]) -> None:
    _, sorting = images
    g = grey(sorting)
    rng = np.random.default_rng(5)
    windows = np.stack([g[y - 11 : y + 12, x - 11 : x + 12] for y, x in rng.integers(100, 1000, (400, 2))])
    textured = (windows[:, 4:19, 4:19].std(axis=(1, 2)) > 5) & (windows[:, 2:17, 5:20].std(axis=(1, 2)) > 5)
    windows = windows[textured][:40].copy()  # on the photo, not on the warp's flat border
    # templates: the window's own centre (a peak of 1 at offset (4, 4)) for half, shifted noisy patches for the rest
    templates = windows[:, 4:19, 4:19].copy()
    templates[20:] = windows[20:, 2:17, 5:20] * 0.7 + rng.normal(0, 4, (20, 15, 15)).astype(np.float32)
    windows[-1] = 50.0  # a flat window: no correlation (OpenCV says 1 or 0 there; a match must not be moved)
    got = ncc_maps(windows, templates)
    assert got.shape == (40, 9, 9)
    for k in range(39):
        want = cv2.matchTemplate(windows[k], templates[k], cv2.TM_CCOEFF_NORMED)
        np.testing.assert_allclose(got[k], want, atol=1e-3)  # OpenCV sums in float32
    assert (got[:20, 4, 4] > 0.9999).all()
    assert (got[-1] == 0).all()


def test_refinement_recovers_sub_pixel_positions(images: tuple[np.ndarray, np.ndarray]) -> None:
    recognition, sorting = images
    rng = np.random.default_rng(3)
    src = rng.uniform([60, 60], [395, 300], (60, 2))
    true_dst = project(H_TRUE, src)
    # What the matcher hands over: whole pixels at the recognition scale (about 1.9 sorting px each), with
    # a systematic offset (keypoints of a textured rock drift the same way), and a homography fitted to them.
    dst = np.rint(true_dst / 1.9) * 1.9 + np.array([1.2, -0.9])
    h_fit, _ = cv2.findHomography(src.astype(np.float32), dst.astype(np.float32), 0)
    before = np.linalg.norm(project(h_fit, src) - true_dst, axis=1)
    got = refine_matches_ncc(grey(recognition), grey(sorting), h_fit, src, dst, np.ones(len(src), bool), 15, 4, 0.6)
    assert got.refined.mean() > 0.8
    after = np.linalg.norm(project(H_TRUE, got.src[got.refined]) - got.dst[got.refined], axis=1)
    assert np.median(before) > 1.2
    assert np.median(after) < 0.6


def test_unselected_and_weak_matches_keep_their_coordinates(images: tuple[np.ndarray, np.ndarray]) -> None:
    recognition, sorting = images
    src = np.array([[200.0, 150.0], [250.0, 180.0], [5.0, 5.0]])
    dst = project(H_TRUE, src) + 0.7
    which = np.array([False, True, True])
    noise = np.random.default_rng(0).uniform(0, 255, sorting.shape[:2]).astype(np.float32)
    got = refine_matches_ncc(grey(recognition), noise, H_TRUE, src, dst, which, 15, 4, 0.6)
    assert not got.refined.any()  # unselected, no correlation peak in noise
    np.testing.assert_array_equal(got.dst, dst)
    np.testing.assert_array_equal(got.src, src)


def test_imssp_with_refinement_localizes_better(images: tuple[np.ndarray, np.ndarray]) -> None:
    recognition, sorting = images
    outline = np.array([[40, 40], [415, 40], [415, 320], [40, 320]], np.float64)
    truth = project(H_TRUE, outline)
    errors = {}
    for enabled in (True, False):
        settings = build(LocatorSettings, {"imssp": {"refine": {"enabled": enabled}}}, file="test")
        result = open_locator(settings).locate(recognition, outline, sorting, None, 1.9)
        assert result.found, result.reason
        assert ("refine" in result.timings_ms) is enabled
        assert result.polygon is not None
        errors[enabled] = float(np.abs(result.polygon - truth).max())
    assert errors[True] < 1.0
    assert errors[True] < errors[False]


def test_the_refit_uses_only_the_best_inliers_up_to_the_cap(images: tuple[np.ndarray, np.ndarray]) -> None:
    # Matches best first: the first 48 exact, the rest 2.5 px off (inside the 3 px inlier threshold). Capped,
    # the refit comes from the exact ones only; with every inlier it is pulled towards the others.
    recognition, sorting = images
    rng = np.random.default_rng(4)
    src = rng.uniform([60, 60], [395, 300], (120, 2))
    dst = project(H_TRUE, src)
    dst[48:] += np.array([2.5, 0.0])
    outline = np.array([[40, 40], [415, 40], [415, 320], [40, 320]], np.float64)
    prepared = PreparedTarget(recognition, outline, np.full(recognition.shape[:2], 255, np.uint8))
    fit = HomographyFit(H_TRUE.copy(), np.ones(len(src), bool), None)
    geometry = GeometrySettings()
    errors = {}
    for cap in (48, 0):
        refine = MatchRefineSettings(max_matches=cap)
        _, _, got = refine_fit(prepared, sorting, (0, 0, 1440, 1080), src, dst, fit, refine, geometry)
        assert got.homography is not None and got.reason is None
        errors[cap] = float(np.linalg.norm(project(got.homography, outline) - project(H_TRUE, outline), axis=1).max())
    assert errors[48] < 0.5 < errors[0], errors
