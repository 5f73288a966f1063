"""The benchmark's metric code on hand-built cases with known answers."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from appliance.locator import LocateResult
from calibration.belt_geometry import BeltGeometry, GraspPose, rect_pose
from calibration.model import SortingCalibration
from lab.bench.metrics import (
    PairMetrics,
    ScoredMatches,
    angle_difference_deg,
    available_correspondences,
    correct_matches,
    inside_polygon,
    localized,
    maximum_matching,
    percentile,
    pr_curve,
    reprojection_errors,
    score_pair,
    summarise,
)

SQUARE = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]])
OFFSET = np.array([50.0, 20.0])
SHIFT = np.array([[1.0, 0.0, 50.0], [0.0, 1.0, 20.0], [0.0, 0.0, 1.0]])  # recognition px -> sorting px


def _geometry(mm_per_px: float = 0.5) -> BeltGeometry:
    h = np.diag([mm_per_px, mm_per_px, 1.0])
    return BeltGeometry(
        SortingCalibration(image_size=(400, 300), homography=h, counts_per_mm=1.0, recognition_offset_mm=0)
    )


def _ten_matches() -> tuple[np.ndarray, np.ndarray]:
    """10 matches on the target: 7 land within 3 px of the truth (errors 0..2.9 px), 3 beyond (3.5, 6, 40 px)."""
    src = np.array([[5.0 + 10 * i, 50.0] for i in range(10)])
    errors = [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 2.9, 3.5, 6.0, 40.0]
    dst = src + OFFSET + np.array([[e, 0.0] for e in errors])
    return src, dst


def test_match_correctness_threshold() -> None:
    src, dst = _ten_matches()
    assert np.allclose(reprojection_errors(SHIFT, src, dst), [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 2.9, 3.5, 6.0, 40.0])
    assert correct_matches(SHIFT, src, dst).sum() == 7
    # Under a true rotation+scale the same rule holds: dst exactly on H(src) is correct, 3.01 px off is not.
    t = math.radians(30)
    h = np.array([[2 * math.cos(t), -2 * math.sin(t), 5.0], [2 * math.sin(t), 2 * math.cos(t), -3.0], [0, 0, 1]])
    on = (h[:2, :2] @ src.T).T + h[:2, 2]
    assert correct_matches(h, src, on).all()
    assert not correct_matches(h, src, on + np.array([3.01, 0.0])).any()
    with pytest.raises(ValueError):
        reprojection_errors(SHIFT, src, dst[:3])


def test_inside_polygon() -> None:
    pts = np.array([[50, 50], [150, 50], [-1, 50], [99.5, 0.5], [50, 101]])
    assert inside_polygon(pts, SQUARE).tolist() == [True, False, False, True, False]


def test_available_correspondences_by_hand() -> None:
    kp_src = np.array([[10.0, 10.0], [20.0, 20.0], [30.0, 30.0], [40.0, 40.0], [150.0, 50.0]])  # last: off target
    proj = kp_src + OFFSET
    kp_dst = np.array(
        [
            proj[0] + (1.0, 1.0),  # 1.41 px: available
            proj[1] + (0.0, 2.99),  # available
            proj[2] + (3.5, 0.0),  # 3.5 px: not
            [500.0, 500.0],  # nothing near the 4th
            proj[4],  # a partner, but the source is off the target
        ]
    )
    assert available_correspondences(SHIFT, kp_src, kp_dst, SQUARE) == 2
    assert available_correspondences(SHIFT, kp_src, np.zeros((0, 2)), SQUARE) == 0
    # One-to-one: two recognition keypoints near one sorting keypoint are one correspondence, not two.
    crowded = np.array([[10.0, 10.0], [11.0, 10.0], [12.0, 10.0]])
    assert available_correspondences(SHIFT, crowded, proj[:1] + np.array([1.0, 0.0]), SQUARE) == 1
    # ... and a keypoint with two partners gives way to one with only one of them (an augmenting path).
    two = np.array([[10.0, 10.0], [13.0, 10.0]])
    partners = proj[:1] + np.array([[2.0, 0.0], [-2.0, 0.0]])  # near the first: both; near the second: one
    assert available_correspondences(SHIFT, two, partners, SQUARE) == 2


def test_maximum_matching_against_brute_force() -> None:
    rng = np.random.default_rng(4)
    for _ in range(200):
        n_left, n_right = rng.integers(1, 7, 2)
        partners = [
            sorted(rng.choice(n_right, rng.integers(0, n_right + 1), replace=False).tolist()) for _ in range(n_left)
        ]
        best = 0
        for choice in itertools.product(*[[-1, *p] for p in partners]):  # every assignment, -1: unmatched
            used = [c for c in choice if c >= 0]
            if len(used) == len(set(used)):
                best = max(best, len(used))
        assert maximum_matching(partners) == best, partners


def _result(src: np.ndarray, dst: np.ndarray, inliers: np.ndarray, found: bool = True, **kw: object) -> LocateResult:
    polygon = SQUARE @ np.eye(2) + OFFSET if found else None
    return LocateResult(
        found=found,
        reason=None if found else "few_inliers",
        homography=SHIFT if found else None,
        polygon=polygon,
        rect=rect_pose(polygon) if polygon is not None else None,
        matches=len(src),
        inliers=int(inliers.sum()),
        keypoints=(len(src), len(dst)),
        timings_ms={"total": 12.5},
        src=src,
        dst=dst,
        inlier_mask=inliers,
        scores=np.linspace(1.0, 0.1, len(src)),
        **kw,  # type: ignore[arg-type]
    )


def test_precision_recall_of_one_pair() -> None:
    src, dst = _ten_matches()
    truth = rect_pose((SQUARE + OFFSET) * 0.5)  # belt mm at 0.5 mm/px
    everything = np.ones(10, dtype=bool)
    # N_P by hand: the 10 matched keypoints, 2 more on the target with a partner, 1 on it without.
    extra_src = np.array([[20.0, 80.0], [60.0, 80.0], [80.0, 80.0]])
    extra_dst = np.array([[70.0, 100.0], [110.5, 100.0], [300.0, 300.0]])
    all_src = np.vstack([src, extra_src])
    all_dst = np.vstack([dst, extra_dst])
    m, scored = score_pair(
        _result(src, dst, everything, all_src=all_src, all_dst=all_dst), SHIFT, SQUARE, truth, _geometry()
    )
    assert (m.final, m.tp, m.matches) == (10, 7, 10)
    assert m.precision == pytest.approx(0.7)
    assert m.n_p == 7 + 2  # the 7 correct matched keypoints and 2 extra; not the 3 wrong ones nor the lonely one
    assert m.recall == pytest.approx(7 / 9)
    assert m.precision_putative == pytest.approx(0.7)
    assert m.centre_error_mm == pytest.approx(0.0, abs=1e-6) and m.angle_error_deg == pytest.approx(0.0, abs=1e-6)
    assert m.success and m.time_ms == 12.5
    assert scored.correct.sum() == 7 and scored.n_p == 9
    # Final matches only: the robust fit kept 8 of which 6 correct.
    keep = np.array([True] * 6 + [False] + [True, False, False])
    m2, _ = score_pair(_result(src, dst, keep, all_src=all_src, all_dst=all_dst), SHIFT, SQUARE, truth, _geometry())
    assert (m2.final, m2.tp) == (7, 6) and m2.precision == pytest.approx(6 / 7) and m2.recall == pytest.approx(6 / 9)
    assert m2.precision_putative == pytest.approx(0.7)  # putative matches are all 10 either way
    # Not found: no final matches, P = R = 0, no error, no success.
    m3, _ = score_pair(
        _result(src, dst, everything, found=False, all_src=all_src, all_dst=all_dst), SHIFT, SQUARE, truth, _geometry()
    )
    assert (m3.final, m3.precision, m3.recall, m3.success, m3.centre_error_mm) == (0, 0.0, 0.0, False, None)
    # Matches off the target count for precision when consistent, but not for recall.
    off_src = np.array([[150.0, 50.0]])
    m4, _ = score_pair(
        _result(off_src, off_src + OFFSET, np.ones(1, bool), all_src=off_src, all_dst=off_src + OFFSET),
        SHIFT,
        SQUARE,
        truth,
        _geometry(),
    )
    assert m4.precision == 1.0 and m4.tp_on_target == 0 and m4.recall is None  # N_P = 0: undefined


def test_localization_thresholds_and_angle_wrap() -> None:
    assert angle_difference_deg(89.0, -89.0) == pytest.approx(2.0)
    assert angle_difference_deg(0.0, 180.0) == pytest.approx(0.0)
    assert angle_difference_deg(10.0, -170.0) == pytest.approx(0.0)
    assert angle_difference_deg(45.0, -45.0) == pytest.approx(90.0)
    assert angle_difference_deg(-90.0, 90.0) == pytest.approx(0.0)
    assert localized(4.99, 1.99) and localized(5.0, 2.0)
    assert not localized(5.01, 0.0) and not localized(0.0, 2.01) and not localized(None, None)
    truth = GraspPose(10.0, 20.0, 89.5, 100.0, 50.0)
    geometry = _geometry(1.0)
    src, dst = _ten_matches()
    # The located outline 3 mm off and turned by 1 deg across the +-90 deg wrap: a success.
    box = np.array([[-50.0, -25.0], [50.0, -25.0], [50.0, 25.0], [-50.0, 25.0]])
    rot = np.array(
        [
            [math.cos(math.radians(90.5)), -math.sin(math.radians(90.5))],
            [math.sin(math.radians(90.5)), math.cos(math.radians(90.5))],
        ]
    )
    poly = box @ rot.T + (13.0, 20.0)
    res = LocateResult(
        True, None, SHIFT, poly, rect_pose(poly), 10, 10, (10, 10), {"total": 1.0}, src, dst, np.ones(10, bool)
    )
    m, _ = score_pair(res, SHIFT, SQUARE, truth, geometry)
    assert m.centre_error_mm == pytest.approx(3.0, abs=1e-3) and m.angle_error_deg == pytest.approx(1.0, abs=1e-3)
    assert m.success


def test_percentiles() -> None:
    assert percentile([1, 2, 3, 4], 50) == pytest.approx(2.5)
    assert percentile(list(range(1, 101)), 95) == pytest.approx(95.05)
    assert percentile(list(range(1, 101)), 99) == pytest.approx(99.01)
    assert percentile([7.0], 99) == 7.0
    assert percentile([], 50) is None


def test_pr_curve_points_by_hand() -> None:
    a = ScoredMatches(
        scores=np.array([0.9, 0.7], np.float32),
        correct=np.array([True, True]),
        correct_on_target=np.array([True, True]),
        n_p=2,
    )
    b = ScoredMatches(
        scores=np.array([0.8, 0.6], np.float32),
        correct=np.array([False, True]),
        correct_on_target=np.array([False, False]),
        n_p=2,
    )
    c = pr_curve([a, b])
    # Ranked: 0.9 (ok, on target), 0.8 (wrong), 0.7 (ok, on target), 0.6 (ok, off target); N_P = 4.
    assert c.thresholds == pytest.approx((0.9, 0.8, 0.7, 0.6))
    assert c.precision == pytest.approx((1.0, 0.5, 2 / 3, 0.75))
    assert c.recall == pytest.approx((0.25, 0.25, 0.5, 0.5))
    assert c.ap == pytest.approx(0.25 * 1.0 + 0.25 * 2 / 3)
    # Ties enter together: one point for equal scores.
    tie = ScoredMatches(
        np.array([0.5, 0.5, 0.4], np.float32), np.array([True, False, True]), np.array([True, False, True]), 3
    )
    t = pr_curve([tie])
    assert t.thresholds == pytest.approx((0.5, 0.4)) and t.precision == pytest.approx((0.5, 2 / 3))
    assert pr_curve([]).ap is None
    assert len(pr_curve([a, b], max_points=2).recall) == 2


def test_summary_means_over_pairs() -> None:
    def pm(found: bool, final: int, tp: int, n_p: int | None, err: float | None, ms: float) -> PairMetrics:
        return PairMetrics(found, None, final + 2, final, tp, tp, tp, n_p, err, None if err is None else 0.5, ms)

    metrics = [
        pm(True, 10, 9, 10, 1.0, 10.0),
        pm(True, 4, 4, 8, 7.0, 20.0),
        pm(False, 0, 0, 5, None, 30.0),
        pm(True, 5, 5, 0, 2.0, 40.0),
    ]
    s = summarise(metrics)
    assert s.pairs == 4
    assert s.precision == pytest.approx((0.9 + 1.0 + 0.0 + 1.0) / 4)  # the miss counts 0
    assert s.recall == pytest.approx((0.9 + 0.5 + 0.0) / 3)  # N_P = 0 has no recall
    assert s.found_rate == pytest.approx(0.75)
    assert s.success_rate == pytest.approx(0.5)  # 7 mm is no success
    assert s.centre_median_mm == pytest.approx(2.0)  # over the pairs with an output
    assert s.time_p50_ms == pytest.approx(25.0) and s.time_mean_ms == pytest.approx(25.0)
