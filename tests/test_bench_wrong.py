"""Wrong grasps and false finds: found but off, and found where the target is absent, per level and overall."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.locator import LocateResult
from calibration.belt_geometry import BeltGeometry, rect_pose
from calibration.model import SortingCalibration
from lab.bench import report
from lab.bench.methods import Method
from lab.bench.metrics import PairMetrics, ScoredMatches, score_pair, summarise
from lab.bench.runner import BenchRun, PairRecord

SQUARE = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]])
SHIFT = np.array([[1.0, 0.0, 50.0], [0.0, 1.0, 20.0], [0.0, 0.0, 1.0]])
OFFSET = np.array([50.0, 20.0])


def pm(found: bool, err_mm: float | None, angle_deg: float | None, absent: bool = False) -> PairMetrics:
    """A pair's metrics by hand: 10 final matches of which 8 correct when found, N_P 10."""
    final, tp = (10, 8) if found else (0, 0)
    return PairMetrics(found, None, 12, final, tp, tp, tp, 10, err_mm, angle_deg, 20.0, absent=absent)


def test_wrong_counts_only_found_pairs_off_the_grasp() -> None:
    metrics = [
        pm(True, 1.0, 0.5),  # localized
        pm(True, 4.9, 1.9),  # localized, just
        pm(True, 5.2, 0.1),  # wrong: centre
        pm(True, 0.3, 2.5),  # wrong: angle
        pm(False, None, None),  # a miss: not wrong
    ]
    assert [m.wrong for m in metrics] == [False, False, True, True, False]
    s = summarise(metrics)
    assert s.found_rate == pytest.approx(4 / 5) and s.success_rate == pytest.approx(2 / 5)
    assert s.wrong_rate == pytest.approx(2 / 5)
    assert s.found_rate == pytest.approx(s.success_rate + s.wrong_rate)  # type: ignore[operator]
    assert s.false_find_rate is None and s.absent_pairs == 0  # no absent-target pair here


def test_false_finds_count_absent_pairs_apart() -> None:
    present = [pm(True, 1.0, 0.5), pm(False, None, None)]
    absent = [pm(True, 0.0, 0.0, absent=True), pm(False, None, None, absent=True), pm(False, None, None, absent=True)]
    assert [m.false_find for m in absent] == [True, False, False]
    assert not any(m.success or m.wrong for m in absent)  # a find of an absent rock is neither
    s = summarise(present + absent)
    assert s.pairs == 5 and s.absent_pairs == 3
    assert s.false_find_rate == pytest.approx(1 / 3)
    # Found, success, wrong, P and R are over the two pairs that hold their target.
    assert s.found_rate == pytest.approx(0.5) and s.success_rate == pytest.approx(0.5) and s.wrong_rate == 0.0
    assert s.precision == pytest.approx((0.8 + 0.0) / 2) and s.recall == pytest.approx((0.8 + 0.0) / 2)
    only_absent = summarise(absent)
    assert only_absent.found_rate is None and only_absent.wrong_rate is None and only_absent.precision is None
    assert only_absent.time_p50_ms == 20.0  # the time to refuse is still measured


def _located(found: bool) -> LocateResult:
    src = np.array([[10.0 + 8 * i, 50.0] for i in range(10)])
    polygon = SQUARE + OFFSET
    return LocateResult(
        found=found,
        reason=None if found else "few_inliers",
        homography=SHIFT,
        polygon=polygon if found else None,
        rect=rect_pose(polygon) if found else None,
        matches=10,
        inliers=10,
        keypoints=(10, 10),
        timings_ms={"total": 9.0},
        src=src,
        dst=src + OFFSET,  # exactly where the (would-be) homography puts them
        inlier_mask=np.ones(10, bool),
        scores=np.linspace(1.0, 0.1, 10),
        all_src=src,
        all_dst=src + OFFSET,
    )


def test_an_absent_target_has_no_correct_match() -> None:
    geometry = BeltGeometry(
        SortingCalibration(
            image_size=(400, 300), homography=np.diag([0.5, 0.5, 1.0]), counts_per_mm=1.0, recognition_offset_mm=0
        )
    )
    truth = rect_pose((SQUARE + OFFSET) * 0.5)
    there, _ = score_pair(_located(True), SHIFT, SQUARE, truth, geometry)
    assert there.success and there.tp == 10 and there.n_p == 10 and not there.absent
    gone, scored = score_pair(_located(True), SHIFT, SQUARE, truth, geometry, absent=True)
    assert gone.absent and gone.false_find and not gone.success and not gone.wrong
    assert gone.tp == 0 and gone.tp_putative == 0 and gone.n_p == 0 and not scored.correct.any()
    refused, _ = score_pair(_located(False), SHIFT, SQUARE, truth, geometry, absent=True)
    assert not refused.false_find


def _record(level: str, metrics: PairMetrics, index: int) -> PairRecord:
    n = metrics.final
    scored = ScoredMatches(np.ones(n, np.float32), np.ones(n, bool), np.ones(n, bool), 0 if metrics.absent else 10)
    return PairRecord("m", "GD-LA", level, index, metrics, scored, 5.0)


def test_level_table_and_json_carry_wrong_and_false_finds() -> None:
    records = [
        _record("near", pm(True, 1.0, 0.5), 0),
        _record("near", pm(True, 9.0, 0.5), 1),
        _record("touching", pm(True, 1.0, 0.5), 0),
        _record("touching", pm(False, None, None), 1),
        _record("absent", pm(True, 0.0, 0.0, absent=True), 0),
        _record("absent", pm(False, None, None, absent=True), 1),
    ]
    run = BenchRun([Method("m", "imssp", "hand-made")], ["GD-LA"], 2, 0, records=records)
    text = report.format_report(run)
    assert "| wrong % | false finds |" in text
    table = [line.split("|") for line in text.splitlines() if line.startswith("| ")]
    rows = {cells[1].strip(): [c.strip() for c in cells[2:-1]] for cells in table}
    header = list(report.LEVEL_HEADER[1:])
    near, touching, absent = (dict(zip(header, rows[lv], strict=True)) for lv in ("near", "touching", "absent"))
    assert (near["found %"], near["success %"], near["wrong %"], near["false finds"]) == ("100.0", "50.0", "50.0", "-")
    assert (touching["found %"], touching["wrong %"]) == ("50.0", "0.0")
    assert (absent["found %"], absent["wrong %"], absent["false finds"], absent["P %"]) == ("-", "-", "1/2", "-")
    doc = report.to_json(run, {})
    by_level = {row["level"]: row for row in doc["levels"]}
    assert by_level["near"]["wrong_rate"] == pytest.approx(0.5)
    assert by_level["absent"]["false_find_rate"] == pytest.approx(0.5) and by_level["absent"]["absent_pairs"] == 2
    (total,) = doc["summary"]
    assert total["wrong_rate"] == pytest.approx(1 / 4) and total["false_find_rate"] == pytest.approx(1 / 2)
    assert total["found_rate"] == pytest.approx(3 / 4)  # over the four pairs that hold their target
