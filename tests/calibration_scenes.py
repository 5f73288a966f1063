"""Known cameras, poses and belts for the calibration tests (rendered by simulator/calibration_targets.py)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from calibration.belt_geometry import BeltGeometry
from calibration.boards import BoardSpec
from calibration.model import Intrinsics, SortingCalibration
from simulator.calibration_targets import (
    belt_homography,
    camera_above_belt,
    look_at_board,
    pose_matrix,
    print_board,
    render_board,
)

# A sorting-camera-like lens: strong barrel distortion, principal point off centre, fx != fy.
SIZE = (800, 600)
K = np.array([[700.0, 0.0, 408.0], [0.0, 696.0, 296.0], [0.0, 0.0, 1.0]])
D = np.array([-0.26, 0.085, 0.0007, -0.0005, -0.012])

# (rvec, distance mm, shift mm): tilted both ways, turned, reaching into the image corners (where the
# distortion is largest and a calibration without views there extrapolates).
VIEW_POSES: list[tuple[tuple[float, float, float], float, tuple[float, float]]] = [
    ((0.35, 0.25, 0.05), 880, (-241, -154)),
    ((-0.4, 0.1, 0.1), 880, (221, -154)),
    ((0.1, -0.45, -0.1), 880, (-241, 164)),
    ((0.45, 0.4, 0.3), 900, (226, 160)),
    ((-0.25, -0.35, 1.5), 800, (-9, 5)),
    ((0.0, 0.55, 0.0), 880, (-10, -162)),
    ((0.5, 0.0, -0.2), 880, (-251, 5)),
    ((-0.45, -0.4, 0.6), 880, (231, 5)),
    ((0.2, -0.2, -0.4), 880, (-10, 164)),
]
# The boards those poses are made for: ~45 % of the image wide at 880 mm.
CHESSBOARD = "chessboard:9x6"
CHESSBOARD_SQUARE_MM = 40.0
CHARUCO = "charuco:10x7"
CHARUCO_SQUARE_MM, CHARUCO_MARKER_MM = 36.0, 27.0

OPENCV_DATA = Path("/usr/share/doc/opencv-doc/examples/data")


def render_views(
    board: BoardSpec,
    out_dir: Path,
    poses: list[tuple[tuple[float, float, float], float, tuple[float, float]]] = VIEW_POSES,
    size: tuple[int, int] = SIZE,
    px_per_square: int = 40,
) -> list[Path]:
    printed = print_board(board, px_per_square)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, (rvec, dist, shift) in enumerate(poses):
        img = render_board(printed, K, D, look_at_board(board, rvec, dist, shift), size, seed=i)
        path = out_dir / f"view{i:02d}.png"
        cv2.imwrite(str(path), img)
        paths.append(path)
    return paths


def projection_error_px(
    k_est: np.ndarray, d_est: np.ndarray, k: np.ndarray = K, d: np.ndarray = D, size: tuple[int, int] = SIZE
) -> float:
    """Largest difference, over rays filling the image, between where two camera models put them (px).

    Distortion coefficients trade off against each other (k2 vs k3); what matters is the mapping."""
    w, h = size
    uu, vv = np.meshgrid(np.linspace(0, w - 1, 25), np.linspace(0, h - 1, 19))
    px = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    rays = cv2.undistortPoints(px, k, d, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    obj = np.concatenate([rays.reshape(-1, 2), np.ones((len(px), 1))], axis=1)
    a, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), k, d)
    b, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), k_est, d_est)
    return float(np.max(np.linalg.norm(a.reshape(-1, 2) - b.reshape(-1, 2), axis=1)))


def write_intrinsics(path: Path, k: np.ndarray = K, d: np.ndarray = D, size: tuple[int, int] = SIZE) -> Path:
    """An intrinsics fragment as `gangue calibrate intrinsics` writes it (here: the true camera)."""
    path.write_text(
        yaml.safe_dump(
            {
                "version": 1,
                "kind": "intrinsics",
                "metadata": {"camera_serial": "SIM-1", "board": "truth"},
                "image_size": list(size),
                "intrinsics": {"camera_matrix": k.tolist(), "dist_coeffs": d.tolist(), "rms_px": 0.0},
            },
            sort_keys=False,
        )
    )
    return path


# The belt: camera 760 mm above belt point (600, 0), slightly tilted and turned.
BELT_CENTRE = (600.0, 0.0)
CAMERA_FROM_BELT = camera_above_belt(BELT_CENTRE, 760.0, (0.04, -0.06, 0.03))
H_TRUE = belt_homography(K, CAMERA_FROM_BELT)


def true_geometry() -> BeltGeometry:
    return BeltGeometry(SortingCalibration(SIZE, H_TRUE, 1.0, 0.0, Intrinsics(K, D)))


def belt_to_raw_px(belt_mm: np.ndarray) -> np.ndarray:
    return true_geometry().belt_to_pixels(np.asarray(belt_mm, np.float64))


def render_board_on_belt(board: BoardSpec, board_to_belt: np.ndarray, seed: int = 0) -> np.ndarray:
    """The board lying face up on the belt; ``board_to_belt`` is 4x4 (board frame -> belt frame, mm)."""
    return render_board(print_board(board, 40), K, D, CAMERA_FROM_BELT @ board_to_belt, SIZE, seed=seed)


def board_on_belt(rotation_deg: float, origin_mm: tuple[float, float]) -> np.ndarray:
    """board -> belt: turned about the belt normal by ``rotation_deg`` (x towards y), origin at ``origin_mm``."""
    return pose_matrix(np.array([0.0, 0.0, np.radians(rotation_deg)]), np.array([origin_mm[0], origin_mm[1], 0.0]))


def field_error_mm(cal_h: np.ndarray, intr: Intrinsics | None, margin: float = 0.0) -> float:
    """Largest belt-position error over a grid filling the image (less ``margin`` of it on each side),
    against the true belt."""
    w, h = SIZE
    mu, mv = margin * (w - 1), margin * (h - 1)
    uu, vv = np.meshgrid(np.linspace(mu, w - 1 - mu, 33), np.linspace(mv, h - 1 - mv, 25))
    px = np.stack([uu.ravel(), vv.ravel()], axis=1)
    est = BeltGeometry(SortingCalibration(SIZE, cal_h, 1.0, 0.0, intr)).pixels_to_belt(px)
    return float(np.max(np.linalg.norm(est - true_geometry().pixels_to_belt(px), axis=1)))


def opencv_left_views() -> tuple[list[Path], Path] | None:
    """opencv-doc's left01..left14 views and left_intrinsics.yml, plain or gzipped; None if absent."""
    import gzip
    import tempfile

    if not OPENCV_DATA.is_dir():
        return None
    tmp = Path(tempfile.mkdtemp(prefix="opencv-doc-"))

    def plain(name: str) -> Path | None:
        p = OPENCV_DATA / name
        if p.is_file():
            return p
        gz = OPENCV_DATA / f"{name}.gz"
        if gz.is_file():
            out = tmp / name
            out.write_bytes(gzip.decompress(gz.read_bytes()))
            return out
        return None

    views = [p for i in range(1, 15) if (p := plain(f"left{i:02d}.jpg")) is not None]
    ref = plain("left_intrinsics.yml")
    if len(views) < 5 or ref is None:
        return None
    return views, ref


def require_opencv_data() -> tuple[list[Path], Path]:
    """The real data; skips when absent outside CI, fails in CI (where `make test` installs opencv-doc)."""
    found = opencv_left_views()
    if found is not None:
        return found
    why = f"opencv-doc's left01..left14.jpg / left_intrinsics.yml not found under {OPENCV_DATA}"
    if os.environ.get("CI"):
        pytest.fail(f"{why}: CI must install the Debian package opencv-doc (Makefile APT_PACKAGES)")
    pytest.skip(f"{why} (apt-get install opencv-doc; in CI this test fails instead of skipping)")
