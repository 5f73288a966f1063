"""The imssp locator (improved MSRCR + XFeat + LighterGlue in ONNX Runtime + PROSAC) on rendered rocks."""

from __future__ import annotations

import dataclasses
from functools import partial

import cv2
import numpy as np
import pytest
from locator_support import locate_pair_with

from appliance.locator import Locator, MatchSet, open_locator
from appliance.locator.classical import ClassicalFeatures
from appliance.locator.geometry import METHODS
from appliance.locator.imssp import (
    TURN_MIN_SIMILARITY,
    ImsspLocator,
    TurnedCopies,
    TurnedFeatures,
    _homography_support,
    _lowpass,
    _mutual_pairs,
    _near,
    _preselect,
    _turn_order,
    _unturn,
    turn_matrix,
)
from appliance.locator.settings import GeometrySettings, LocatorSettings
from appliance.models.runtime import Features
from lab.bench.metrics import localization_errors, localized, project
from lab.models.training.data import TRAIN_SEED_BASE
from simulator.datasets import make_pair
from simulator.recognition import RECOGNITION_MM_PER_PX, RECOGNITION_SIZE
from simulator.scene import BeltTexture, CameraModel, Lighting, Pose2D, RockFactory, SceneRenderer, recognition_view

SORT_CAM = CameraModel.looking_down((1440, 1080), (0.0, 0.0), 0.5, tilt_deg=(3.0, 2.0))
SCALE_HINT = RECOGNITION_MM_PER_PX / 0.5


@pytest.fixture(scope="module")
def imssp() -> Locator:
    loc = open_locator(LocatorSettings())  # the default backend
    assert loc.backend_name == "imssp"
    loc.warm_up()
    return loc


@pytest.fixture(scope="module")
def renderer() -> SceneRenderer:
    return SceneRenderer(BeltTexture(11))


def render_pair(
    renderer: SceneRenderer, seed: int, turn_deg: float, kind: str = "gangue"
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Recognition image + outline, sorting image, and the true outline in sorting pixels."""
    rng = np.random.default_rng(seed)
    factory = RockFactory(seed)
    rock = factory.make(kind, 1, size_mm=150)  # type: ignore[arg-type]
    clutter = [(factory.make("coal", 2, size_mm=110), Pose2D(145, 35, 20))]
    rec_cam = CameraModel.looking_down(RECOGNITION_SIZE, (0.0, 0.0), RECOGNITION_MM_PER_PX)
    rec, polygon = recognition_view(renderer, rec_cam, rock, Pose2D(0, 0, 10), clutter, 0.0, Lighting(), rng)
    pose = Pose2D(30, -15, 10 + turn_deg)
    moved = [(c, Pose2D(p.x_mm + 30, p.y_mm - 15, p.theta_deg)) for c, p in clutter]
    light = Lighting(gain=0.85, gamma=1.2, gradient=0.25, noise_sigma=3.0)
    sort = renderer.render(SORT_CAM, [(rock, pose), *moved], 0.0, light, rng)
    truth = SORT_CAM.world_to_image(pose.transform(rock.outline_mm))
    return rec, polygon, sort, truth


def box_around(points: np.ndarray, half: int = 300) -> tuple[int, int, int, int]:
    c = points.mean(axis=0)
    return (int(c[0]) - half, int(c[1]) - half, int(c[0]) + half, int(c[1]) + half)


@pytest.mark.parametrize(
    ("seed", "turn", "kind"),
    [(1, 0, "gangue"), (2, 35, "coal"), (3, 90, "gangue"), (4, 180, "coal"), (5, 255, "gangue")],
)
def test_finds_a_rock_any_way_up(imssp: Locator, renderer: SceneRenderer, seed: int, turn: float, kind: str) -> None:
    rec, polygon, sort, truth = render_pair(renderer, seed, turn, kind)
    result = imssp.locate(rec, polygon, sort, box_around(truth), SCALE_HINT)
    assert result.found, result.summary()
    assert result.polygon is not None
    err = np.linalg.norm(result.polygon.mean(axis=0) - truth.mean(axis=0))
    assert err < 3.0, err
    assert result.inliers >= 30
    # Matches are handed to PROSAC best first (the guided ones, appended after the fit, are not the matcher's).
    assert result.scores is not None and np.all(np.diff(result.scores[: result.matches]) <= 0)


@pytest.mark.parametrize("box", [(1416, 300, 1500, 666), (500, -300, 866, 24)])
def test_a_search_region_cut_to_a_strip_at_the_edge_of_the_view_is_refused(
    imssp: Locator, renderer: SceneRenderer, box: tuple[int, int, int, int]
) -> None:
    # The view cuts the box to 24 px: too small for the extractor, refused without an error.
    rec, polygon, sort, _ = render_pair(renderer, 1, 0)
    result = imssp.locate(rec, polygon, sort, box, SCALE_HINT, global_search=False)
    assert not result.found and result.reason == "empty_search_region", result.summary()


@pytest.mark.parametrize(("seed", "turn"), [(1, 0), (3, 90), (5, 200)])
def test_a_rock_outside_its_search_box_is_found_by_the_coarse_search_of_the_whole_image(
    imssp: Locator, renderer: SceneRenderer, seed: int, turn: float
) -> None:
    rec, polygon, sort, truth = render_pair(renderer, seed, turn)
    c = truth.mean(axis=0)
    # The box predicted 500 px off (a large slip): the rock is not in it.
    box = box_around(truth + np.array([500.0 if c[0] < 720 else -500.0, 0.0]), half=200)
    alone = imssp.locate(rec, polygon, sort, box, SCALE_HINT, global_search=False)
    assert not alone.found
    result = imssp.locate(rec, polygon, sort, box, SCALE_HINT)
    assert result.found and result.elsewhere and result.polygon is not None, result.summary()
    assert np.linalg.norm(result.polygon.mean(axis=0) - c) < 3.0


def test_homography_support_counts_the_matches_one_homography_explains() -> None:
    rng = np.random.default_rng(0)
    h = np.array([[0.9, -0.3, 40.0], [0.3, 0.9, -10.0], [2e-4, 0.0, 1.0]])
    src = rng.uniform(0, 400, (60, 2))
    dst = cv2.perspectiveTransform(src.reshape(-1, 1, 2), h).reshape(-1, 2)
    dst[40:] = rng.uniform(0, 400, (20, 2))  # 20 outliers
    conf = rng.uniform(0, 1, 60)
    support = _homography_support(src, dst, conf, GeometrySettings())
    assert 40 <= support <= 42  # a random outlier may land within 3 px by chance
    assert _homography_support(src[:3], dst[:3], conf[:3], GeometrySettings()) == 0


# GD-RT pairs where the best-agreeing turn gives dozens of matches that no homography explains; the
# next turn finds the rock. Judging a turn by its match count (not its support) would miss each of them.
@pytest.mark.parametrize(("level", "index"), [("+45deg", 22), ("-45deg", 39), ("-90deg", 92)])
def test_a_turn_with_inconsistent_matches_does_not_end_the_search(imssp: Locator, level: str, index: int) -> None:
    pair = make_pair("GD-RT", level, index)
    result = imssp.locate(pair.recognition, pair.recognition_outline, pair.sorting, pair.search_box, pair.scale_hint)
    assert result.found, result.summary()
    assert result.polygon is not None
    assert localized(*localization_errors(pair.geometry.grasp_from_polygon(result.polygon, result.axis), pair.truth))


# Rocks with two bounding rectangles within 0.1 % of the same area, 14 and 6 deg apart: with the outline 0.1 px
# off, a rectangle fitted afresh can take the other one. The recognition rectangle's direction, carried by the
# homography, keeps the grasp on the rock's own rectangle.
@pytest.mark.parametrize(("dataset", "level", "index"), [("GD-ST", "0.5alpha", 163), ("GD-OT", "80cm", 102)])
def test_the_grasp_rectangle_follows_the_recognition_rectangle(
    imssp: Locator, dataset: str, level: str, index: int
) -> None:
    pair = make_pair(dataset, level, index)
    result = imssp.locate(pair.recognition, pair.recognition_outline, pair.sorting, pair.search_box, pair.scale_hint)
    assert result.found and result.polygon is not None and result.axis is not None, result.summary()
    assert np.abs(result.polygon - pair.sorting_outline).max() < 1.0  # the outline itself is right
    centre, angle = localization_errors(pair.geometry.grasp_from_polygon(result.polygon, result.axis), pair.truth)
    assert centre < 1.0 and angle < 0.5, (centre, angle)


# A GD-CX mixed pair whose inliers lie on one part of the rock: the homography through them tilts a little
# (within the default bound). With a bound it exceeds, the homography is refused for its perspective and gives
# way to the similarity fit, which localizes the rock; without the fallback it is not found.
def test_a_tilted_fit_from_clustered_inliers_gives_way_to_a_similarity() -> None:
    pair = make_pair("GD-CX", "mixed", 47)
    result, _ = locate_pair_with(pair, geometry={"max_perspective_ratio": 1.002})
    assert result.model == "similarity"
    with pytest.raises(AssertionError, match="perspective"):
        locate_pair_with(pair, geometry={"max_perspective_ratio": 1.002, "similarity_fallback": False})
    assert localized(*localization_errors(pair.geometry.grasp_from_polygon(result.polygon, result.axis), pair.truth))


def test_unconfident_matches_do_not_vote_in_the_fit(imssp: Locator) -> None:
    # The robust fit draws its samples and votes from the matches at or above fit_min_confidence only; the rest
    # join a fit where it agrees with them (geometry.weak_match_threshold_px).
    floor = LocatorSettings().imssp.fit_min_confidence
    assert floor > 0
    scores = np.array([0.9, floor / 2, floor, 0.5, 0.0])
    points = np.zeros((len(scores), 2))
    sample = imssp._fit_sample(MatchSet(points, points, scores, len(scores), len(scores)))
    assert sample is not None and sample.tolist() == [True, False, True, True, False]


def test_prosac_is_what_runs_by_default() -> None:
    settings = LocatorSettings()
    assert settings.geometry.method == "prosac"
    assert METHODS[settings.geometry.method] == cv2.USAC_PROSAC


def test_unrelated_pair_is_not_found(imssp: Locator, renderer: SceneRenderer) -> None:
    rec, polygon, _, _ = render_pair(renderer, 7, 0)
    _, _, other, other_truth = render_pair(renderer, 8, 0)  # a different rock, different belt patch
    result = imssp.locate(rec, polygon, other, box_around(other_truth), SCALE_HINT)
    assert not result.found
    assert result.reason is not None
    # The second opinion was asked too (the networks found nothing) and found nothing either.
    assert "second_opinion" in result.timings_ms and not result.second_opinion
    assert result.timings_ms["total"] >= result.timings_ms["second_opinion"] > 0


def starved(second_opinion: str) -> Locator:
    """The default imssp backend with 8 sorting keypoints: the networks can never give the 12 inliers a
    verified target needs, so whatever is found is the second opinion's."""
    base = LocatorSettings()
    onnx = dataclasses.replace(base.imssp.onnx, top_k_sorting=8)
    imssp = dataclasses.replace(base.imssp, onnx=onnx, second_opinion=second_opinion)
    return open_locator(dataclasses.replace(base, imssp=imssp))


def test_second_opinion_finds_what_the_networks_miss() -> None:
    pair = make_pair("GD-OT", "80cm", 0)
    args = (pair.recognition, pair.recognition_outline, pair.sorting, pair.search_box, pair.scale_hint)
    alone = starved("").locate(*args)
    assert not alone.found and alone.reason in {"few_matches", "few_inliers"}
    assert "second_opinion" not in alone.timings_ms
    result = starved("sift").locate(*args)
    assert result.found and result.polygon is not None, result.summary()
    assert result.second_opinion and result.summary()["second_opinion"] is True
    assert result.inliers >= 12
    assert np.abs(result.polygon - pair.sorting_outline).max() < 3.0
    assert localized(*localization_errors(pair.geometry.grasp_from_polygon(result.polygon, result.axis), pair.truth))
    # Its time is added to the networks' (it runs after them).
    assert result.timings_ms["total"] > result.timings_ms["second_opinion"] > 0
    assert {"features", "match"} <= set(result.timings_ms)


# GD-CX mixed pairs (harsh light, gloss, dust, blur, JPEG) where too few of the networks' matches agree on one
# homography. SIFT on the unenhanced images finds and localizes them.
@pytest.mark.parametrize("index", [58, 150])
def test_the_default_finds_rocks_the_networks_miss_under_harsh_conditions(imssp: Locator, index: int) -> None:
    pair = make_pair("GD-CX", "mixed", index)
    result = imssp.locate(pair.recognition, pair.recognition_outline, pair.sorting, pair.search_box, pair.scale_hint)
    assert result.found and result.polygon is not None, result.summary()
    assert localized(*localization_errors(pair.geometry.grasp_from_polygon(result.polygon, result.axis), pair.truth))


def test_second_opinion_features_are_prepared_only_for_the_targets_that_need_them(
    imssp: Locator, renderer: SceneRenderer
) -> None:
    rec, polygon, _, _ = render_pair(renderer, 9, 0)
    assert imssp.prepare(rec, polygon).second is None  # the networks usually decide: no SIFT on every target
    assert imssp.second_opinion is not None and imssp.second_opinion.settings.classical.detector == "sift"
    base = LocatorSettings()
    ahead = open_locator(dataclasses.replace(base, imssp=dataclasses.replace(base.imssp, second_opinion_ahead=True)))
    prepared = ahead.prepare(rec, polygon)
    assert prepared.second is not None
    assert isinstance(prepared.second.features, ClassicalFeatures)
    assert len(prepared.second.features.keypoints) > 50
    assert starved("").prepare(rec, polygon).second is None
    # A target the networks miss gets its second opinion prepared on the sorting-time path, and its time counted.
    pair = make_pair("GD-CX", "mixed", 58)
    target = imssp.prepare(pair.recognition, pair.recognition_outline, scale_hint=pair.scale_hint)
    result = imssp.locate_prepared(target, pair.sorting, pair.search_box, pair.scale_hint)
    assert result.second_opinion and target.second is not None
    assert isinstance(target.second.features, ClassicalFeatures)
    assert result.timings_ms["second_opinion"] > target.second.prepare_ms > 0


def test_preparation_yields_before_each_turned_extraction(imssp: Locator, renderer: SceneRenderer) -> None:
    """The service's prepare thread waits in ``yield_to`` while a capture is matched: it must be called
    before every extraction, and what it waits for must not change the result."""
    rec, polygon, _, _ = render_pair(renderer, 9, 0)
    settings = LocatorSettings()
    ahead = ImsspLocator(
        dataclasses.replace(settings, imssp=dataclasses.replace(settings.imssp, turn_probes_ahead=True))
    )
    for loc, extractions in ((imssp, 1), (ahead, 9)):  # the unturned copy; with the probes ahead, eight more
        calls: list[float] = []
        prepared = loc.prepare(rec, polygon, partial(calls.append, 0.0))
        copies: TurnedCopies = prepared.features
        assert sorted(copies.full) == [0] and len(copies.probes) == extractions - 1
        assert len(calls) == extractions  # the second opinion is detected only when it is asked
        plain: TurnedCopies = loc.prepare(rec, polygon).features
        for a, b in zip([*copies.probes, copies.full[0]], [*plain.probes, plain.full[0]], strict=True):
            assert np.array_equal(a.features.keypoints, b.features.keypoints)


def test_an_unturned_rock_needs_no_probes(imssp: Locator, renderer: SceneRenderer) -> None:
    """A rock turned by 5 degrees: the unturned copy, extracted ahead, tells the turn; no probe is extracted and
    no other copy."""
    rec, polygon, sort, truth = render_pair(renderer, 4, 5)
    prepared = imssp.prepare(rec, polygon, scale_hint=SCALE_HINT)
    result = imssp.locate_prepared(prepared, sort, box_around(truth), SCALE_HINT)
    assert result.found and result.polygon is not None, result.reason
    assert np.linalg.norm(result.polygon.mean(axis=0) - truth.mean(axis=0)) < 3.0
    copies: TurnedCopies = prepared.features
    assert not copies.probes and sorted(copies.full) == [0]


def test_only_the_copies_the_probes_choose_are_extracted_in_full(imssp: Locator, renderer: SceneRenderer) -> None:
    """A rock turned by 100 degrees, with no copy extracted ahead: the probes tell the turn; the copy at 90
    degrees is extracted (with at most its neighbour, when the probes cannot tell the two apart) and the rock is
    found with it."""
    settings = LocatorSettings()
    probing = ImsspLocator(
        dataclasses.replace(settings, imssp=dataclasses.replace(settings.imssp, expected_turn_ahead=False))
    )
    rec, polygon, sort, truth = render_pair(renderer, 4, 100)
    prepared = probing.prepare(rec, polygon, scale_hint=SCALE_HINT)
    assert not prepared.features.full and not prepared.features.probes
    result = probing.locate_prepared(prepared, sort, box_around(truth), SCALE_HINT)
    assert result.found and result.polygon is not None, result.reason
    assert np.linalg.norm(result.polygon.mean(axis=0) - truth.mean(axis=0)) < 3.0
    copies: TurnedCopies = prepared.features
    assert len(copies.probes) == 8
    extracted = sorted(copies.angles[i] for i in copies.full)
    assert 90.0 in extracted and set(extracted) <= {90.0, 135.0}, extracted
    assert result.timings_ms["copies"] > 0 and result.timings_ms["turn"] > 0


def test_the_fallback_judges_every_copy_only_below_its_support(renderer: SceneRenderer) -> None:
    """The rock turned by 100 degrees, as above, where the 90-degree copy's homography explains about 116
    matches: with min_inliers 80 both chosen copies are matched (116 is below the 2 x 80 that ends the search).
    Then every copy is extracted in full only while the best support is below turn_fallback_support x 80:
    at 1 (the default) the fallback does not run, at 2 it does; the rock is found either way."""
    rec, polygon, sort, truth = render_pair(renderer, 4, 100)
    base = LocatorSettings()
    assert base.imssp.turn_fallback_support == 1.0
    geometry = dataclasses.replace(base.geometry, min_inliers=80)
    for support, everything in ((1.0, False), (2.0, True)):
        imssp = dataclasses.replace(base.imssp, expected_turn_ahead=False, turn_fallback_support=support)
        locator = ImsspLocator(dataclasses.replace(base, imssp=imssp, geometry=geometry))
        prepared = locator.prepare(rec, polygon, scale_hint=SCALE_HINT)
        result = locator.locate_prepared(prepared, sort, box_around(truth), SCALE_HINT)
        assert result.found and result.polygon is not None, (support, result.reason)
        assert np.linalg.norm(result.polygon.mean(axis=0) - truth.mean(axis=0)) < 3.0
        copies: TurnedCopies = prepared.features
        extracted = {copies.angles[i] for i in copies.full}
        if everything:
            assert extracted == set(copies.angles)
        else:
            assert 90.0 in extracted and len(extracted) == 2, extracted  # the chosen copy and the next nearest


def test_turned_features_map_back_onto_the_target(imssp: Locator, renderer: SceneRenderer) -> None:
    rec, polygon, _, _ = render_pair(renderer, 9, 0)
    prepared = imssp.prepare(rec, polygon)
    copies: TurnedCopies = prepared.features
    assert isinstance(imssp, ImsspLocator)
    full = [imssp._copy(copies, i) for i in range(len(copies.angles))]
    imssp._probes(copies)
    assert [t.angle_deg for t in copies.probes] == [0, 45, 90, 135, 180, 225, 270, 315]
    assert [t.angle_deg for t in full] == [0, 45, 90, 135, 180, 225, 270, 315]
    h, w = rec.shape[:2]
    # A probe's keypoint is a whole pixel at half resolution: up to a pixel off at full resolution, each way.
    near_mask = cv2.dilate(prepared.mask, np.ones((5, 5), np.uint8))
    for probe, t in [(True, t) for t in copies.probes] + [(False, t) for t in full]:
        assert len(t.features) > (20 if probe else 150)
        pts = np.rint(t.keypoints_original).astype(int)
        assert pts[:, 0].min() >= 0 and pts[:, 0].max() < w and pts[:, 1].min() >= 0 and pts[:, 1].max() < h
        inside = (near_mask if probe else prepared.mask)[pts[:, 1], pts[:, 0]] > 0
        assert inside.mean() > 0.97, (t.angle_deg, inside.mean())


def test_a_copy_on_its_window_keeps_the_whole_turned_images_keypoint_budget(
    imssp: Locator, renderer: SceneRenderer
) -> None:
    """A full copy is extracted on the turned outline's box with recognition_context_px of belt around it, on
    fewer pixels than the whole turned image, and still gives the whole budget of keypoints on the rock: the
    large graph is used where the small one's top-K would mostly fall on the context."""
    assert isinstance(imssp, ImsspLocator)
    context = imssp.imssp.recognition_context_px
    assert context > 0
    whole_images = dataclasses.replace(imssp.imssp, recognition_context_px=0)
    whole = ImsspLocator(dataclasses.replace(imssp.settings, imssp=whole_images))
    rec, polygon, _, _ = render_pair(renderer, 9, 0)
    prepared = imssp.prepare(rec, polygon)
    on_window, on_whole = prepared.features, whole.prepare(rec, polygon).features
    budget = imssp.onnx.top_k_recognition
    for i in (1, 2):  # 45 and 90 degrees
        window = imssp._copy(on_window, i)
        full = whole._copy(on_whole, i)
        assert len(full.features) == budget
        assert len(window.features) == budget, (window.angle_deg, len(window.features))
        w, h = on_window.image.shape[1], on_window.image.shape[0]
        _, canvas = turn_matrix(window.angle_deg, w, h)
        assert window.features.image_size == canvas  # the matcher sees the whole turned image's frame
        # On the rock, and more than half of them where the whole image puts its own (the context changes the
        # network's view near the window's edges, not what it finds on the rock).
        pts = np.rint(window.keypoints_original).astype(int)
        assert (prepared.mask[pts[:, 1], pts[:, 0]] > 0).mean() > 0.97
        dist = np.linalg.norm(window.keypoints_original[:, None] - full.keypoints_original[None], axis=2)
        assert (dist.min(axis=1) < 1.5).mean() > 0.5


@pytest.mark.parametrize("angle", [30.0, 45.0, 137.0, 300.0])
def test_turn_matrix_round_trip(angle: float) -> None:
    w, h = 455, 360
    m, (cw, ch) = turn_matrix(angle, w, h)
    pts = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1], [200.5, 100.25]], np.float64)
    turned = pts @ m[:, :2].T + m[:, 2]
    assert turned.min() >= -1e-9 and turned[:, 0].max() <= cw - 1 + 1e-9 and turned[:, 1].max() <= ch - 1 + 1e-9
    np.testing.assert_allclose(_unturn(turned, angle, w, h), pts, atol=1e-9)


@pytest.mark.parametrize("angle", [0, 90, 180, 270])
def test_unturn_inverts_cv2_rotate(angle: int) -> None:
    w, h = 7, 4
    img = np.arange(w * h, dtype=np.int32).reshape(h, w)
    codes = {90: cv2.ROTATE_90_CLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_COUNTERCLOCKWISE}
    turned = img if angle == 0 else cv2.rotate(img, codes[angle])
    th, tw = turned.shape
    uv = np.array([[u, v] for v in range(th) for u in range(tw)], np.float64)
    xy = np.rint(_unturn(uv, angle, w, h)).astype(int)
    assert np.array_equal(img[xy[:, 1], xy[:, 0]], turned[uv[:, 1].astype(int), uv[:, 0].astype(int)])


def _unit_features(d: np.ndarray, kpts: np.ndarray | None = None) -> Features:
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    k = np.zeros((len(d), 2), np.float32) if kpts is None else kpts.astype(np.float32)
    return Features(k, np.ones(len(d), np.float32), d, (64, 64))


def test_mutual_pairs_are_the_mutual_nearest_neighbours_above_the_similarity() -> None:
    """Against the definition, pair by pair: i and j are each other's most similar, and similar enough."""
    rng = np.random.default_rng(3)
    for n, m in ((1, 1), (5, 40), (300, 120), (64, 64)):
        a = rng.standard_normal((n, 64))
        shared = min(n, m) // 2
        copies = a[:shared] + 0.1 * rng.standard_normal((shared, 64))
        b = np.concatenate([copies, rng.standard_normal((m - shared, 64))])
        fa, fb = _unit_features(a), _unit_features(b)
        sim = fa.descriptors @ fb.descriptors.T
        best = sim.argmax(axis=1)
        expected = [
            (i, int(j)) for i, j in enumerate(best) if sim[:, j].argmax() == i and sim[i, j] > TURN_MIN_SIMILARITY
        ]
        i0, i1 = _mutual_pairs(sim)
        assert list(zip(i0.tolist(), i1.tolist(), strict=True)) == expected
        assert len(expected) >= shared * 0.8  # the near-copies are found: the check can fail
    i0, i1 = _mutual_pairs(np.zeros((0, 3), np.float32))
    assert len(i0) == len(i1) == 0


def _turn_scene(
    rng: np.random.Generator, turn_deg: float, consistent: dict[float, int], random: dict[float, int]
) -> tuple[list[TurnedFeatures], Features, np.ndarray]:
    """Turned copies (angle -> how many of its keypoints have a sorting partner where a rotation by
    ``turn_deg`` puts them, and how many have a partner at a random place), and the sorting features."""
    a = np.deg2rad(turn_deg)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    turned, sort_desc, sort_pts = [], [], []
    for angle in sorted(set(consistent) | set(random)):
        n_ok, n_bad = consistent.get(angle, 0), random.get(angle, 0)
        pts = rng.uniform(0, 300, (n_ok + n_bad, 2))
        desc = rng.standard_normal((n_ok + n_bad, 64))
        sort_desc.append(desc + 0.05 * rng.standard_normal(desc.shape))
        sort_pts.append(np.concatenate([pts[:n_ok] @ rot.T * 2.0 + 40.0, rng.uniform(0, 700, (n_bad, 2))]))
        f = _unit_features(desc, pts)
        turned.append(TurnedFeatures(angle, f, pts))
    fs = _unit_features(np.concatenate(sort_desc))
    return turned, fs, np.concatenate(sort_pts)


def test_turn_order_puts_the_geometrically_consistent_copy_first_not_the_one_with_most_agreement() -> None:
    rng = np.random.default_rng(5)
    # The 0-degree copy has twice the mutual neighbours, but only the 45-degree copy's fit one rotation.
    turned, fs, dst = _turn_scene(rng, 40.0, {45.0: 30, 90.0: 4}, {0.0: 60, 90.0: 10})
    order, sims, fit = _turn_order(turned, fs, dst, 3.0)
    assert [turned[i].angle_deg for i in order][:1] == [45.0]
    assert sorted(order) == list(range(len(turned)))
    for t, sim in zip(turned, sims, strict=True):  # each copy's similarities, for the pre-selection
        np.testing.assert_allclose(sim, t.features.descriptors @ fs.descriptors.T, rtol=1e-6)
    # The fit is the scene's: turned 40 degrees, scaled 2, shifted 40 px (and explains the 30 true pairs).
    assert fit is not None and 28 <= fit[0] <= 30
    a = np.deg2rad(40.0)
    c, s = 2 * np.cos(a), 2 * np.sin(a)
    np.testing.assert_allclose(fit[1], [[c, -s, 40.0], [s, c, 40.0]], atol=0.05)


def test_turn_order_has_no_fit_without_evidence() -> None:
    rng = np.random.default_rng(7)
    turned, fs, dst = _turn_scene(rng, 0.0, {}, {0.0: 2, 45.0: 2})
    assert _turn_order(turned, fs, dst, 3.0)[2] is None


def test_near_marks_candidates_within_the_radius_of_any_point() -> None:
    rng = np.random.default_rng(8)
    points, cand = rng.uniform(0, 100, (40, 2)), rng.uniform(-20, 120, (300, 2))
    expected = np.linalg.norm(cand[:, None, :] - points[None, :, :], axis=2).min(axis=1) <= 7.5
    assert 0 < expected.sum() < len(cand)  # both kinds present: the check can fail
    np.testing.assert_array_equal(_near(points, cand, 7.5), expected)
    assert not _near(np.zeros((0, 2)), cand, 7.5).any()


def test_preselect_puts_the_near_ones_first_and_fills_with_the_most_similar() -> None:
    rng = np.random.default_rng(9)
    fs = _unit_features(rng.standard_normal((50, 64)), rng.uniform(0, 100, (50, 2)))
    sim = rng.uniform(-1, 1, (20, 50)).astype(np.float32)
    best = sim.max(axis=0)
    sub, idx = _preselect(sim, fs, 10)
    assert sorted(idx.tolist()) == idx.tolist() and set(idx.tolist()) == set(np.argsort(-best)[:10].tolist())
    np.testing.assert_array_equal(sub.keypoints, fs.keypoints[idx])
    np.testing.assert_array_equal(sub.descriptors, fs.descriptors[idx])
    near = np.zeros(50, bool)
    near[::3] = True  # 17 marked
    gated = np.flatnonzero(near)
    idx = _preselect(sim, fs, 10, near)[1]  # the 10 most similar of the marked ones
    assert set(idx.tolist()) == set(gated[np.argsort(-best[gated])[:10]].tolist())
    # More budget than marked ones: all of them, then the most similar of the rest.
    idx = _preselect(sim, fs, 30, near)[1]
    rest = np.flatnonzero(~near)
    assert set(idx.tolist()) == set(gated.tolist()) | set(rest[np.argsort(-best[rest])[:13]].tolist())
    np.testing.assert_array_equal(_preselect(sim, fs, 0, near)[1], np.arange(50))  # no budget: all


def test_turn_order_goes_by_the_estimated_turn_then_by_evidence_near_half_way() -> None:
    rng = np.random.default_rng(6)
    # The rock turned 170 degrees; the best evidence is the 135-degree copy's, whose fit says 170: the
    # 180-degree copy (10 degrees off) goes first although its evidence is weaker.
    turned, fs, dst = _turn_scene(rng, 170.0, {135.0: 40, 180.0: 25}, {0.0: 10})
    assert turned[_turn_order(turned, fs, dst, 3.0)[0][0]].angle_deg == 180.0
    # Turned 22 degrees: half-way between 0 and 45 (within TURN_TIE_DEG), so the evidence decides.
    for stronger, weaker in ((0.0, 45.0), (45.0, 0.0)):
        turned, fs, dst = _turn_scene(rng, 22.0, {stronger: 40, weaker: 25}, {})
        order = _turn_order(turned, fs, dst, 3.0)[0]
        assert [turned[i].angle_deg for i in order[:2]] == [stronger, weaker]


def _imssp_with(**onnx: str | float) -> Locator:
    """The default imssp backend with these matcher settings and no second opinion: what the networks do alone."""
    settings = LocatorSettings()
    onnx_settings = dataclasses.replace(settings.imssp.onnx, **onnx)
    imssp_settings = dataclasses.replace(settings.imssp, onnx=onnx_settings, second_opinion="")
    return open_locator(dataclasses.replace(settings, imssp=imssp_settings))


@pytest.fixture(scope="module")
def shallow() -> Locator:
    return _imssp_with(fallback_matcher="")  # the first matcher alone


@pytest.fixture(scope="module")
def cascade() -> Locator:
    return _imssp_with()  # the first matcher, then the fallback where its matches are weakly supported


# GD-PH mixed 1 (a photographed surface, turned and scaled): the first matcher (fine-tuned, 4 layers) leaves too
# few supported matches to verify a fit; the cascade runs the published 6 layers there.
def test_unconfident_matches_do_not_make_a_weak_matcher_look_supported() -> None:
    """GD-PH mixed pair 1 needs the fallback matcher (below). Every mutual match reaches the fit (threshold
    0): counted in the support, the unconfident ones would make the first matcher's matches look supported and
    the fallback would not run; counted as the fit counts them (at or above fit_min_confidence), it runs and
    the rock is found and localized."""
    pair = make_pair("GD-PH", "mixed", 1)
    result, err = locate_pair_with(pair)
    assert LocatorSettings().imssp.onnx.match_threshold == 0.0
    assert localized(*localization_errors(pair.geometry.grasp_from_polygon(result.polygon, result.axis), pair.truth))
    assert err < 5.0, (result.summary(), err)  # a photographed surface, turned and scaled: its outline within 5 px


def test_the_fallback_matcher_finds_what_the_shallow_one_misses(shallow: Locator, cascade: Locator) -> None:
    pair = make_pair("GD-PH", "mixed", 1)
    args = (pair.recognition, pair.recognition_outline, pair.sorting, pair.search_box, pair.scale_hint)
    assert not shallow.locate(*args).found
    result = cascade.locate(*args)
    assert result.found and result.polygon is not None, result.summary()
    assert localized(*localization_errors(pair.geometry.grasp_from_polygon(result.polygon, result.axis), pair.truth))


def test_the_fallback_matcher_stays_idle_where_the_shallow_one_suffices(shallow: Locator, cascade: Locator) -> None:
    pair = make_pair("GD-OT", "80cm", 0)
    prepared = shallow.prepare(pair.recognition, pair.recognition_outline)
    a = shallow.locate_prepared(prepared, pair.sorting, pair.search_box, pair.scale_hint)
    b = cascade.locate_prepared(prepared, pair.sorting, pair.search_box, pair.scale_hint)
    assert a.found and b.found and a.inliers >= 24  # plenty: the deeper matcher has nothing to add
    assert a.src is not None and b.src is not None
    np.testing.assert_array_equal(a.src, b.src)  # the shallow matcher's matches, not the full network's


def test_the_placement_gives_the_matcher_more_true_partners_than_similarity_alone() -> None:
    """On turned rocks (GD-RT full, training seeds), the sorting keypoints pre-selected for the first turned
    copy hold more keypoints at a true projection of one of its keypoints with the placement than without."""
    settings = LocatorSettings()
    placed = ImsspLocator(settings)
    plain = ImsspLocator(
        dataclasses.replace(settings, imssp=dataclasses.replace(settings.imssp, preselect_radius_px=0))
    )
    counts = []
    for index in range(4):
        pair = make_pair("GD-RT", "full", index, TRAIN_SEED_BASE)
        prepared = placed.prepare(pair.recognition, pair.recognition_outline)
        x0, y0, x1, y1 = pair.search_box
        side = placed._sorting_features(pair.sorting[y0:y1, x0:x1], {}, pair.scale_hint, 1.0)
        all_dst = side.keypoints
        row = []
        for loc in (placed, plain):
            copy, _, idx = next(loc._matcher_inputs(prepared.features, side))
            assert idx is not None and len(idx) == settings.imssp.sorting_preselect
            truth = project(pair.homography, copy.keypoints_original) - np.array([x0, y0])
            dist = np.linalg.norm(all_dst[idx][:, None, :] - truth[None, :, :], axis=2).min(axis=1)
            row.append(int((dist <= 3.0).sum()))
        counts.append(row)
    assert all(a >= b for a, b in counts), counts
    assert sum(a for a, _ in counts) > sum(b for _, b in counts), counts


def test_lowpass_keeps_coarse_structure_and_drops_what_a_coarser_camera_cannot_resolve() -> None:
    fine = np.indices((64, 80)).sum(axis=0) % 2 * 255  # a one-pixel checkerboard
    coarse = (np.indices((64, 80)) // 16).sum(axis=0) % 2 * 255  # 16-pixel squares
    for image in (fine, coarse):
        assert _lowpass(image.astype(np.uint8), 0.5).shape == image.shape
    assert _lowpass(fine.astype(np.uint8), 0.5).std() < 0.1 * fine.std()
    kept = _lowpass(coarse.astype(np.uint8), 0.5).astype(np.float64)
    assert np.abs(kept - coarse).mean() < 0.1 * coarse.std()


def test_recognition_features_are_low_passed_only_for_a_coarser_sorting_camera() -> None:
    """GD-ST 0.3 alpha: the sorting camera resolves the rock 0.58 times as finely as the recognition image. The
    recognition features prepared for that scale come from the low-passed image (other descriptors, still on
    the target) and find more of the true correspondences; for a finer camera, or switched off, the hint
    changes nothing."""
    settings = LocatorSettings()
    on = ImsspLocator(settings)
    off = ImsspLocator(
        dataclasses.replace(settings, imssp=dataclasses.replace(settings.imssp, recognition_lowpass=False))
    )
    tp = {"on": 0, "off": 0}
    for index in range(3):
        pair = make_pair("GD-ST", "0.3alpha", index, TRAIN_SEED_BASE)
        assert pair.scale_hint is not None and pair.scale_hint < 0.7
        low = on.prepare(pair.recognition, pair.recognition_outline, scale_hint=pair.scale_hint)
        plain = on.prepare(pair.recognition, pair.recognition_outline)
        unchanged = off.prepare(pair.recognition, pair.recognition_outline, scale_hint=pair.scale_hint)
        finer = on.prepare(pair.recognition, pair.recognition_outline, scale_hint=1.5)
        first = [p.features.full[0].features.descriptors for p in (low, plain, unchanged, finer)]
        assert not np.array_equal(first[0], first[1])
        for same in first[2:]:
            np.testing.assert_array_equal(same, first[1])
        for name, prepared in (("on", low), ("off", plain)):
            result = on.locate_prepared(prepared, pair.sorting, pair.search_box, pair.scale_hint)
            assert result.found and result.polygon is not None, (index, name, result.reason)
            pose = pair.geometry.grasp_from_polygon(result.polygon, result.axis)
            assert localized(*localization_errors(pose, pair.truth)), (index, name)
            assert result.inlier_mask is not None
            src, dst = result.src[result.inlier_mask], result.dst[result.inlier_mask]
            tp[name] += int((np.linalg.norm(project(pair.homography, src) - dst, axis=1) <= 3.0).sum())
    assert tp["on"] > tp["off"], tp


def test_a_reduced_network_scale_maps_its_keypoints_back_and_still_finds_the_rock(renderer: SceneRenderer) -> None:
    settings = LocatorSettings()
    reduced = ImsspLocator(dataclasses.replace(settings, imssp=dataclasses.replace(settings.imssp, network_scale=0.8)))
    rec, polygon, sort, truth = render_pair(renderer, 1, 30)
    prepared = reduced.prepare(rec, polygon, scale_hint=SCALE_HINT)
    copies: TurnedCopies = prepared.features
    for t in [reduced._copy(copies, i) for i in range(len(copies.angles))]:
        assert t.network_scale == pytest.approx(0.8, abs=0.01)
        pts = np.rint(t.keypoints_original).astype(int)  # recognition pixels, not network pixels
        assert (prepared.mask[pts[:, 1], pts[:, 0]] > 0).mean() > 0.97
        # Spread over the target as at full scale (left in network pixels they would shrink towards the corner).
        extent = np.ptp(t.keypoints_original, axis=0)
        assert np.all(extent >= 0.8 * np.ptp(polygon, axis=0)), (t.angle_deg, extent)
    result = reduced.locate_prepared(prepared, sort, box_around(truth), SCALE_HINT)
    assert result.found and result.polygon is not None, result.reason
    assert np.linalg.norm(result.polygon.mean(axis=0) - truth.mean(axis=0)) < 3.0


# A zoomed-out sorting view (1 mm/px: 1.44 x 1.08 m) with rocks all over it: the box is where the tracker
# predicted the target, which slipped half a metre along the belt.
WIDE_CAM = CameraModel.looking_down((1440, 1080), (0.0, 0.0), 1.0, tilt_deg=(2.0, 1.0))


def render_slipped(
    renderer: SceneRenderer, seed: int, turn_deg: float, absent: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple[int, int, int, int]]:
    """Recognition image + outline, the wide sorting image with the target 0.5 m from its prediction (or
    without it: picked), its true outline there and the search box around the prediction."""
    rng = np.random.default_rng(seed)
    factory = RockFactory(seed)
    rock = factory.make("gangue", 1, size_mm=160)
    rec_cam = CameraModel.looking_down(RECOGNITION_SIZE, (0.0, 0.0), RECOGNITION_MM_PER_PX)
    rec, polygon = recognition_view(renderer, rec_cam, rock, Pose2D(0, 0, 15), [], 0.0, Lighting(), rng)
    others = [
        (factory.make(kind, 2 + i, size_mm=float(rng.uniform(90, 170))), Pose2D(x, y, float(rng.uniform(0, 360))))
        for i, (kind, x, y) in enumerate(
            [("coal", -250, -20), ("gangue", -420, 280), ("coal", -80, 330), ("gangue", 30, -300), ("coal", 520, -330)]
        )
    ]
    pose = Pose2D(250, 40, 15 + turn_deg)
    rocks = others if absent else [(rock, pose), *others]
    sort = renderer.render(WIDE_CAM, rocks, 0.0, Lighting(gain=0.9, gamma=1.1, noise_sigma=2.0), rng)
    truth = WIDE_CAM.world_to_image(pose.transform(rock.outline_mm))
    predicted = WIDE_CAM.world_to_image(np.array([[pose.x_mm - 500.0, pose.y_mm]]))
    return rec, polygon, sort, truth, box_around(predicted, half=180)


def test_a_rock_half_a_metre_from_its_box_is_found_by_the_global_search_with_its_pose(
    imssp: Locator, renderer: SceneRenderer
) -> None:
    rec, polygon, sort, truth, box = render_slipped(renderer, 8, 130)
    result = imssp.locate(rec, polygon, sort, box, RECOGNITION_MM_PER_PX / 1.0)
    assert result.found and result.elsewhere and result.homography is not None, result.summary()
    # The pose: the recognition outline carried by the homography lies on the true outline.
    placed = cv2.perspectiveTransform(polygon.reshape(-1, 1, 2).astype(np.float64), result.homography).reshape(-1, 2)
    assert np.abs(placed - truth).max() < 3.0


def test_the_global_search_does_not_find_a_rock_that_is_not_in_the_image(
    imssp: Locator, renderer: SceneRenderer
) -> None:
    rec, polygon, sort, _, box = render_slipped(renderer, 7, 0, absent=True)
    result = imssp.locate(rec, polygon, sort, box, RECOGNITION_MM_PER_PX / 1.0)
    assert not result.found, result.summary()
