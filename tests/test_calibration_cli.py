"""`gangue calibrate` as a technician runs it: real processes, real files, exit codes and messages.

The real-data test runs on Debian's opencv-doc chessboard views (left01..left14.jpg, 9x6 inner corners,
25 mm squares) against OpenCV's own result for them, left_intrinsics.yml (fx = fy = 535.92,
cx 342.28, cy 235.57, RMS 0.393 px, 13 views, fitted with fx = fy). Tolerances and what we measured:
- default (refinement window from the square size): fx, fy within 1 % [-0.52 %], cx, cy within 5 px
  [-0.1, -1.6 px], RMS < 0.6 px [0.18: the smaller window fits these views better than the sample's];
- with the OpenCV sample's 11 px window (--subpix-window 11): fx, fy within 0.2 % [+0.04 %], cx, cy
  within 1 px [+0.09, +0.02 px], RMS within 0.05 px of the reference [0.409 vs 0.393].
It skips when the data is missing outside CI and fails in CI, where `make test` installs opencv-doc.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from calibration_scenes import (
    CHARUCO,
    CHARUCO_MARKER_MM,
    CHARUCO_SQUARE_MM,
    CHESSBOARD,
    CHESSBOARD_SQUARE_MM,
    SIZE,
    K,
    belt_to_raw_px,
    board_on_belt,
    field_error_mm,
    projection_error_px,
    render_board_on_belt,
    render_views,
    require_opencv_data,
    write_intrinsics,
)

from calibration.boards import BoardSpec
from calibration.model import load_calibration

BELT_BOARD = ("charuco:14x10", "45", "33")  # spec, square mm, marker mm: 630 x 450 mm on the belt
BELT_ORIGIN = (330.0, -180.0)  # the board centred under the simulated camera
# The ChArUco board options of the intrinsics views.
CHARUCO_BOARD = ("--board", CHARUCO, "--square-mm", str(CHARUCO_SQUARE_MM), "--marker-mm", str(CHARUCO_MARKER_MM))


def gangue(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "appliance", *args], capture_output=True, text=True, timeout=120, cwd=cwd
    )


def charuco_intrinsics(views: Path, out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    """``gangue calibrate intrinsics`` on the rendered ChArUco views, writing ``out``."""
    return gangue(
        "calibrate", "intrinsics", "--images", str(views / "*.png"), *CHARUCO_BOARD, *extra, "--out", str(out)
    )


def _opencv_reference(path: Path) -> dict[str, float]:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    k = fs.getNode("camera_matrix").mat()
    out = {
        "fx": k[0, 0],
        "fy": k[1, 1],
        "cx": k[0, 2],
        "cy": k[1, 2],
        "rms": fs.getNode("avg_reprojection_error").real(),
        "views": fs.getNode("nframes").real(),
        "square": fs.getNode("square_size").real(),
    }
    fs.release()
    return out


# --- real data --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("window", "rel_f", "abs_c", "rms_check"),
    [("0", 0.01, 5.0, "below 0.6"), ("11", 0.002, 1.0, "within 0.05 of the reference")],
)
def test_intrinsics_on_opencv_doc_views_match_the_reference(
    tmp_path: Path, window: str, rel_f: float, abs_c: float, rms_check: str
) -> None:
    views, ref_file = require_opencv_data()
    ref = _opencv_reference(ref_file)
    assert ref["square"] == pytest.approx(0.025)  # metres: 25 mm squares, as NOTES.md says
    out = tmp_path / "intrinsics.yaml"
    # The reference was fitted with a fixed aspect ratio (flags 2 = CALIB_FIX_ASPECT_RATIO, fx = fy).
    run = gangue(
        "calibrate",
        "intrinsics",
        "--images",
        *map(str, views),
        "--board",
        "chessboard:9x6",
        "--square-mm",
        "25",
        "--fix-aspect-ratio",
        "--subpix-window",
        window,
        "--out",
        str(out),
        "--camera-serial",
        "opencv-left",
    )
    assert run.returncode == 0, run.stderr
    doc = yaml.safe_load(out.read_text())
    k = np.array(doc["intrinsics"]["camera_matrix"])
    meta = doc["metadata"]
    assert doc["kind"] == "intrinsics" and doc["image_size"] == [640, 480]
    assert meta["views"] == int(ref["views"]) == len(views) and meta["skipped"] == {}
    assert meta["camera_serial"] == "opencv-left" and meta["board"].startswith("chessboard:9x6")
    assert k[0, 0] == pytest.approx(ref["fx"], rel=rel_f)
    assert k[1, 1] == pytest.approx(ref["fy"], rel=rel_f)
    assert k[0, 2] == pytest.approx(ref["cx"], abs=abs_c)
    assert k[1, 2] == pytest.approx(ref["cy"], abs=abs_c)
    rms = doc["intrinsics"]["rms_px"]
    assert rms < 0.6 if rms_check == "below 0.6" else abs(rms - ref["rms"]) < 0.05
    assert (tmp_path / "intrinsics_report.png").is_file()
    assert "left01.jpg" in run.stdout and "RMS reprojection error" in run.stdout


# --- synthetic round trips through the CLI ----------------------------------------------------------------


@pytest.fixture(scope="module")
def charuco_views(tmp_path_factory: pytest.TempPathFactory) -> Path:
    board = BoardSpec.parse(CHARUCO, CHARUCO_SQUARE_MM, CHARUCO_MARKER_MM, "DICT_5X5_100")
    folder = tmp_path_factory.mktemp("charuco")
    render_views(board, folder)
    return folder


def test_charuco_intrinsics_round_trip(charuco_views: Path, tmp_path: Path) -> None:
    """ChArUco views rendered with a known camera; tolerances: fx, fy 0.3 % [0.1 %], cx, cy 1.5 px [0.6]."""
    out = tmp_path / "intr.yaml"
    plot = tmp_path / "intr_residuals.png"
    run = charuco_intrinsics(charuco_views, out, "--dict", "DICT_5X5_100", "--plot", str(plot))
    assert run.returncode == 0, run.stderr
    assert cv2.imread(str(plot)) is not None  # the residuals plotted (matplotlib), tests/test_plots.py
    doc = yaml.safe_load(out.read_text())
    k, d = np.array(doc["intrinsics"]["camera_matrix"]), np.array(doc["intrinsics"]["dist_coeffs"])
    assert doc["metadata"]["views"] == 9 and doc["intrinsics"]["rms_px"] < 0.15
    assert abs(k[0, 0] / K[0, 0] - 1) < 0.003 and abs(k[1, 1] / K[1, 1] - 1) < 0.003
    assert abs(k[0, 2] - K[0, 2]) < 1.5 and abs(k[1, 2] - K[1, 2]) < 1.5
    assert projection_error_px(k, d) < 2.5  # the whole image, its extrapolated corners included [1.7 px]
    assert (tmp_path / "intr_report.png").is_file()


def test_technician_workflow_end_to_end(charuco_views: Path, tmp_path: Path) -> None:
    """intrinsics -> encoder -> belt (new file) -> check -> encoder/set/belt updates; the appliance loads it."""
    intr = tmp_path / "intrinsics.yaml"
    sorting = tmp_path / "sorting.yaml"
    run = charuco_intrinsics(charuco_views, intr, "--camera-serial", "SIM-42", "--quiet")
    assert run.returncode == 0, run.stderr
    enc = gangue(
        "calibrate", "encoder", "--count-a", str(2**32 - 10_000), "--count-b", "14450", "--distance-mm", "2000"
    )
    assert enc.returncode == 0 and "12.225000 counts/mm" in enc.stdout

    image = tmp_path / "belt.png"
    cv2.imwrite(
        str(image),
        render_board_on_belt(BoardSpec.parse(BELT_BOARD[0], 45, 33, "DICT_5X5_100"), board_on_belt(0.0, BELT_ORIGIN)),
    )
    belt_args = [
        "calibrate",
        "belt",
        "--image",
        str(image),
        "--board",
        BELT_BOARD[0],
        "--square-mm",
        BELT_BOARD[1],
        "--marker-mm",
        BELT_BOARD[2],
        "--board-origin-mm",
        *map(str, BELT_ORIGIN),
        "--out",
        str(sorting),
    ]
    run = gangue(*belt_args, "--intrinsics", str(intr), "--counts-per-mm", "12.225", "--recognition-offset-mm", "2350")
    assert run.returncode == 0, run.stderr
    assert "residual: RMS" in run.stdout and (tmp_path / "sorting_belt_report.png").is_file()
    cal = load_calibration(sorting)  # exactly what the appliance does at start
    assert cal.counts_per_mm == 12.225 and cal.recognition_offset_mm == 2350
    assert cal.intrinsics is not None and cal.belt_rms_mm is not None and cal.belt_rms_mm < 0.2
    assert cal.metadata["camera_serial"] == "SIM-42" and cal.metadata["belt"]["travel_axis"] == "cols"
    # Estimated intrinsics (not the truth) + the board: the belt within 0.5 mm over the image less a 5 %
    # margin [0.27 mm]; in the outermost corners, which no calibration view reached, the lens model
    # extrapolates [1.7 mm]. (With the true intrinsics: 0.1 mm everywhere, tests/test_calibration.py.)
    assert field_error_mm(cal.homography, cal.intrinsics, margin=0.05) < 0.5
    assert field_error_mm(cal.homography, cal.intrinsics) < 3.0

    chk = gangue("calibrate", "check", "--calibration", str(sorting))
    assert chk.returncode == 0, chk.stderr
    for text in (
        "mm per pixel on the belt",
        "centre",
        "bottom-right",
        "field of view on the belt",
        "recognition -> sorting camera offset along the belt: 2350.0 mm (28729 counts)",
    ):
        assert text in chk.stdout
    summary = json.loads(gangue("calibrate", "check", "--calibration", str(sorting), "--json").stdout)
    assert summary["mm_per_px"]["centre"] == pytest.approx(760 / 698, rel=0.02)
    assert summary["fov_mm"]["along"] > 900

    # Updates keep the rest of the file: a new encoder scale, a new offset, a new belt pose.
    samples = tmp_path / "samples.csv"
    samples.write_text(
        "count,position_mm\n4294967000,0\n" + f"{(4294967000 + 12_500) % 2**32},1000\n"
        f"{(4294967000 + 25_010) % 2**32},2000\n"
    )
    run = gangue("calibrate", "encoder", "--samples", str(samples), "--out", str(sorting))
    assert run.returncode == 0, run.stderr
    assert "least squares" in run.stdout and "residual: RMS" in run.stdout
    assert load_calibration(sorting).counts_per_mm == pytest.approx(12.505)
    assert gangue("calibrate", "set", "--calibration", str(sorting), "--recognition-offset-mm", "2400").returncode == 0
    run = gangue(*belt_args)  # after the camera was knocked: no --intrinsics, no values; all kept
    assert run.returncode == 0, run.stderr
    assert "using the intrinsics of" in run.stdout
    cal2 = load_calibration(sorting)
    assert cal2.counts_per_mm == pytest.approx(12.505) and cal2.recognition_offset_mm == 2400
    assert cal2.metadata["created"] == cal.metadata["created"] and "updated" in cal2.metadata
    assert cal2.metadata["encoder"]["method"] == "least squares"


def test_surveyed_points_through_the_cli(tmp_path: Path) -> None:
    from calibration_scenes import true_geometry

    uu, vv = np.meshgrid(np.linspace(40, SIZE[0] - 40, 4), np.linspace(40, SIZE[1] - 40, 3))
    mm = np.round(true_geometry().pixels_to_belt(np.stack([uu.ravel(), vv.ravel()], axis=1)), 1)
    px = belt_to_raw_px(mm)
    pts = tmp_path / "points.csv"
    pts.write_text(
        "u,v,x_mm,y_mm\n" + "".join(f"{u:.2f},{v:.2f},{x},{y}\n" for (u, v), (x, y) in zip(px, mm, strict=True))
    )
    intr = write_intrinsics(tmp_path / "intr.yaml")
    out = tmp_path / "sorting.yaml"
    run = gangue(
        "calibrate",
        "belt",
        "--points",
        str(pts),
        "--intrinsics",
        str(intr),
        "--out",
        str(out),
        "--counts-per-mm",
        "10",
        "--recognition-offset-mm",
        "1800",
    )
    assert run.returncode == 0, run.stderr
    cal = load_calibration(out)
    assert cal.metadata["belt"]["method"] == "points" and cal.image_size == SIZE
    assert field_error_mm(cal.homography, cal.intrinsics) < 0.5


# --- refusals: exit status 2 and a message naming the problem ---------------------------------------------


def test_too_few_views_refused(tmp_path: Path, charuco_views: Path) -> None:
    views = sorted(charuco_views.glob("*.png"))[:3]
    run = gangue(
        "calibrate",
        "intrinsics",
        "--images",
        *map(str, views),
        "--board",
        CHARUCO,
        "--square-mm",
        "36",
        "--marker-mm",
        "27",
        "--out",
        str(tmp_path / "i.yaml"),
    )
    assert run.returncode == 2
    assert "gangue: error:" in run.stderr and "only 3 of 3 views show the board charuco:10x7" in run.stderr
    assert not (tmp_path / "i.yaml").exists()


def test_wrong_board_size_refused(tmp_path: Path) -> None:
    board = BoardSpec.parse(CHESSBOARD, CHESSBOARD_SQUARE_MM)
    views = render_views(board, tmp_path / "v", size=(640, 480))[:2]
    run = gangue(
        "calibrate",
        "intrinsics",
        "--images",
        *map(str, views),
        "--board",
        "chessboard:10x6",
        "--square-mm",
        "40",
        "--min-views",
        "2",
        "--out",
        str(tmp_path / "i.yaml"),
    )
    assert run.returncode == 2
    assert "only 0 of 2 views" in run.stderr and "view00.png: board not found" in run.stderr
    assert "a chessboard counts inner corners" in run.stderr


def test_rms_above_the_limit_refused_but_reported(tmp_path: Path, charuco_views: Path) -> None:
    out = tmp_path / "i.yaml"
    run = charuco_intrinsics(charuco_views, out, "--max-rms", "0.02")
    assert run.returncode == 2
    assert "above the limit 0.02 px" in run.stderr and f"nothing written to {out}" in run.stderr
    assert not out.exists() and (tmp_path / "i_report.png").is_file()


def test_belt_refusals(tmp_path: Path) -> None:
    image = tmp_path / "belt.png"
    cv2.imwrite(
        str(image),
        render_board_on_belt(BoardSpec.parse(BELT_BOARD[0], 45, 33, "DICT_5X5_100"), board_on_belt(0.0, BELT_ORIGIN)),
    )
    out = tmp_path / "sorting.yaml"
    intr = write_intrinsics(tmp_path / "intr.yaml")
    # A new file without the encoder scale and offset: refused before any work.
    run = gangue(
        "calibrate",
        "belt",
        "--image",
        str(image),
        "--board",
        "charuco:14x10",
        "--square-mm",
        "45",
        "--marker-mm",
        "33",
        "--out",
        str(out),
    )
    assert run.returncode == 2 and "--counts-per-mm" in run.stderr and "--recognition-offset-mm" in run.stderr
    values = ["--counts-per-mm", "10", "--recognition-offset-mm", "1000"]
    run = gangue(
        "calibrate",
        "belt",
        "--image",
        str(image),
        "--board",
        "chessboard:9x6",
        "--square-mm",
        "45",
        "--intrinsics",
        str(intr),
        "--out",
        str(out),
        *values,
    )
    assert run.returncode == 2 and f"{image}: board chessboard:9x6 not found" in run.stderr
    pts = tmp_path / "pts.csv"
    pts.write_text("u,v,x_mm,y_mm\n100,100,0,0\n200,200,100,100\n300,300,200,200\n400,400,300,300\n")
    run = gangue("calibrate", "belt", "--points", str(pts), "--image-size", "800x600", "--out", str(out), *values)
    assert run.returncode == 2 and f"{pts}: the points are collinear" in run.stderr
    pts.write_text("u,v,x_mm,y_mm\n100,100,0,0\n200,100,100,0\n100,200,0,100\n")
    run = gangue("calibrate", "belt", "--points", str(pts), "--image-size", "800x600", "--out", str(out), *values)
    assert run.returncode == 2 and "at least 4 points, got 3" in run.stderr
    assert not out.exists()


def test_encoder_refusals() -> None:
    run = gangue("calibrate", "encoder", "--count-a", "5000", "--count-b", "1000", "--distance-mm", "100")
    assert run.returncode == 2 and "went down by 4000" in run.stderr
    run = gangue("calibrate", "encoder", "--count-a", "5000")
    assert run.returncode == 2 and "--count-b and --distance-mm" in run.stderr


def test_check_refuses_an_invalid_file_naming_it(tmp_path: Path) -> None:
    bad = tmp_path / "sorting.yaml"
    bad.write_text(
        "version: 1\nimage_size: [800, 600]\nbelt: {homography: [[1,0,0],[0,1,0],[0,0,1]]}\n"
        "recognition: {offset_mm: 0}\n"
    )
    run = gangue("calibrate", "check", "--calibration", str(bad))
    assert run.returncode == 2 and f"{bad}: missing key encoder.counts_per_mm" in run.stderr
    run = gangue("calibrate", "check", "--calibration", str(tmp_path / "none.yaml"))
    assert run.returncode == 2 and "none.yaml: cannot read calibration" in run.stderr


def test_intrinsics_never_overwrite_a_sorting_calibration(tmp_path: Path, charuco_views: Path) -> None:
    sorting = tmp_path / "sorting.yaml"
    sorting.write_text("version: 1\nbelt: {}\n")
    run = charuco_intrinsics(charuco_views, sorting)
    assert run.returncode == 2 and "is a sorting calibration" in run.stderr
    assert sorting.read_text() == "version: 1\nbelt: {}\n"


def test_help_lists_the_calibrate_commands() -> None:
    run = gangue("calibrate", "--help")
    assert run.returncode == 0
    for sub in ("intrinsics", "belt", "encoder", "check", "set"):
        assert sub in run.stdout
