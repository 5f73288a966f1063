"""Calibration maths: boards rendered with a known camera and belt are recovered; bad inputs refused.

Tolerances (measured values in brackets, on the rendered 800x600 camera of calibration_scenes.py):
- intrinsics from 9 chessboard views: fx, fy within 0.3 % [0.01 %], cx, cy within 1.5 px [0.15 px],
  RMS < 0.15 px [0.05], the two camera models within 0.5 px over the area the views cover [0.25 px];
- belt homography from a board on the belt: belt positions within 0.5 mm over the whole image
  [0.08-0.1 mm], camera height within 3 mm [0.0];
- surveyed points (0.1 px noise): within 0.5 mm over the whole image [~0.2 mm].
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from calibration_scenes import (
    CAMERA_FROM_BELT,
    CHESSBOARD,
    CHESSBOARD_SQUARE_MM,
    H_TRUE,
    SIZE,
    D,
    K,
    belt_to_raw_px,
    board_on_belt,
    field_error_mm,
    render_board_on_belt,
    render_views,
    true_geometry,
)

from appliance.base.errors import CalibrationError
from calibration.belt_plane import belt_from_board, belt_from_points, read_points_csv, validate_correspondences
from calibration.boards import BoardSpec, parse_board_spec
from calibration.check import check_calibration
from calibration.encoder_scale import read_samples_csv, scale_from_samples, scale_from_two_counts
from calibration.intrinsics import calibrate_intrinsics
from calibration.model import Intrinsics, SortingCalibration, load_calibration

BELT_BOARD = BoardSpec.parse("charuco:14x10", 45.0, 33.0, "DICT_5X5_100")  # 630 x 450 mm on the belt
INTR = Intrinsics(K, D)


@pytest.fixture(scope="module")
def chessboard_views(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    board = BoardSpec.parse(CHESSBOARD, CHESSBOARD_SQUARE_MM)
    return [str(p) for p in render_views(board, tmp_path_factory.mktemp("chess"))]


def _covered_error_px(k: np.ndarray, d: np.ndarray, corners: np.ndarray) -> float:
    """Where the true and the fitted camera put the same rays, over the box the detected corners span."""
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    uu, vv = np.meshgrid(np.linspace(lo[0], hi[0], 20), np.linspace(lo[1], hi[1], 15))
    px = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    rays = cv2.undistortPoints(px, K, D, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    obj = np.concatenate([rays.reshape(-1, 2), np.ones((len(px), 1))], axis=1)
    a, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), K, D)
    b, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), k, d)
    return float(np.max(np.linalg.norm(a - b, axis=2)))


# --- intrinsics -------------------------------------------------------------------------------------------


def test_chessboard_intrinsics_round_trip(chessboard_views: list[str]) -> None:
    board = BoardSpec.parse(CHESSBOARD, CHESSBOARD_SQUARE_MM)
    res = calibrate_intrinsics(chessboard_views, board, progress=False)
    k = res.intrinsics.camera_matrix
    assert len(res.views) == len(chessboard_views) and not res.skipped
    assert res.rms_px < 0.15
    assert abs(k[0, 0] / K[0, 0] - 1) < 0.003 and abs(k[1, 1] / K[1, 1] - 1) < 0.003
    assert abs(k[0, 2] - K[0, 2]) < 1.5 and abs(k[1, 2] - K[1, 2]) < 1.5
    corners = np.concatenate([v.detection.image_points for v in res.views])
    assert _covered_error_px(k, res.intrinsics.dist_coeffs, corners) < 0.5
    assert res.refusal(1.0) is None
    # Per-view errors are the RMS of each view's residuals; together they give the overall RMS.
    n = np.array([len(v.detection.ids) for v in res.views])
    e = np.array([v.rms_px for v in res.views])
    assert np.sqrt(np.sum(n * e**2) / n.sum()) == pytest.approx(res.rms_px, rel=1e-3)


def test_rms_above_the_limit_is_refused(chessboard_views: list[str]) -> None:
    res = calibrate_intrinsics(chessboard_views, BoardSpec.parse(CHESSBOARD, CHESSBOARD_SQUARE_MM), progress=False)
    why = res.refusal(0.01)
    assert why is not None and "above the limit 0.01 px" in why and "worst views" in why


def test_too_few_views_are_refused(chessboard_views: list[str]) -> None:
    with pytest.raises(CalibrationError, match=r"only 3 of 3 views show the board chessboard:9x6 \(need at least 5\)"):
        calibrate_intrinsics(chessboard_views[:3], BoardSpec.parse(CHESSBOARD, CHESSBOARD_SQUARE_MM), progress=False)


def test_wrong_board_size_finds_no_view_and_lists_them(chessboard_views: list[str]) -> None:
    with pytest.raises(CalibrationError) as err:
        calibrate_intrinsics(chessboard_views[:2], BoardSpec.parse("chessboard:8x6", 40.0), min_views=2, progress=False)
    msg = str(err.value)
    assert "only 0 of 2 views" in msg and "view00.png: board not found" in msg and "inner corners" in msg


def test_images_of_different_sizes_are_refused(chessboard_views: list[str], tmp_path: Path) -> None:
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.imread(chessboard_views[0])[:400, :600])
    with pytest.raises(CalibrationError, match="differs from the first view's 800x600"):
        calibrate_intrinsics([chessboard_views[0], str(small)], BoardSpec.parse(CHESSBOARD, 40.0), progress=False)


@pytest.mark.parametrize(
    ("text", "match"),
    [("chess:9x6", "expected chessboard:COLSxROWS"), ("chessboard:2x6", "at least 3x3"), ("charuco:7x5", "marker")],
)
def test_bad_board_specs_are_refused(text: str, match: str) -> None:
    with pytest.raises(CalibrationError, match=match):
        BoardSpec.parse(text, 25.0)


def test_board_spec_counts() -> None:
    assert parse_board_spec("ChArUco:7x5") == ("charuco", 7, 5)
    assert BoardSpec.parse("charuco:7x5", 30, 22, "DICT_4X4_50").inner_size == (6, 4)
    with pytest.raises(CalibrationError, match="DICT_4X4_50 has 50 markers"):
        BoardSpec.parse("charuco:12x10", 30, 22, "DICT_4X4_50")
    with pytest.raises(CalibrationError, match="unknown ArUco dictionary"):
        BoardSpec.parse("charuco:7x5", 30, 22, "DICT_NOPE")


# --- belt -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("turn_deg", "travel_axis"), [(0, "cols"), (90, "reverse-rows"), (180, "reverse-cols"), (270, "rows")]
)
def test_charuco_on_the_belt_recovers_the_homography(turn_deg: int, travel_axis: str) -> None:
    """The board turned on the belt in each of the four ways; --travel-axis names the board axis along travel."""
    c, r = BELT_BOARD.inner_size
    half = np.array([(c - 1) * 45.0 / 2, (r - 1) * 45.0 / 2])
    t = np.radians(turn_deg)
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    origin = np.array([600.0, 0.0]) - rot @ half  # board centred under the camera
    img = render_board_on_belt(BELT_BOARD, board_on_belt(turn_deg, (origin[0], origin[1])), seed=turn_deg)
    res = belt_from_board(
        img,
        BELT_BOARD,
        INTR,
        intrinsics_size=SIZE,
        travel_axis=travel_axis,
        board_origin_mm=(float(origin[0]), float(origin[1])),
    )
    assert res.rms_mm < 0.2 and res.max_mm < 0.5
    assert field_error_mm(res.homography, INTR) < 0.5
    camera_centre = -CAMERA_FROM_BELT[:3, :3].T @ CAMERA_FROM_BELT[:3, 3]
    assert res.details["camera_height_mm"] == pytest.approx(-camera_centre[2], abs=3)  # 760 mm
    assert res.refusal(1.0) is None


def test_chessboard_on_the_belt_with_an_image_direction() -> None:
    """A chessboard's origin is the diagonal end corner nearer the image's top-left; `right` picks the axis."""
    board = BoardSpec.parse("chessboard:11x8", 45.0)
    b2b = board_on_belt(90.0, (790.0, -230.0))
    img = render_board_on_belt(board, b2b)
    ends = (np.array([[0.0, 0.0, 0.0, 1.0], [450.0, 315.0, 0.0, 1.0]]) @ b2b.T)[:, :2]
    origin = ends[int(np.argmin(belt_to_raw_px(ends).sum(axis=1)))]
    # The simulated camera is not turned: the belt moves to the image's right.
    res = belt_from_board(img, board, INTR, travel_axis="right", board_origin_mm=(origin[0], origin[1]))
    assert res.details["travel_axis"].startswith("reverse-rows")
    assert field_error_mm(res.homography, INTR) < 0.5


def test_without_intrinsics_the_lens_shows_in_the_residual() -> None:
    c, r = BELT_BOARD.inner_size
    img = render_board_on_belt(BELT_BOARD, board_on_belt(0, (600 - (c - 1) * 22.5, -(r - 1) * 22.5)))
    res = belt_from_board(img, BELT_BOARD, None)
    assert res.rms_mm > 1.0 and res.refusal(1.0) is not None
    assert any("no intrinsics" in w for w in res.warnings)


def test_board_not_found_on_the_belt_names_the_board() -> None:
    img = render_board_on_belt(BELT_BOARD, board_on_belt(0, (330.0, -180.0)))
    wrong = BoardSpec.parse("chessboard:9x7", 45.0)
    with pytest.raises(CalibrationError, match=r"belt.png: board chessboard:9x7 not found \(9x7 inner corners\)"):
        belt_from_board(img, wrong, INTR, source="belt.png")


def test_square_chessboard_has_no_axes_on_the_belt() -> None:
    with pytest.raises(CalibrationError, match="square chessboard"):
        belt_from_board(np.zeros((600, 800), np.uint8), BoardSpec.parse("chessboard:7x7", 40.0), INTR)


def test_intrinsics_of_another_image_size_are_refused() -> None:
    img = render_board_on_belt(BELT_BOARD, board_on_belt(0, (330.0, -180.0)))
    with pytest.raises(CalibrationError, match="calibrated at 1440x1080"):
        belt_from_board(img, BELT_BOARD, INTR, intrinsics_size=(1440, 1080), source="belt.png")


def _survey_grid() -> np.ndarray:
    # 12 belt points spread over the field of view, as a technician would mark them (rounded to 0.01 mm).
    uu, vv = np.meshgrid(np.linspace(40, SIZE[0] - 40, 4), np.linspace(40, SIZE[1] - 40, 3))
    mm = true_geometry().pixels_to_belt(np.stack([uu.ravel(), vv.ravel()], axis=1))
    return np.asarray(np.round(mm, 2))


def test_surveyed_points_round_trip(tmp_path: Path) -> None:
    mm = _survey_grid()
    px = belt_to_raw_px(mm) + np.random.default_rng(3).normal(0, 0.1, (len(mm), 2))
    csv = tmp_path / "points.csv"
    csv.write_text(
        "name,u,v,x_mm,y_mm\n"
        + "".join(
            f"p{i},{u:.3f},{v:.3f},{x:.2f},{y:.2f}\n" for i, ((u, v), (x, y)) in enumerate(zip(px, mm, strict=True))
        )
    )
    px2, mm2, labels = read_points_csv(csv)
    assert labels[0] == "line 2 (p0)"
    res = belt_from_points(px2, mm2, INTR, SIZE, labels=labels)
    assert res.rms_mm < 0.3
    assert field_error_mm(res.homography, INTR) < 0.5
    exact = belt_from_points(belt_to_raw_px(mm), mm, INTR, SIZE)
    assert np.allclose(exact.homography / exact.homography[2, 2], H_TRUE / H_TRUE[2, 2], rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize(
    ("mm", "match"),
    [
        ([[0, 0], [100, 0], [200, 0], [300, 0], [400, 0]], "the points are collinear in the image"),
        ([[0, 0], [100, 100], [200, 200], [300, 0]], r"three of the four points \(p1, p2, p3\) are collinear"),
        ([[0, 0], [100, 0], [0, 100]], "at least 4 points, got 3"),
        ([[0, 0], [100, 0], [0, 100], [100, 100], [0, 0.2]], "duplicate points: p1 and p5"),
    ],
)
def test_degenerate_point_sets_are_refused(mm: list[list[float]], match: str) -> None:
    belt = np.array(mm, float) + np.array([450.0, -100.0])
    # Collinear on the belt means collinear in the image too (a homography keeps lines); duplicates
    # on the belt are a typo in the survey, so they keep distinct (made-up) pixels here.
    px = belt_to_raw_px(belt) + np.arange(len(belt))[:, None] * (0.0 if "duplicate" not in match else 1.0)
    with pytest.raises(CalibrationError, match=match):
        belt_from_points(px, belt, INTR, SIZE, labels=[f"p{i + 1}" for i in range(len(belt))], source="pts.csv")


def test_collinear_in_the_image_only_is_refused() -> None:
    px = np.array([[100.0, 300], [200, 300], [300, 300], [400, 300]])
    mm = np.array([[0.0, 0], [100, 0], [0, 100], [100, 100]])
    with pytest.raises(CalibrationError, match="collinear in the image"):
        validate_correspondences(px, mm, ["a", "b", "c", "d"], "pts.csv")


def test_points_csv_errors_name_the_file_and_line(tmp_path: Path) -> None:
    bad = tmp_path / "p.csv"
    bad.write_text("u,v,x\n1,2,3\n")
    with pytest.raises(CalibrationError, match=r"p.csv: missing column\(s\) x_mm, y_mm"):
        read_points_csv(bad)
    bad.write_text("u,v,x_mm,y_mm\n1,2,3,4\n1,2,three,4\n")
    with pytest.raises(CalibrationError, match=r"p\.csv: line 3: not a number"):
        read_points_csv(bad)


# --- encoder ----------------------------------------------------------------------------------------------


def test_encoder_two_counts_across_the_wrap() -> None:
    s = scale_from_two_counts(2**32 - 10_000, 14_450, 2000.0)
    assert s.counts == 24_450 and s.counts_per_mm == pytest.approx(12.225)
    assert s.rms_residual_mm is None
    s24 = scale_from_two_counts(2**24 - 100, 1100, 100.0, bits=24)
    assert s24.counts_per_mm == pytest.approx(12.0)


@pytest.mark.parametrize(
    ("a", "b", "d", "match"),
    [
        (5000, 1000, 100.0, "went down by 4000"),
        (5000, 5000, 100.0, "did not change"),
        (0, 1000, 0.0, "must be > 0"),
        (2**32, 1000, 10.0, "not a raw 32-bit counter value"),
    ],
)
def test_encoder_two_counts_refusals(a: int, b: int, d: float, match: str) -> None:
    with pytest.raises(CalibrationError, match=match):
        scale_from_two_counts(a, b, d)


def test_encoder_least_squares_with_wrap_and_residual(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    pos = np.linspace(0.0, 3000.0, 13)
    true_cpm = 17.3
    noise_mm = rng.normal(0, 0.2, pos.size)
    counts = [int(np.rint(2**32 - 20_000 + (p + e) * true_cpm)) % 2**32 for p, e in zip(pos, noise_mm, strict=True)]
    assert counts[0] > counts[-1]  # the counter wrapped on the way
    f = tmp_path / "samples.csv"
    f.write_text("count,position_mm\n" + "".join(f"{c},{p}\n" for c, p in zip(counts, pos, strict=True)))
    c2, p2 = read_samples_csv(f)
    s = scale_from_samples(c2, p2)
    assert s.counts_per_mm == pytest.approx(true_cpm, rel=2e-3)
    assert s.rms_residual_mm is not None and 0.05 < s.rms_residual_mm < 0.4
    assert s.max_residual_mm is not None and s.max_residual_mm >= s.rms_residual_mm
    with pytest.raises(CalibrationError, match="counts decrease"):
        scale_from_samples(list(reversed(c2)), p2)
    with pytest.raises(CalibrationError, match="same position"):
        scale_from_samples(c2[:3], [5.0, 5.0, 5.0])


# --- check and files -------------------------------------------------------------------------------------


def test_check_reports_scale_and_field_of_view() -> None:
    cal = SortingCalibration(SIZE, H_TRUE, 12.5, 2350.0, INTR, recognition_mm_per_px=1.2, belt_rms_mm=0.1)
    s = check_calibration(cal)
    geo = true_geometry()
    centre = geo.pixels_to_belt(np.array([[(SIZE[0] - 1) / 2, (SIZE[1] - 1) / 2]]))[0]
    assert s.mm_per_px["centre"] == pytest.approx(geo.mm_per_px_at((centre[0], centre[1])))
    assert s.mm_per_px["centre"] == pytest.approx(760 / 698, rel=0.02)  # 760 mm away at f ~ 698 px
    # Barrel distortion: the raw image's corners see more belt per pixel than its centre.
    corner_scales = [s.mm_per_px[c] for c in ("top-left", "top-right", "bottom-right", "bottom-left")]
    assert min(corner_scales) > 1.2 * s.mm_per_px["centre"]
    corners = geo.pixels_to_belt(np.array([[0.0, 0.0], [799, 0], [799, 599], [0, 599]]))
    assert s.fov_along_mm == pytest.approx(np.ptp(corners[:, 0])) and s.fov_across_mm == pytest.approx(
        np.ptp(corners[:, 1])
    )
    assert 900 < s.fov_along_mm < 1200  # wider than 800 px x 1.09 mm/px: the lens squeezes the edges
    assert s.as_dict()["recognition_offset_counts"] == pytest.approx(2350 * 12.5)
    assert not s.warnings  # a slightly tilted camera: the ideal image's scale is nearly uniform


def test_check_refuses_a_horizon_in_the_image() -> None:
    h = np.array([[1.0, 0, 0], [0, 1.0, 0], [-0.01, 0, 1.0]])  # w = 0 at u = 100
    with pytest.raises(CalibrationError, match="horizon"):
        check_calibration(SortingCalibration(SIZE, h, 10.0, 0.0, source="bad.yaml"))


def test_the_appliance_refuses_an_intrinsics_fragment(tmp_path: Path) -> None:
    from calibration_scenes import write_intrinsics

    frag = write_intrinsics(tmp_path / "intrinsics.yaml")
    with pytest.raises(CalibrationError, match=r"intrinsics\.yaml: this is an intrinsics file, not a sorting calibr"):
        load_calibration(frag)
