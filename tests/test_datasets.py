"""The benchmark pairs: dataset definitions, ground truth at pixel level, determinism by seed."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from calibration.belt_geometry import rect_pose
from simulator.datasets import (
    DATASETS,
    QUICK_PAIRS,
    SEARCH_MARGIN_MM,
    SORTING_SIZE,
    Pair,
    PairScene,
    belt_texture,
    build_scene,
    clear_caches,
    get_dataset,
    make_pair,
    pairs_per_level,
    render_scene,
    sorting_mm_per_px,
)
from simulator.recognition import RECOGNITION_SIZE
from simulator.scene import Lighting, Rock, SceneRenderer

NEUTRAL = Lighting(noise_sigma=0.0)  # gain 1, gamma 1, no gradient, blur, highlights or JPEG


def test_datasets_follow_the_seed() -> None:
    assert list(DATASETS) == ["GD-OT", "GD-ST", "GD-RT", "GD-CX"]
    assert get_dataset("GD-OT").level_names == ["80cm", "70cm", "60cm", "50cm"]
    assert get_dataset("gd-st").level_names == ["0.3alpha", "0.5alpha", "0.7alpha", "0.9alpha"]
    assert get_dataset("GD-RT").level_names == ["-90deg", "-45deg", "0deg", "+45deg", "+90deg", "full"]
    assert get_dataset("GD-CX").level_names == ["water", "slag", "foreign", "mixed"]
    # The seed's defaults where a dataset does not vary a condition: 50 cm, alpha, 0 deg.
    for name in ("GD-ST", "GD-RT"):
        for lv in get_dataset(name).levels:
            assert lv.distances_cm == (50.0,)
    assert all(lv.rotation_deg == (0.0, 0.0) for lv in get_dataset("GD-OT").levels)
    assert get_dataset("GD-RT").level("full").rotation_deg == (0.0, 360.0)
    assert pairs_per_level(True) == QUICK_PAIRS and pairs_per_level(False) >= 200
    with pytest.raises(KeyError, match="valid datasets: GD-OT, GD-ST, GD-RT, GD-CX"):
        get_dataset("GD-XX")
    with pytest.raises(KeyError, match="valid levels: 80cm, 70cm, 60cm, 50cm"):
        get_dataset("GD-OT").level("90cm")


def test_camera_scale_by_distance_and_alpha() -> None:
    assert sorting_mm_per_px(60.0) == pytest.approx(0.5)
    assert sorting_mm_per_px(50.0) == pytest.approx(0.5 * 50 / 60)
    assert sorting_mm_per_px(80.0) == pytest.approx(0.5 * 80 / 60)
    assert sorting_mm_per_px(50.0, 0.5) == pytest.approx(2 * sorting_mm_per_px(50.0))  # half as large on screen
    scene = build_scene("GD-ST", "0.3alpha", 0)
    cam = scene.sorting_camera
    assert cam.image_size == SORTING_SIZE
    assert 1.0 / cam.px_per_mm_at(cam.centre_world()) == pytest.approx(sorting_mm_per_px(50.0, 0.3), rel=1e-6)


def _check_truth(pair: Pair) -> None:
    s = pair.scene
    assert pair.recognition.shape == (RECOGNITION_SIZE[1], RECOGNITION_SIZE[0], 3)
    assert pair.sorting.shape == (SORTING_SIZE[1], SORTING_SIZE[0], 3)
    projected = cv2.perspectiveTransform(pair.recognition_outline.reshape(-1, 1, 2).astype(np.float64), pair.homography)
    assert np.allclose(projected.reshape(-1, 2), pair.sorting_outline, atol=1e-6)
    belt_outline = s.sorting_camera.image_to_world(pair.sorting_outline)
    expected = rect_pose(belt_outline)
    assert math.isclose(pair.truth.x_mm, expected.x_mm, abs_tol=1e-3)
    assert math.isclose(pair.truth.angle_deg, expected.angle_deg, abs_tol=1e-3)
    # The recognition crop holds the whole target; the sorting search box too, as the service builds it.
    w, h = RECOGNITION_SIZE
    assert pair.recognition_outline.min() >= 0 and pair.recognition_outline[:, 0].max() < w
    assert pair.recognition_outline[:, 1].max() < h
    x0, y0, x1, y1 = pair.search_box
    assert pair.sorting_outline[:, 0].min() > x0 and pair.sorting_outline[:, 0].max() < x1
    assert pair.sorting_outline[:, 1].min() > y0 and pair.sorting_outline[:, 1].max() < y1
    expected_box = pair.geometry.search_box(s.predicted_mm, max(s.size_mm), SEARCH_MARGIN_MM, SORTING_SIZE)
    assert pair.search_box == expected_box
    # The tracker's prediction is off by the disturbance it does not know about.
    miss = math.hypot(s.predicted_mm[0] - pair.truth.x_mm, s.predicted_mm[1] - pair.truth.y_mm)
    assert miss < 60.0


def _white_target_mask(scene: PairScene, which: str) -> np.ndarray:
    """Render only the target, painted white, on the real belt with neutral light and no shadow; threshold."""
    renderer = SceneRenderer(belt_texture(scene.seed), shadow_strength=0.0)
    target: Rock = scene.target_sorting if which == "sorting" else scene.target_recognition
    white = target.with_texture(np.full_like(target.texture, 255))
    cam = scene.sorting_camera if which == "sorting" else scene.recognition_camera
    pose = scene.sorting_pose if which == "sorting" else scene.recognition_pose
    img = renderer.render(cam, [(white, pose)], scene.belt_offset_mm, NEUTRAL, np.random.default_rng(0))
    return np.asarray(img.min(axis=2) > 160, dtype=bool)  # the rubber belt stays below ~100 grey


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum()) / float((a | b).sum())


@pytest.mark.parametrize(
    ("dataset", "level", "index"),
    [
        ("GD-OT", "80cm", 0),
        ("GD-ST", "0.3alpha", 1),
        ("GD-RT", "+90deg", 2),
        ("GD-RT", "full", 3),
        ("GD-CX", "mixed", 0),
    ],
)
def test_ground_truth_outline_lands_on_the_rendered_target(dataset: str, level: str, index: int) -> None:
    pair = make_pair(dataset, level, index)
    _check_truth(pair)
    scene = pair.scene
    # The recognition outline projected by the true H, filled, against the target as rendered in the sorting view.
    projected = cv2.perspectiveTransform(pair.recognition_outline.reshape(-1, 1, 2).astype(np.float64), pair.homography)
    filled = np.zeros(pair.sorting.shape[:2], np.uint8)
    cv2.fillPoly(filled, [np.round(projected * 16).astype(np.int32)], 1, cv2.LINE_8, 4)
    rendered = _white_target_mask(scene, "sorting")
    # 0.97 is the brief's bar; these land at 0.99+, where a 2 px shift already drops big targets below 0.985.
    assert _iou(filled.astype(bool), rendered) > 0.985, _iou(filled.astype(bool), rendered)
    ys, xs = np.nonzero(rendered)
    fy, fx = np.nonzero(filled)
    assert math.hypot(xs.mean() - fx.mean(), ys.mean() - fy.mean()) < 0.3  # centroids agree to a fraction of a px
    rec_filled = np.zeros(pair.recognition.shape[:2], np.uint8)
    cv2.fillPoly(rec_filled, [np.round(pair.recognition_outline * 16).astype(np.int32)], 1, cv2.LINE_8, 4)
    assert _iou(rec_filled.astype(bool), _white_target_mask(scene, "recognition")) > 0.97


def test_texture_under_the_true_homography_agrees() -> None:
    """Interior colours agree: the recognition view warped by H matches the sorting view (neutral light), and a
    homography 4 px off does much worse."""
    scene = build_scene("GD-OT", "60cm", 1)
    renderer = SceneRenderer(belt_texture(scene.seed))
    rng = np.random.default_rng(0)
    rec = renderer.render(
        scene.recognition_camera, [(scene.target_recognition, scene.recognition_pose)], 0.0, NEUTRAL, rng
    )
    sort = renderer.render(scene.sorting_camera, [(scene.target_sorting, scene.sorting_pose)], 0.0, NEUTRAL, rng)
    pair = render_scene(scene)
    mask = np.zeros(sort.shape[:2], np.uint8)
    cv2.fillPoly(mask, [np.round(pair.sorting_outline).astype(np.int32)], 255)
    mask = cv2.erode(mask, np.ones((9, 9), np.uint8)) > 0

    def corr(h: np.ndarray) -> float:
        warped = cv2.warpPerspective(rec, h, SORTING_SIZE, flags=cv2.INTER_LINEAR)
        a = cv2.GaussianBlur(cv2.cvtColor(warped, cv2.COLOR_BGR2GRAY).astype(np.float32), (0, 0), 1.5)[mask]
        b = cv2.GaussianBlur(cv2.cvtColor(sort, cv2.COLOR_BGR2GRAY).astype(np.float32), (0, 0), 1.5)[mask]
        return float(np.corrcoef(a, b)[0, 1])

    good = corr(pair.homography)
    shifted = np.array([[1.0, 0.0, 4.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ pair.homography
    assert good > 0.97, good
    assert corr(shifted) < 0.9


def test_pairs_are_deterministic_by_seed() -> None:
    a = make_pair("GD-CX", "mixed", 2, seed=3)
    clear_caches()  # a fresh process would rebuild the belt and rocks: the same pixels come out
    b = make_pair("GD-CX", "mixed", 2, seed=3)
    assert np.array_equal(a.recognition, b.recognition) and np.array_equal(a.sorting, b.sorting)
    assert np.array_equal(a.homography, b.homography) and a.search_box == b.search_box and a.truth == b.truth
    other = make_pair("GD-CX", "mixed", 2, seed=4)
    assert not np.array_equal(a.sorting, other.sorting)
    assert not np.array_equal(a.sorting, make_pair("GD-CX", "mixed", 3, seed=3).sorting)


def test_conditions_and_disturbance() -> None:
    zero = build_scene("GD-RT", "0deg", 5)
    turned = build_scene("GD-RT", "+45deg", 5)
    # Levels of one index share the scene: same target and recognition pose, only the extra turn differs.
    assert zero.target_kind == turned.target_kind and zero.recognition_pose == turned.recognition_pose
    assert turned.sorting_pose.theta_deg - zero.sorting_pose.theta_deg == pytest.approx(45.0)
    assert turned.conditions.rotation_deg == 45.0 and zero.conditions.distance_cm == 50.0
    slip, drift, turn = zero.disturbance
    assert abs(slip) <= 2.5 * 15.0 and abs(drift) <= 2.5 * 10.0 and abs(turn) <= 2.5 * 4.0
    assert zero.sorting_pose.x_mm - zero.recognition_pose.x_mm == pytest.approx(slip)
    kinds = {build_scene("GD-OT", "50cm", i).target_kind for i in range(2)}
    assert kinds == {"gangue", "coal"}
    full = [build_scene("GD-RT", "full", i).conditions.rotation_deg for i in range(6)]
    assert all(0.0 <= r < 360.0 for r in full) and len(set(full)) == 6
    mixed = [build_scene("GD-CX", "mixed", i).conditions for i in range(6)]
    assert len({c.distance_cm for c in mixed}) > 1


def test_complex_belt_content() -> None:
    water = build_scene("GD-CX", "water", 0)
    assert water.contamination is not None and water.contamination.stains
    assert any(s.gloss > 0 for s in water.contamination.stains)
    slag = build_scene("GD-CX", "slag", 0)
    assert slag.contamination is not None and slag.contamination.particles
    # Fines stuck to the target: mostly shared between the views, not all.
    a, b = slag.target_recognition.texture, slag.target_sorting.texture
    assert a.shape == b.shape and not np.array_equal(a, b)
    assert np.array_equal(slag.target_recognition.outline_mm, slag.target_sorting.outline_mm)
    foreign = build_scene("GD-CX", "foreign", 0)
    assert any(r.kind == "foreign" for r, _ in foreign.sorting_clutter)
    plain = build_scene("GD-OT", "50cm", 0)
    assert plain.contamination is None and not any(r.kind == "foreign" for r, _ in plain.sorting_clutter)
    mixed = make_pair("GD-CX", "mixed", 0)
    assert mixed.scene.sorting_lighting.jpeg_quality is not None  # harsh: always compressed
