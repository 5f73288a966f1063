"""Classical locator on real photos, the homography checks, backend registries and the file camera."""

from __future__ import annotations

import dataclasses
import itertools
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import skimage.data

from appliance.base.errors import (
    BackendUnavailableError,
    CameraError,
    CameraNotFoundError,
    CameraTimeoutError,
    UnknownBackendError,
)
from appliance.base.registry import BackendRegistry
from appliance.locator import Locator, open_locator, registry
from appliance.locator.classical import ClassicalFeatures
from appliance.locator.geometry import (
    check_homography,
    fit_homography,
    inlier_thresholds,
    project,
    refit_homography,
)
from appliance.locator.settings import GeometrySettings, LocatorSettings
from drivers.camera import open_camera
from drivers.camera.files import FileCamera
from drivers.camera.settings import CameraSettings, FileCameraSettings
from simulator.datasets import make_pair

REC_W, REC_H = 455, 360
POLYGON = np.array([[60, 50], [395, 50], [395, 310], [60, 310]], np.float32)  # target outline, recognition px
TRUE_CENTRE = (400.0, 750.0)  # where the recognition image centre lies in the sorting image
ANGLE_DEG, SCALE = 30.0, 0.8
NOT_FOUND = {
    "few_matches",
    "no_homography",
    "few_inliers",
    "low_inlier_ratio",
    "degenerate_homography",
    "perspective",
    "reflection",
    "scale_out_of_range",
    "anisotropic",
    "outside_view",
    "appearance",
    "empty_search_region",
}


def bgr(rgb: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


@pytest.fixture(scope="module")
def sorting() -> np.ndarray:
    """The belt scene seen by the sorting camera: two real photos side by side, 1440x1080."""
    left = cv2.resize(bgr(skimage.data.astronaut()), (720, 1080), interpolation=cv2.INTER_CUBIC)
    right = cv2.resize(bgr(skimage.data.coffee()), (720, 1080), interpolation=cv2.INTER_CUBIC)
    return np.hstack([left, right])


def similarity(angle_deg: float, scale: float, centre_to: tuple[float, float]) -> np.ndarray:
    """Recognition px -> sorting px: rotate and scale about the recognition image centre, then move."""
    t = np.deg2rad(angle_deg)
    a = scale * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    h = np.eye(3)
    h[:2, :2] = a
    h[:2, 2] = np.asarray(centre_to) - a @ np.array([REC_W / 2, REC_H / 2])
    return h


@pytest.fixture(scope="module")
def truth() -> np.ndarray:
    return similarity(ANGLE_DEG, SCALE, TRUE_CENTRE)


@pytest.fixture(scope="module")
def recognition(sorting: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """What the recognition camera saw: the same rock, another pose, another exposure, sensor noise."""
    view = cv2.warpPerspective(sorting, truth, (REC_W, REC_H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    f = view.astype(np.float64) / 255.0
    rng = np.random.default_rng(7)
    f = 1.15 * f**0.8 + rng.normal(0.0, 0.02, f.shape)  # gain 1.15, gamma 0.8, noise sigma 5 grey levels
    return np.clip(f * 255.0, 0, 255).round().astype(np.uint8)


def settings_for(detector: str) -> LocatorSettings:
    base = LocatorSettings(backend="classical")
    return dataclasses.replace(base, classical=dataclasses.replace(base.classical, detector=detector))


@pytest.fixture(scope="module", params=["orb", "sift"])
def locator(request: pytest.FixtureRequest) -> Locator:
    loc = open_locator(settings_for(request.param))
    assert loc.settings.classical.detector == request.param
    return loc


# -- finding the target ------------------------------------------------------------------------


def test_recognition_image_differs_from_the_scene_photometrically(
    sorting: np.ndarray, recognition: np.ndarray, truth: np.ndarray
) -> None:
    clean = cv2.warpPerspective(sorting, truth, (REC_W, REC_H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    diff = np.abs(recognition.astype(int) - clean.astype(int))
    assert diff.mean() > 10  # the locator is not handed an exact crop


def test_finds_the_target(locator: Locator, recognition: np.ndarray, sorting: np.ndarray, truth: np.ndarray) -> None:
    result = locator.locate(recognition, POLYGON, sorting, None)
    assert result.found, result.summary()
    assert result.reason is None
    assert result.inliers >= 30
    assert result.matches >= result.inliers
    assert result.keypoints[0] > 0 and result.keypoints[1] > 0
    assert result.polygon is not None and result.polygon.shape == (4, 2)
    centre_err = np.linalg.norm(result.polygon.mean(axis=0) - project(truth, POLYGON).mean(axis=0))
    assert centre_err < 2.0
    corner_err = np.linalg.norm(result.polygon - project(truth, POLYGON), axis=1)
    assert corner_err.max() < 6.0
    assert result.rect is not None
    assert result.rect.angle_deg == pytest.approx(ANGLE_DEG, abs=1.0)
    assert result.rect.length_mm == pytest.approx(335 * SCALE, rel=0.02)
    assert result.rect.width_mm == pytest.approx(260 * SCALE, rel=0.02)
    assert {"features", "match", "geometry", "total"} <= set(result.timings_ms)
    summary = result.summary()
    assert summary["found"] is True and len(summary["polygon"]) == 4  # type: ignore[arg-type]
    assert set(summary) >= {"homography", "rect", "matches", "inliers", "ms", "reason"}


def test_finds_the_target_inside_a_search_box(
    locator: Locator, recognition: np.ndarray, sorting: np.ndarray, truth: np.ndarray
) -> None:
    box = (120, 450, 700, 1060)  # contains the target; the crop offset must be added back
    result = locator.locate(recognition, POLYGON, sorting, box)
    assert result.found, result.summary()
    assert result.dst is not None
    inl = result.dst[result.inlier_mask]
    assert inl[:, 0].min() >= 120 and inl[:, 1].min() >= 450
    centre_err = np.linalg.norm(result.polygon.mean(axis=0) - project(truth, POLYGON).mean(axis=0))  # type: ignore[union-attr]
    assert centre_err < 2.0


@pytest.mark.parametrize("box", [(720, 0, 1440, 1080), (0, 0, 1440, 400)])
def test_search_box_without_the_target_finds_nothing_there_and_the_global_search_finds_it(
    locator: Locator,
    recognition: np.ndarray,
    sorting: np.ndarray,
    truth: np.ndarray,
    box: tuple[int, int, int, int],
) -> None:
    result = locator.locate(recognition, POLYGON, sorting, box, global_search=False)
    assert not result.found
    assert result.reason in NOT_FOUND
    assert result.rect is None
    elsewhere = locator.locate(recognition, POLYGON, sorting, box)
    assert elsewhere.found and elsewhere.elsewhere and elsewhere.polygon is not None, elsewhere.summary()
    assert np.linalg.norm(elsewhere.polygon.mean(axis=0) - project(truth, POLYGON).mean(axis=0)) < 2.0
    assert elsewhere.timings_ms["global"] > 0


def test_search_box_too_small(locator: Locator, recognition: np.ndarray, sorting: np.ndarray) -> None:
    for box in [(100, 100, 110, 400), (1430, 1070, 1600, 1200), (-50, -50, 5, 5)]:
        result = locator.locate(recognition, POLYGON, sorting, box, global_search=False)
        assert not result.found
        assert result.reason == "empty_search_region"


def test_unrelated_images_give_not_found(locator: Locator, sorting: np.ndarray) -> None:
    rng = np.random.default_rng(3)
    noise = rng.integers(0, 256, (REC_H, REC_W, 3), dtype=np.uint8)
    result = locator.locate(noise, POLYGON, sorting, None)
    assert not result.found and result.reason in NOT_FOUND


def test_another_photo_gives_not_found(sorting: np.ndarray) -> None:
    other_photo = cv2.resize(bgr(skimage.data.chelsea()), (REC_W, REC_H))
    result = open_locator(settings_for("orb")).locate(other_photo, POLYGON, sorting, None)
    assert not result.found and result.reason in NOT_FOUND


def test_featureless_recognition_image(locator: Locator, sorting: np.ndarray) -> None:
    flat = np.full((REC_H, REC_W, 3), 128, np.uint8)
    result = locator.locate(flat, POLYGON, sorting, (0, 0, 400, 400))
    assert not result.found and result.reason == "few_matches"
    assert result.keypoints[0] == 0


def test_recognition_features_are_detected_when_the_target_arrives(
    locator: Locator, recognition: np.ndarray, sorting: np.ndarray, truth: np.ndarray
) -> None:
    prepared = locator.prepare(recognition, POLYGON)
    assert isinstance(prepared.features, ClassicalFeatures)
    assert len(prepared.features.keypoints) > 30
    assert prepared.features.descriptors is not None
    assert len(prepared.features.descriptors) == len(prepared.features.keypoints)
    for _ in range(2):  # one preparation serves every capture of the target
        result = locator.locate_prepared(prepared, sorting, None)
        assert result.found and result.polygon is not None
        assert np.linalg.norm(result.polygon.mean(axis=0) - project(truth, POLYGON).mean(axis=0)) < 2.0


@pytest.mark.parametrize("rescale", [True, False])
def test_a_finer_sorting_crop_is_shrunk_to_the_recognition_scale(rescale: bool) -> None:
    pair = make_pair("GD-OT", "50cm", 0)
    assert pair.scale_hint is not None and pair.scale_hint > 1.5  # sorting px per recognition px
    base = settings_for("sift")
    loc = open_locator(dataclasses.replace(base, classical=dataclasses.replace(base.classical, rescale=rescale)))
    result = loc.locate(pair.recognition, pair.recognition_outline, pair.sorting, pair.search_box, pair.scale_hint)
    assert result.found and result.polygon is not None, result.summary()
    # The keypoints come back in sorting pixels: the outline lands on the rock either way.
    assert np.abs(result.polygon - pair.sorting_outline).max() < 3.0
    assert result.all_dst is not None
    x0, y0, x1, y1 = pair.search_box
    assert result.all_dst[:, 0].min() >= x0 - 1 and result.all_dst[:, 0].max() <= x1
    assert result.all_dst[:, 1].min() >= y0 - 1 and result.all_dst[:, 1].max() <= y1


def test_grayscale_inputs(recognition: np.ndarray, sorting: np.ndarray, truth: np.ndarray) -> None:
    result = open_locator(settings_for("orb")).locate(
        cv2.cvtColor(recognition, cv2.COLOR_BGR2GRAY), POLYGON, cv2.cvtColor(sorting, cv2.COLOR_BGR2GRAY), None
    )
    assert result.found
    centre_err = np.linalg.norm(result.polygon.mean(axis=0) - project(truth, POLYGON).mean(axis=0))  # type: ignore[union-attr]
    assert centre_err < 2.0


def test_warm_up_runs(locator: Locator) -> None:
    locator.warm_up()


# -- check_homography --------------------------------------------------------------------------


def test_check_homography_accepts_a_similarity() -> None:
    g = GeometrySettings()
    assert check_homography(similarity(30.0, 0.8, (400.0, 750.0)), g, POLYGON) is None
    assert check_homography(np.eye(3), g, POLYGON) is None
    assert check_homography(2.5 * similarity(-100.0, 3.0, (0.0, 0.0)), g, POLYGON) is None  # any overall factor


def test_check_homography_rejects_a_reflection() -> None:
    mirror = np.diag([-1.0, 1.0, 1.0]) @ similarity(30.0, 0.8, (400.0, 750.0))
    assert check_homography(mirror, GeometrySettings(), POLYGON) == "reflection"


@pytest.mark.parametrize("scale", [0.1, 0.24, 6.1, 10.0])
def test_check_homography_rejects_an_out_of_range_scale(scale: float) -> None:
    h = similarity(15.0, scale, (700.0, 500.0))
    assert check_homography(h, GeometrySettings(), POLYGON) == "scale_out_of_range"


def test_check_homography_scale_range_is_configurable() -> None:
    h = similarity(15.0, 0.5, (700.0, 500.0))
    assert check_homography(h, GeometrySettings(), POLYGON) is None
    assert check_homography(h, GeometrySettings(scale_range=(0.6, 2.0)), POLYGON) == "scale_out_of_range"


def test_check_homography_rejects_strong_anisotropy() -> None:
    stretch = np.diag([2.0, 1.0, 1.0])  # sqrt(det) 1.41 is fine, singular values 2:1 are not
    assert check_homography(stretch, GeometrySettings(), POLYGON) == "anisotropic"
    shear = np.array([[1.0, 0.9, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    assert check_homography(shear, GeometrySettings(), POLYGON) == "anisotropic"
    mild = np.diag([1.3, 1.0, 1.0])
    assert check_homography(mild, GeometrySettings(), POLYGON) is None
    assert check_homography(mild, GeometrySettings(max_anisotropy=1.2), POLYGON) == "anisotropic"


def test_check_homography_rejects_perspective_and_degenerate() -> None:
    g = GeometrySettings()
    tilt = np.eye(3)
    tilt[2, 0] = 0.001  # w runs from 1.06 to 1.395 across the outline
    assert check_homography(tilt, g, POLYGON) == "perspective"
    tilt[2, 0] = 0.0002
    assert check_homography(tilt, g, POLYGON) is None
    behind = np.eye(3)
    behind[2, 0] = -0.01  # the outline crosses the horizon
    assert check_homography(behind, g, POLYGON) == "degenerate_homography"
    assert check_homography(np.full((3, 3), np.nan), g, POLYGON) == "degenerate_homography"
    zero = np.eye(3)
    zero[2, 2] = 0.0
    assert check_homography(zero, g, POLYGON) == "degenerate_homography"


def _clustered_matches(seed: int, outliers: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """30 matches from a 20 x 20 px patch of a 300 x 240 target under a similarity, 0.7 px noise: a full
    homography fitted to them tilts far out of shape across the outline."""
    rng = np.random.default_rng(seed)
    polygon = np.array([[0, 0], [300, 0], [300, 240], [0, 240]], float)
    a = np.deg2rad(30.0)
    sim = np.array([[1.6 * np.cos(a), -1.6 * np.sin(a), 400], [1.6 * np.sin(a), 1.6 * np.cos(a), 200], [0, 0, 1]])
    src = rng.uniform([140, 110], [160, 130], (30, 2))
    dst = project(sim, src) + rng.normal(0, 0.7, (30, 2))
    if outliers:
        src = np.vstack([src, rng.uniform(0, 300, (outliers, 2))])
        dst = np.vstack([dst, rng.uniform(0, 900, (outliers, 2))])
    return src, dst, polygon, sim


def test_homography_refused_for_its_shape_falls_back_to_a_similarity() -> None:
    src, dst, polygon, sim = _clustered_matches(5, outliers=8)
    off = fit_homography(src, dst, dataclasses.replace(GeometrySettings(), similarity_fallback=False), polygon)
    assert off.reason == "perspective" and off.model == "homography"
    fit = fit_homography(src, dst, GeometrySettings(), polygon)
    assert fit.reason is None and fit.model == "similarity" and fit.homography is not None
    assert fit.inlier_mask[:30].sum() >= 28 and not fit.inlier_mask[30:].any()
    assert np.abs(project(fit.homography, polygon) - project(sim, polygon)).max() < 3.0


def test_similarity_fallback_keeps_the_support_checks() -> None:
    """Too few consistent matches stay refused whichever model: the fallback loosens the shape, not the bar."""
    src, dst, polygon, _ = _clustered_matches(5)
    g = dataclasses.replace(GeometrySettings(), min_inliers=31)  # one more than there are good matches
    src, dst = np.vstack([src, src[:1] + 50]), np.vstack([dst, dst[:1] - 80])
    fit = fit_homography(src, dst, g, polygon)
    assert (fit.reason, fit.model) == ("few_inliers", "homography")


def _fit_sample_scene(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """40 sampled matches (30 under H, 10 outliers) and 53 outside the sample: 8 under H and 45 that agree on
    a shift of 25 px (more than H's 38: counted, they would win)."""
    rng = np.random.default_rng(seed)
    polygon = np.array([[0, 0], [300, 0], [300, 240], [0, 240]], float)
    h = np.array([[0.9, -0.2, 300], [0.2, 0.9, 150], [0, 0, 1.0]])
    src = rng.uniform([0, 0], [300, 240], (93, 2))
    dst = project(h, src) + rng.normal(0, 0.5, (93, 2))
    dst[30:40] = rng.uniform(0, 900, (10, 2))
    dst[48:] += 25.0
    sample = np.arange(93) < 40
    return src, dst, polygon, h, sample


def test_matches_outside_the_fit_sample_join_only_where_the_fit_agrees() -> None:
    src, dst, polygon, h, sample = _fit_sample_scene(3)
    # Counted (RANSAC draws from all of them alike), the 45 shifted matches carry the fit.
    everyone = fit_homography(src, dst, dataclasses.replace(GeometrySettings(), method="ransac"), polygon)
    assert everyone.inlier_mask[48:].all() and not everyone.inlier_mask[:30].any()
    expected = np.zeros(93, dtype=bool)
    expected[:30] = expected[40:48] = True  # the refit takes in the unsampled 8 it agrees with, not the 45
    for method in ("prosac", "ransac"):
        fit = fit_homography(src, dst, dataclasses.replace(GeometrySettings(), method=method), polygon, sample)
        assert fit.reason is None and fit.homography is not None
        assert np.abs(project(fit.homography, polygon) - project(h, polygon)).max() < 1.0
        np.testing.assert_array_equal(fit.inlier_mask, expected)
    # Unsampled matches do not count for the minimum either.
    few = fit_homography(src, dst, dataclasses.replace(GeometrySettings(), min_inliers=12), polygon, np.arange(93) < 8)
    assert few.reason == "few_matches"
    with pytest.raises(ValueError, match="sample has 92 entries for 93 matches"):
        fit_homography(src, dst, GeometrySettings(), polygon, sample[:92])


def test_weak_matches_join_a_fit_only_within_their_own_threshold() -> None:
    """geometry.weak_match_threshold_px: an unsampled match 2.7 px off the true homography (2.15 px off the
    fit) joins at 0 (the 3 px of every match) but not at 1.5 px; a sampled one as far off joins
    either way; the refit of the refinement step re-selects by the same rule."""
    src, dst, polygon, h, sample = _fit_sample_scene(3)
    off = np.array([0.0, 2.7])
    dst = dst.copy()
    dst[0] = project(h, src[:1])[0] + off  # sampled
    dst[40] = project(h, src[40:41])[0] + off  # unsampled, otherwise agreeing
    default = fit_homography(
        src, dst, dataclasses.replace(GeometrySettings(), weak_match_threshold_px=0.0), polygon, sample
    )
    assert default.inlier_mask[0] and default.inlier_mask[40] and default.inlier_mask[41:48].all()
    weak = dataclasses.replace(GeometrySettings(), weak_match_threshold_px=1.5)
    fit = fit_homography(src, dst, weak, polygon, sample)
    assert fit.reason is None and fit.inlier_mask[0] and not fit.inlier_mask[40] and fit.inlier_mask[41:48].all()
    np.testing.assert_array_equal(inlier_thresholds(weak, sample), np.where(sample, 3.0, 1.5))
    off = dataclasses.replace(GeometrySettings(), weak_match_threshold_px=0.0)
    assert inlier_thresholds(weak, np.ones(93, bool)) == 3.0 and inlier_thresholds(off, sample) == 3.0
    refit = refit_homography(src, dst, fit.inlier_mask, weak, polygon, sample=sample)
    assert refit is not None and refit.inlier_mask[0] and not refit.inlier_mask[40]
    everyone = refit_homography(src, dst, fit.inlier_mask, weak, polygon)  # no sample: every match is sampled
    assert everyone is not None and everyone.inlier_mask[40]


def test_refit_takes_the_inlier_ratio_over_the_matchers_matches_only() -> None:
    """Matches appended after a fit (guided ones) are inliers by construction: counted in the ratio they
    would carry a refit past geometry.min_inlier_ratio that the matcher's own matches do not reach."""
    src, dst, polygon, h, sample = _fit_sample_scene(3)
    strict = dataclasses.replace(GeometrySettings(), min_inlier_ratio=0.5)
    fit = fit_homography(src, dst, dataclasses.replace(strict, min_inlier_ratio=0.2), polygon, sample)
    assert fit.reason is None and fit.inliers == 38  # 38 of 93: ratio 0.41
    rng = np.random.default_rng(4)
    extra = rng.uniform([0, 0], [300, 240], (30, 2))
    src2, dst2 = np.vstack([src, extra]), np.vstack([dst, project(h, extra)])
    inliers = np.concatenate([fit.inlier_mask, np.ones(30, bool)])
    sample2 = np.concatenate([sample, np.zeros(30, bool)])
    everyone = refit_homography(src2, dst2, inliers, strict, polygon, sample=sample2)
    assert everyone is not None and everyone.reason is None  # 68 of 123: 0.55
    putative = refit_homography(src2, dst2, inliers, strict, polygon, sample=sample2, putative=93)
    assert putative is not None and putative.reason == "low_inlier_ratio"
    assert putative.inliers == 68  # the appended matches stay inliers; only the ratio leaves them out
    with pytest.raises(ValueError, match=r"putative must be in 1\.\.123, got 124"):
        refit_homography(src2, dst2, inliers, strict, polygon, putative=124)


def test_similarity_fit_sample_selects_inliers_among_all_matches() -> None:
    src, dst, polygon, sim = _clustered_matches(5, outliers=8)
    # 10 more under the similarity and outside the sample: inliers of the fit all the same.
    rng = np.random.default_rng(9)
    extra = rng.uniform([140, 110], [160, 130], (10, 2))
    src2, dst2 = np.vstack([src, extra]), np.vstack([dst, project(sim, extra) + rng.normal(0, 0.5, (10, 2))])
    sample = np.arange(len(src2)) < len(src)
    fit = fit_homography(src2, dst2, GeometrySettings(), polygon, sample)
    assert fit.reason is None and fit.model == "similarity"
    assert fit.inlier_mask[38:].all() and not fit.inlier_mask[30:38].any()


# -- registries --------------------------------------------------------------------------------


def test_unknown_locator_backend() -> None:
    assert "classical" in registry.names()
    with pytest.raises(UnknownBackendError) as info:
        registry.load("imssp-typo")
    assert "classical" in str(info.value)
    assert "imssp-typo" in str(info.value)
    assert info.value.kind == "locator"
    assert "classical" in info.value.valid
    with pytest.raises(LookupError):  # UnknownBackendError is a LookupError too
        open_locator(dataclasses.replace(LocatorSettings(), backend="nope"))


def test_unknown_camera_backend() -> None:
    with pytest.raises(UnknownBackendError) as info:
        open_camera(CameraSettings(backend="gige"))
    assert "files" in str(info.value)


def test_backend_with_a_missing_package_is_unavailable() -> None:
    reg: BackendRegistry[object] = BackendRegistry("camera", {"vendor": "no_such_vendor_sdk_module:Cam"})
    with pytest.raises(BackendUnavailableError) as info:
        reg.load("vendor")
    assert "vendor" in str(info.value)
    reg.register("plain", dict)
    assert reg.load("plain") is dict
    assert reg.names() == ["plain", "vendor"]


# -- FileCamera --------------------------------------------------------------------------------


@pytest.fixture()
def frames(tmp_path: Path) -> dict[str, np.ndarray]:
    """Three real photo crops written in an order that is not their sorted order."""
    photo = bgr(skimage.data.coffee())
    images = {
        "frame_b.png": photo[0:120, 0:160].copy(),
        "frame_c.png": photo[100:220, 300:460].copy(),
        "frame_a.png": photo[200:320, 100:260].copy(),
    }
    for name, image in images.items():
        assert cv2.imwrite(str(tmp_path / name), image)
    assert cv2.imwrite(str(tmp_path / "other.jpg"), photo)
    return images


def file_settings(pattern: str, loop: bool = True, timeout_s: float = 1.0) -> CameraSettings:
    return CameraSettings(backend="files", grab_timeout_s=timeout_s, files=FileCameraSettings(pattern, loop))


def test_file_camera_serves_the_glob_in_sorted_order(tmp_path: Path, frames: dict[str, np.ndarray]) -> None:
    camera = open_camera(file_settings(str(tmp_path / "frame_*.png")))
    assert isinstance(camera, FileCamera)
    try:
        served = []
        for _ in range(5):
            t = camera.trigger()
            frame = camera.grab()
            assert frame.host_time == t
            served.append(frame)
        assert [f.frame_id for f in served] == [1, 2, 3, 4, 5]
        order = ["frame_a.png", "frame_b.png", "frame_c.png", "frame_a.png", "frame_b.png"]  # loops
        for frame, name in zip(served, order, strict=True):
            np.testing.assert_array_equal(frame.image, frames[name])
        assert all(b.host_time >= a.host_time for a, b in itertools.pairwise(served))
    finally:
        camera.shutdown()


def test_file_camera_without_loop_stops_after_the_last_file(tmp_path: Path, frames: dict[str, np.ndarray]) -> None:
    camera = open_camera(file_settings(str(tmp_path / "frame_*.png"), loop=False))
    for _ in range(3):
        camera.trigger()
        camera.grab()
    camera.trigger()
    with pytest.raises(CameraError, match="all image files served"):
        camera.grab()
    camera.shutdown()


def test_file_camera_times_out_without_a_trigger(tmp_path: Path, frames: dict[str, np.ndarray]) -> None:
    camera = open_camera(file_settings(str(tmp_path / "frame_*.png"), timeout_s=0.05))
    t0 = time.monotonic()
    with pytest.raises(CameraTimeoutError):
        camera.grab()
    assert time.monotonic() - t0 >= 0.045
    with pytest.raises(CameraTimeoutError):
        camera.grab(timeout_s=0.01)
    # A trigger from another thread wakes a waiting grab.
    timer = threading.Timer(0.05, camera.trigger)
    timer.start()
    frame = camera.grab(timeout_s=2.0)
    timer.join()
    assert frame.frame_id == 1
    np.testing.assert_array_equal(frame.image, frames["frame_a.png"])
    camera.shutdown()


def test_file_camera_not_found(tmp_path: Path) -> None:
    with pytest.raises(CameraNotFoundError):
        open_camera(file_settings(str(tmp_path / "*.png")))
    with pytest.raises(CameraNotFoundError):
        open_camera(file_settings(""))


def test_file_camera_unreadable_file(tmp_path: Path) -> None:
    (tmp_path / "bad.png").write_bytes(b"not an image at all")
    camera = open_camera(file_settings(str(tmp_path / "*.png")))
    camera.trigger()
    with pytest.raises(CameraError, match="cannot read image"):
        camera.grab()
    camera.shutdown()


def test_file_camera_shutdown_twice_is_safe(tmp_path: Path, frames: dict[str, np.ndarray]) -> None:
    settings = file_settings(str(tmp_path / "frame_*.png"))
    unopened = FileCamera(settings)
    with pytest.raises(CameraError, match="not open"):
        unopened.grab()
    unopened.shutdown()
    unopened.shutdown()

    camera = open_camera(settings)
    camera.trigger()
    camera.grab()
    camera.shutdown()
    camera.shutdown()
    with pytest.raises(CameraError, match="not open"):
        camera.grab()
    with pytest.raises(CameraError, match="not open"):
        camera.trigger()
    with pytest.raises(CameraError, match="shut down"):
        camera.open()
