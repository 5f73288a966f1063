"""calibration.belt_geometry (pixels <-> belt mm, grasp pose) and calibration.model (the calibration file)."""

from __future__ import annotations

from dataclasses import astuple
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from appliance.base.errors import CalibrationError
from calibration.belt_geometry import RECT_AREA_TIE, BeltGeometry, rect_pose
from calibration.model import (
    Intrinsics,
    SortingCalibration,
    calibration_to_dict,
    load_calibration,
    save_calibration,
)

IMAGE_SIZE = (1440, 1080)
# Belt mm -> ideal sorting pixels: ~1.6 px/mm, a slight tilt and a little perspective.
BELT_TO_PIXELS = np.array([[1.6, 0.05, 720.0], [-0.03, 1.58, 540.0], [2e-5, -1.5e-5, 1.0]])
K = np.array([[1000.0, 0.0, 722.5], [0.0, 1000.0, 538.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])


def rectangle(centre: tuple[float, float], length: float, width: float, angle_deg: float) -> np.ndarray:
    t = np.deg2rad(angle_deg)
    u = np.array([np.cos(t), np.sin(t)])
    v = np.array([-np.sin(t), np.cos(t)])
    c = np.asarray(centre, dtype=np.float64)
    return np.array([c + a * length / 2 * u + b * width / 2 * v for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))])


def wrap_angle(a: float) -> float:
    """Into (-90, 90]: the convention of GraspPose.angle_deg."""
    a = (a + 90.0) % 180.0 - 90.0
    return 90.0 if a == -90.0 else a


def calibration(intrinsics: Intrinsics | None = None, **kw: Any) -> SortingCalibration:
    args: dict[str, Any] = {
        "image_size": IMAGE_SIZE,
        "homography": np.linalg.inv(BELT_TO_PIXELS),
        "counts_per_mm": 10.24,
        "recognition_offset_mm": 1500.0,
        "intrinsics": intrinsics,
        "belt_rms_mm": 0.31,
        "metadata": {"camera_serial": "SN-0042", "board": "charuco 12x9 30mm"},
    }
    args.update(kw)
    return SortingCalibration(**args)


def image_grid(nx: int = 25, ny: int = 19) -> np.ndarray:
    xs, ys = np.meshgrid(np.linspace(0, IMAGE_SIZE[0] - 1, nx), np.linspace(0, IMAGE_SIZE[1] - 1, ny))
    return np.stack([xs.ravel(), ys.ravel()], axis=1)


# -- rect_pose ---------------------------------------------------------------------------------


@pytest.mark.parametrize("angle", [0.0, 10.0, 30.0, 45.0, 60.0, 89.0, 90.0, 91.0, 135.0, 179.0, -30.0, -89.5, 270.0])
def test_rect_pose_recovers_a_rotated_rectangle(angle: float) -> None:
    pose = rect_pose(rectangle((100.0, 50.0), 40.0, 10.0, angle))
    assert pose.x_mm == pytest.approx(100.0, abs=1e-3)
    assert pose.y_mm == pytest.approx(50.0, abs=1e-3)
    assert pose.length_mm == pytest.approx(40.0, abs=1e-3)
    assert pose.width_mm == pytest.approx(10.0, abs=1e-3)
    assert -90.0 < pose.angle_deg <= 90.0
    assert pose.angle_deg == pytest.approx(wrap_angle(angle), abs=1e-3)


@pytest.mark.parametrize("angle", [0.0, 20.0, 70.0, 100.0, 160.0])
def test_rect_pose_length_is_never_below_width(angle: float) -> None:
    # The long side along the second edge: the pose must still report it as the length.
    pts = rectangle((0.0, 0.0), 12.0, 50.0, angle)
    pose = rect_pose(pts)
    assert pose.length_mm >= pose.width_mm
    assert pose.length_mm == pytest.approx(50.0, abs=1e-3)
    assert pose.angle_deg == pytest.approx(wrap_angle(angle + 90.0), abs=1e-3)


def test_rect_pose_of_a_polygon_is_its_minimum_area_rectangle() -> None:
    # An irregular outline inside a 60 x 20 box rotated by 35 degrees, touching all four sides.
    t = np.deg2rad(35.0)
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    local = np.array([[-30, 0], [-10, 10], [20, 10], [30, 2], [25, -10], [-20, -10]], dtype=np.float64)
    pose = rect_pose(local @ rot.T + np.array([500.0, 300.0]))
    assert pose.length_mm == pytest.approx(60.0, abs=1e-3)
    assert pose.width_mm == pytest.approx(20.0, abs=1e-3)
    assert pose.angle_deg == pytest.approx(35.0, abs=1e-3)
    assert pose.x_mm == pytest.approx(500.0, abs=1e-3)


def hexagon(radius: float, centre: tuple[float, float], jitter: float = 0.0, seed: int = 0) -> np.ndarray:
    """A regular hexagon with edges along 0, 60 and 120 deg: three bounding rectangles of exactly the same
    (minimum) area at those angles; ``jitter`` (units) moves each corner at random, so which is smallest is
    noise."""
    t = np.deg2rad(np.arange(6) * 60.0 + 30.0)
    pts = radius * np.stack([np.cos(t), np.sin(t)], axis=1) + np.array(centre)
    return pts + np.random.default_rng(seed).normal(scale=jitter, size=pts.shape)


@pytest.mark.parametrize("angle", [0.0, 10.0, 35.0, 60.0, 89.0, 135.0, -30.0])
@pytest.mark.parametrize("reference", [-80.0, -20.0, 0.0, 40.0, 75.0])
def test_a_reference_never_overrides_a_clear_minimum(angle: float, reference: float) -> None:
    pts = rectangle((100.0, 50.0), 40.0, 10.0, angle)
    assert astuple(rect_pose(pts, reference)) == pytest.approx(astuple(rect_pose(pts)), abs=1e-3)


@pytest.mark.parametrize("reference", [0.0, 60.0, 120.0])
@pytest.mark.parametrize("seed", range(4))
def test_among_near_ties_the_rectangle_follows_the_reference(reference: float, seed: int) -> None:
    pts = hexagon(50.0, (300.0, 200.0), jitter=0.05, seed=seed)
    pose = rect_pose(pts, reference + 3.0)  # a reference a few degrees off still picks its rectangle
    sides = (pose.angle_deg - reference + 45.0) % 90.0 - 45.0  # either side may be the long one
    assert abs(sides) < 1.0, pose
    assert pose.x_mm == pytest.approx(300.0, abs=0.5)
    assert pose.y_mm == pytest.approx(200.0, abs=0.5)
    assert pose.length_mm >= pose.width_mm
    # Every rectangle it may choose is within the tie of the minimum: here the three hexagon rectangles.
    smallest = rect_pose(pts)
    assert pose.length_mm * pose.width_mm <= smallest.length_mm * smallest.width_mm * (1.0 + RECT_AREA_TIE)


def test_without_a_reference_near_ties_follow_the_noise() -> None:
    # Why the reference exists: the plain minimum-area rectangle of the jittered hexagon changes direction
    # from one jitter to the next, by 60 deg, though the shape hardly changes.
    angles = {round(rect_pose(hexagon(50.0, (0.0, 0.0), jitter=0.05, seed=s)).angle_deg / 30.0) % 6 for s in range(12)}
    assert len(angles) > 1


def test_the_rectangle_turns_with_the_rock() -> None:
    # A rock with near-tied rectangles, turned by 37 deg and moved, with its reference turned alike: the pose
    # turns and moves with it (fitted afresh without the reference it may swap to another rectangle).
    pts = hexagon(50.0, (0.0, 0.0), jitter=0.05, seed=3)
    before = rect_pose(pts, 60.0)
    t = np.deg2rad(37.0)
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    after = rect_pose(pts @ rot.T + np.array([120.0, -40.0]), 97.0)
    assert after.angle_deg == pytest.approx(wrap_angle(before.angle_deg + 37.0), abs=1e-3)
    assert (after.x_mm, after.y_mm) == pytest.approx(tuple(rot @ [before.x_mm, before.y_mm] + [120.0, -40.0]), abs=1e-3)
    assert (after.length_mm, after.width_mm) == pytest.approx((before.length_mm, before.width_mm), abs=1e-3)


# -- BeltGeometry ------------------------------------------------------------------------------


def test_homography_forward_and_back() -> None:
    geo = BeltGeometry(calibration())
    px = image_grid()
    belt = geo.pixels_to_belt(px)
    assert belt.shape == px.shape
    np.testing.assert_allclose(geo.belt_to_pixels(belt), px, atol=1e-6)
    # Forward map agrees with the known belt -> pixel homography.
    known = np.array([[0.0, 0.0], [100.0, 0.0], [0.0, -200.0], [-250.5, 120.25]])
    h = np.hstack([known, np.ones((len(known), 1))]) @ BELT_TO_PIXELS.T
    pixels = h[:, :2] / h[:, 2:]
    np.testing.assert_allclose(geo.belt_to_pixels(known), pixels, atol=1e-9)
    np.testing.assert_allclose(geo.pixels_to_belt(pixels), known, atol=1e-9)
    np.testing.assert_allclose(geo.pixels_to_belt([720.0, 540.0]), [[0.0, 0.0]], atol=1e-9)


def test_without_intrinsics_undistort_and_distort_are_identities() -> None:
    geo = BeltGeometry(calibration())
    px = image_grid(5, 4)
    np.testing.assert_array_equal(geo.undistort(px), px)
    np.testing.assert_array_equal(geo.distort(px), px)


def test_distortion_round_trip_across_the_image() -> None:
    geo = BeltGeometry(calibration(Intrinsics(K, DIST, rms_px=0.2)))
    raw = image_grid()
    ideal = geo.undistort(raw)
    # Barrel distortion (k1 < 0): the ideal corners lie further out than the raw ones.
    assert np.linalg.norm(ideal[0] - K[:2, 2]) > np.linalg.norm(raw[0] - K[:2, 2]) + 50
    err = np.linalg.norm(geo.distort(ideal) - raw, axis=1)
    assert err.max() < 0.05, f"worst {err.max():.3f} px at {raw[err.argmax()]}"
    err = np.linalg.norm(geo.undistort(geo.distort(raw)) - raw, axis=1)
    assert err.max() < 0.05
    # The principal point does not move.
    np.testing.assert_allclose(geo.undistort(K[:2, 2]), [K[:2, 2]], atol=1e-9)
    # Belt -> raw pixels -> belt with the distortion in between.
    belt = geo.pixels_to_belt(raw)
    np.testing.assert_allclose(geo.belt_to_pixels(belt), raw, atol=0.05)


@pytest.mark.parametrize("with_distortion", [False, True])
@pytest.mark.parametrize(
    ("centre", "length", "width", "angle"),
    [((120.0, -35.0), 120.0, 60.0, 25.0), ((-200.0, 150.0), 180.0, 95.0, -70.0), ((0.0, 0.0), 90.0, 40.0, 90.0)],
)
def test_grasp_from_polygon_recovers_the_belt_rectangle(
    with_distortion: bool, centre: tuple[float, float], length: float, width: float, angle: float
) -> None:
    geo = BeltGeometry(calibration(Intrinsics(K, DIST) if with_distortion else None))
    pixels = geo.belt_to_pixels(rectangle(centre, length, width, angle))
    pose = geo.grasp_from_polygon(pixels)
    assert pose.x_mm == pytest.approx(centre[0], abs=0.1)
    assert pose.y_mm == pytest.approx(centre[1], abs=0.1)
    assert pose.length_mm == pytest.approx(length, abs=0.1)
    assert pose.width_mm == pytest.approx(width, abs=0.1)
    assert pose.angle_deg == pytest.approx(wrap_angle(angle), abs=0.1)


@pytest.mark.parametrize("with_distortion", [False, True])
def test_grasp_from_polygon_of_a_square(with_distortion: bool) -> None:
    geo = BeltGeometry(calibration(Intrinsics(K, DIST) if with_distortion else None))
    pixels = geo.belt_to_pixels(rectangle((310.0, -120.0), 80.0, 80.0, 25.0))
    # In pixels the square is not a square (perspective): fitting on the belt is what makes it one.
    in_pixels = rect_pose(pixels)
    assert abs(in_pixels.length_mm / in_pixels.width_mm - 1.0) > 0.002
    pose = geo.grasp_from_polygon(pixels)
    assert pose.x_mm == pytest.approx(310.0, abs=0.1)
    assert pose.y_mm == pytest.approx(-120.0, abs=0.1)
    assert pose.length_mm == pytest.approx(80.0, abs=0.1)
    assert pose.width_mm == pytest.approx(80.0, abs=0.1)
    # A square's long side is either edge: the angle is known modulo 90 degrees.
    assert (pose.angle_deg - 25.0 + 45.0) % 90.0 - 45.0 == pytest.approx(0.0, abs=0.1)


# -- calibration.model -------------------------------------------------------------------------


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    cal = calibration(Intrinsics(K, DIST, rms_px=0.21))
    path = tmp_path / "sorting.yaml"
    save_calibration(cal, path)
    assert [p.name for p in tmp_path.iterdir()] == ["sorting.yaml"]  # the temporary file is gone
    loaded = load_calibration(path)
    assert loaded.source == str(path)
    assert loaded.image_size == IMAGE_SIZE
    np.testing.assert_array_equal(loaded.homography, cal.homography)
    assert loaded.counts_per_mm == cal.counts_per_mm
    assert loaded.recognition_offset_mm == cal.recognition_offset_mm
    assert loaded.belt_rms_mm == cal.belt_rms_mm
    assert loaded.intrinsics is not None
    np.testing.assert_array_equal(loaded.intrinsics.camera_matrix, K)
    np.testing.assert_array_equal(loaded.intrinsics.dist_coeffs, DIST)
    assert loaded.intrinsics.rms_px == 0.21
    assert loaded.metadata["camera_serial"] == "SN-0042"
    assert "created" in loaded.metadata
    # The loaded calibration maps pixels the same way.
    px = image_grid(6, 5)
    np.testing.assert_allclose(BeltGeometry(loaded).pixels_to_belt(px), BeltGeometry(cal).pixels_to_belt(px))
    # Saving again over the file works (atomic replace) and keeps the first creation stamp.
    save_calibration(loaded, path)
    assert load_calibration(path).metadata["created"] == loaded.metadata["created"]


def test_round_trip_without_intrinsics(tmp_path: Path) -> None:
    path = tmp_path / "plain.yaml"
    save_calibration(calibration(belt_rms_mm=None), path)
    loaded = load_calibration(path)
    assert loaded.intrinsics is None
    assert loaded.belt_rms_mm is None


def good_dict() -> dict[str, Any]:
    return calibration_to_dict(calibration(Intrinsics(K, DIST)))


def write(tmp_path: Path, data: Any, name: str = "cal.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def mutate(change: str) -> dict[str, Any]:
    d = good_dict()
    if change == "no counts_per_mm":
        del d["encoder"]["counts_per_mm"]
    elif change == "no homography":
        del d["belt"]["homography"]
    elif change == "no recognition":
        del d["recognition"]
    elif change == "no image_size":
        del d["image_size"]
    elif change == "no camera_matrix":
        del d["intrinsics"]["camera_matrix"]
    elif change == "singular":
        d["belt"]["homography"] = [[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]]
    elif change == "wrong shape":
        d["belt"]["homography"] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    elif change == "not numeric":
        d["belt"]["homography"] = [["a", 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    elif change == "nan":
        d["belt"]["homography"][0][0] = float("nan")
    elif change == "zero counts_per_mm":
        d["encoder"]["counts_per_mm"] = 0
    elif change == "negative counts_per_mm":
        d["encoder"]["counts_per_mm"] = -3.5
    elif change == "text counts_per_mm":
        d["encoder"]["counts_per_mm"] = "ten"
    elif change == "version 2":
        d["version"] = 2
    elif change == "no version":
        del d["version"]
    elif change == "3 dist_coeffs":
        d["intrinsics"]["dist_coeffs"] = [-0.2, 0.05, 0.0]
    elif change == "6 dist_coeffs":
        d["intrinsics"]["dist_coeffs"] = [0.0] * 6
    elif change == "bad image_size":
        d["image_size"] = [1440]
    elif change == "zero image_size":
        d["image_size"] = [0, 1080]
    else:
        raise AssertionError(change)
    return d


INVALID = [
    ("no counts_per_mm", "missing key encoder.counts_per_mm"),
    ("no homography", "missing key belt.homography"),
    ("no recognition", "missing key recognition.offset_mm"),
    ("no image_size", "missing key image_size"),
    ("no camera_matrix", "missing key intrinsics.camera_matrix"),
    ("singular", "belt.homography is singular"),
    ("wrong shape", "belt.homography: expected shape (3, 3)"),
    ("not numeric", "belt.homography: not a numeric matrix"),
    ("nan", "belt.homography: contains non-finite values"),
    ("zero counts_per_mm", "encoder.counts_per_mm must be > 0, got 0.0"),
    ("negative counts_per_mm", "encoder.counts_per_mm must be > 0, got -3.5"),
    ("text counts_per_mm", "not a number"),
    ("version 2", "unsupported calibration version 2 (expected 1)"),
    ("no version", "unsupported calibration version None"),
    ("3 dist_coeffs", "intrinsics.dist_coeffs: 4, 5, 8, 12 or 14 values, got 3"),
    ("6 dist_coeffs", "got 6"),
    ("bad image_size", "image_size must be [width, height]"),
    ("zero image_size", "image_size must be positive"),
]


@pytest.mark.parametrize(("change", "words"), INVALID, ids=[c for c, _ in INVALID])
def test_invalid_calibration_names_the_file_and_the_problem(tmp_path: Path, change: str, words: str) -> None:
    path = write(tmp_path, mutate(change))
    with pytest.raises(CalibrationError) as info:
        load_calibration(path)
    assert info.value.file == str(path)
    assert str(info.value).startswith(f"{path}: ")
    assert words in info.value.message


@pytest.mark.parametrize(
    ("content", "words"),
    [
        (None, "cannot read calibration"),  # no file at all
        (b"version: 1\nbelt: {homography: [[1, 0\n", "not valid YAML"),
        (b"- 1\n- 2\n", "top level must be a mapping"),
        (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe\x81", "cannot read calibration"),  # not text at all
    ],
    ids=["missing", "bad-yaml", "not-mapping", "binary"],
)
def test_unreadable_calibration_file(tmp_path: Path, content: bytes | None, words: str) -> None:
    path = tmp_path / "sorting.yaml"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(CalibrationError) as info:
        load_calibration(path)
    assert info.value.file == str(path)
    assert words in info.value.message


def test_a_directory_is_not_a_calibration(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError) as info:
        load_calibration(tmp_path)
    assert info.value.file == str(tmp_path)
    assert "cannot read calibration" in info.value.message
