"""Guided matching: unmatched keypoint pairs that a verified homography and the descriptors agree on."""

from __future__ import annotations

import numpy as np
import pytest
from locator_support import locate_pair_with

from appliance.locator.geometry import HomographyFit
from appliance.locator.guided import _within, guided_pairs, one_to_one
from appliance.locator.settings import GuidedMatchSettings
from lab.bench.metrics import correct_matches, localization_errors, localized, score_pair
from simulator.datasets import make_pair

H = np.array([[1.5, 0.0, 10.0], [0.0, 1.5, -4.0], [0.0, 0.0, 1.0]])


def unit(rows: np.ndarray) -> np.ndarray:
    return np.asarray(rows / np.linalg.norm(rows, axis=1, keepdims=True), np.float32)


def scene() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Four recognition keypoints; their sorting partners where H puts them (the third 3 px off), one decoy."""
    src = np.array([[10.0, 10.0], [40.0, 12.0], [25.0, 30.0], [60.0, 50.0]])
    exact = src @ H[:2, :2].T + H[:2, 2]
    dst = np.vstack([exact[0] + [0.5, -0.4], exact[1], exact[2] + [3.0, 0.0], exact[3], exact[0] + [1.0, 1.0]])
    rng = np.random.default_rng(3)
    d_src = unit(rng.normal(size=(4, 8)))
    d_dst = np.vstack([d_src[0], d_src[1], d_src[2], -d_src[3], d_src[0] * 0.8 + unit(rng.normal(size=(1, 8)))[0]])
    return src, dst, d_src, unit(d_dst)


def test_pairs_are_near_the_prediction_mutual_and_similar() -> None:
    src, dst, d_src, d_dst = scene()
    none_s, none_d = np.zeros(4, bool), np.zeros(5, bool)
    got = guided_pairs(H, src, dst, d_src, d_dst, none_s, none_d, 2.5, 0.5)
    # 0 -> 0 (its decoy 4 is as near but less similar), 1 -> 1; 2 is 3 px off; 3's descriptor is opposite.
    assert sorted(zip(got.src_index.tolist(), got.dst_index.tolist(), strict=True)) == [(0, 0), (1, 1)]
    assert np.all(np.diff(got.similarity) <= 0) and np.all(got.similarity >= 0.5)
    wider = guided_pairs(H, src, dst, d_src, d_dst, none_s, none_d, 3.5, 0.5)
    assert (2, 2) in set(zip(wider.src_index.tolist(), wider.dst_index.tolist(), strict=True))


def test_keypoints_already_matched_are_not_candidates() -> None:
    src, dst, d_src, d_dst = scene()
    src_used = np.array([False, True, False, False])
    dst_used = np.array([True, False, False, False, False])
    got = guided_pairs(H, src, dst, d_src, d_dst, src_used, dst_used, 2.5, 0.0)
    # 1 is matched already; 0's partner is taken, so the decoy (still similar enough at 0) is 0's best.
    assert list(zip(got.src_index.tolist(), got.dst_index.tolist(), strict=True)) == [(0, 4)]
    assert len(guided_pairs(H, src, dst, d_src, d_dst, src_used, dst_used, 2.5, 0.95)) == 0


def test_bad_input_names_what_differs() -> None:
    src, dst, d_src, d_dst = scene()
    with pytest.raises(ValueError, match="recognition"):
        guided_pairs(H, src, dst, d_src[:3], d_dst, np.zeros(4, bool), np.zeros(5, bool), 2.5, 0.5)


@pytest.mark.parametrize("index", [2, 96])
def test_guided_matches_add_correct_final_matches_on_harsh_pairs(index: int) -> None:
    # GD-CX mixed (harsh light, blur, JPEG): the matcher leaves true partners unmatched; guided matching adds
    # correct final matches without moving the outline away from the true one.
    pair = make_pair("GD-CX", "mixed", index)
    without, err_without = locate_pair_with(pair, imssp={"guided": GuidedMatchSettings(enabled=False)})
    with_, err = locate_pair_with(pair)
    assert without.guided == 0 and with_.guided > 0
    m0, _ = score_pair(without, pair.homography, pair.recognition_outline, pair.truth, pair.geometry)
    m1, scored = score_pair(with_, pair.homography, pair.recognition_outline, pair.truth, pair.geometry)
    assert m1.tp_on_target > m0.tp_on_target, (m0, m1)
    assert m1.matches == m0.matches == with_.matches  # guided ones are not putative matches
    assert len(scored.scores) == m1.matches
    assert with_.src is not None and with_.dst is not None and with_.inlier_mask is not None
    k = with_.guided
    final_guided = with_.inlier_mask[-k:]
    extra_ok = correct_matches(pair.homography, with_.src[-k:], with_.dst[-k:], 3.0)[final_guided]
    assert extra_ok.mean() > 0.5, extra_ok
    assert m1.precision >= m0.precision - 0.02, (m0, m1)
    assert localized(*localization_errors(pair.geometry.grasp_from_polygon(with_.polygon, with_.axis), pair.truth))
    assert err <= err_without + 0.25, (with_.summary(), err, err_without)
    assert with_.summary()["guided"] == k


def test_a_match_taken_back_by_the_refit_does_not_share_a_keypoint_with_a_guided_one() -> None:
    # matches 0-2 the matcher's (2 rejected by the fit, then taken back by the refit), 3-4 guided; guided 3
    # uses match 2's recognition keypoint 7: the matcher's comes first, the guided one goes.
    pairs = np.array([[1, 1], [2, 2], [7, 3], [7, 9], [8, 8]])
    fit = HomographyFit(np.eye(3), np.ones(5, bool), None)
    kept = one_to_one(fit, pairs)
    assert kept.inlier_mask.tolist() == [True, True, True, False, True]
    assert one_to_one(kept, pairs) is kept


@pytest.mark.parametrize("radius", [0.7, 2.5, 6.0])
def test_the_cell_lookup_finds_exactly_the_pairs_within_the_radius(radius: float) -> None:
    rng = np.random.default_rng(int(radius * 10))
    points = rng.uniform(-20, 140, (300, 2))  # some beyond the candidates on every side
    candidates = rng.uniform(0, 120, (200, 2))
    rows, cols = _within(points, candidates, radius)
    d = np.linalg.norm(points[:, None] - candidates[None], axis=2)
    want = set(zip(*np.nonzero(d < radius), strict=True))
    assert set(zip(rows.tolist(), cols.tolist(), strict=True)) == want and len(rows) == len(want)
    assert len(want) > 0
