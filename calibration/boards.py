"""Calibration boards: parse ``chessboard:COLSxROWS`` / ``charuco:COLSxROWS``, find them in an image.

Counts follow OpenCV: a chessboard is given by its *inner corners* (``chessboard:9x6`` has 10 x 7
squares), a ChArUco board by its *squares* (``charuco:7x5`` has 6 x 4 inner corners).

Board frame (the same for both kinds): origin at the first inner corner, x along the COLS direction,
y along the ROWS direction, both in mm, z = 0 on the board. Seen from a camera looking at the printed
side, y is x turned 90 degrees clockwise, like image x -> image y.
A plain chessboard looks the same to the detector when turned by 180 degrees, so its first corner is
taken to be the one of the two diagonal end corners nearer the image's top-left; a ChArUco board's
markers fix its origin on the board itself (corner id 0, next to marker 0).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from appliance.base.errors import CalibrationError

BoardKind = Literal["chessboard", "charuco"]
_SPEC = re.compile(r"^(chessboard|charuco):(\d+)x(\d+)$")
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 1e-4)
# ChArUco: fewer corners than this cannot constrain a view's pose well (and calibrateCamera needs >= 4).
MIN_CHARUCO_CORNERS = 6


def parse_board_spec(text: str) -> tuple[BoardKind, int, int]:
    """``chessboard:9x6`` -> ("chessboard", 9, 6); ValueError with the expected form otherwise."""
    m = _SPEC.match(text.strip().lower())
    if not m:
        raise ValueError(
            f"board {text!r}: expected chessboard:COLSxROWS (inner corners) or charuco:COLSxROWS (squares)"
        )
    kind: BoardKind = "chessboard" if m.group(1) == "chessboard" else "charuco"
    cols, rows = int(m.group(2)), int(m.group(3))
    if cols < 3 or rows < 3:  # fewer: no 2-D grid of corners to find
        raise ValueError(f"board {text!r}: at least 3x3 needed")
    return kind, cols, rows


@dataclass(frozen=True)
class Detection:
    """One board seen in one image: matching image pixels (N, 2) and board points (N, 3) in mm."""

    image_points: np.ndarray
    object_points: np.ndarray
    ids: np.ndarray  # index of each corner in the board's full corner list


@dataclass(frozen=True)
class BoardSpec:
    kind: BoardKind
    cols: int
    rows: int
    square_mm: float
    marker_mm: float | None = None
    dictionary: str | None = None
    legacy_pattern: bool = False
    subpix_window: int = 0  # half-size of the corner refinement window, px; 0 = from the square size

    def __post_init__(self) -> None:
        if self.subpix_window < 0:
            raise CalibrationError("", f"--subpix-window must be >= 0 (0 = automatic), got {self.subpix_window}")
        if not (np.isfinite(self.square_mm) and self.square_mm > 0):
            raise CalibrationError("", f"--square-mm must be > 0, got {self.square_mm}")
        if self.kind == "charuco":
            if self.marker_mm is None or self.dictionary is None:
                raise CalibrationError("", "a ChArUco board needs --marker-mm and --dict")
            if not (0 < self.marker_mm < self.square_mm):
                raise CalibrationError("", f"--marker-mm must be > 0 and < --square-mm, got {self.marker_mm}")
            markers = self._dictionary().bytesList.shape[0]
            needed = (self.cols * self.rows) // 2
            if needed > markers:
                raise CalibrationError(
                    "", f"{self.dictionary} has {markers} markers; a {self.cols}x{self.rows} board needs {needed}"
                )

    @classmethod
    def parse(
        cls,
        text: str,
        square_mm: float,
        marker_mm: float | None = None,
        dictionary: str | None = None,
        legacy_pattern: bool = False,
        subpix_window: int = 0,
    ) -> BoardSpec:
        try:
            kind, cols, rows = parse_board_spec(text)
        except ValueError as exc:
            raise CalibrationError("", str(exc)) from exc
        if kind == "chessboard":
            return cls(kind, cols, rows, float(square_mm), subpix_window=subpix_window)
        return cls(
            kind, cols, rows, float(square_mm), marker_mm, dictionary or "DICT_5X5_100", legacy_pattern, subpix_window
        )

    @property
    def spec(self) -> str:
        return f"{self.kind}:{self.cols}x{self.rows}"

    def describe(self) -> str:
        win = f", subpixel window {self.subpix_window} px" if self.subpix_window else ""
        if self.kind == "chessboard":
            return f"{self.spec} (inner corners), {self.square_mm:g} mm squares{win}"
        legacy = ", legacy pattern" if self.legacy_pattern else ""
        return (
            f"{self.spec} (squares), {self.square_mm:g} mm squares, {self.marker_mm:g} mm markers, "
            f"{self.dictionary}{legacy}{win}"
        )

    @property
    def inner_size(self) -> tuple[int, int]:
        """Inner corners (cols, rows)."""
        if self.kind == "chessboard":
            return self.cols, self.rows
        return self.cols - 1, self.rows - 1

    def corner_points(self) -> np.ndarray:
        """All inner corners in the board frame, (N, 3) mm, row by row (same order as ``Detection.ids``)."""
        c, r = self.inner_size
        grid = np.mgrid[0:c, 0:r].T.reshape(-1, 2).astype(np.float64) * self.square_mm
        return np.concatenate([grid, np.zeros((len(grid), 1))], axis=1)

    def _dictionary(self) -> cv2.aruco.Dictionary:
        name = self.dictionary or ""
        code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
        if not isinstance(code, int):
            raise CalibrationError("", f"unknown ArUco dictionary {name!r} (e.g. DICT_5X5_100, DICT_4X4_50)")
        return cv2.aruco.getPredefinedDictionary(code)

    def charuco_board(self) -> cv2.aruco.CharucoBoard:
        assert self.kind == "charuco" and self.marker_mm is not None
        board = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_mm, self.marker_mm, self._dictionary())
        board.setLegacyPattern(self.legacy_pattern)
        return board

    def detect(self, gray: np.ndarray) -> Detection | None:
        """Find the board; None when it is not (fully, for a chessboard) visible."""
        if gray.ndim == 3:
            gray = cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY)
        if self.kind == "chessboard":
            return self._detect_chessboard(gray)
        return self._detect_charuco(gray)

    def _detect_chessboard(self, gray: np.ndarray) -> Detection | None:
        size = self.inner_size
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        found, corners = cv2.findChessboardCorners(gray, size, flags=flags)
        if found:
            rough = np.asarray(corners, np.float32).reshape(size[1], size[0], 2)
            # The refinement window must stay inside the four squares around a corner: a fixed 11 px
            # window on small squares would pull corners towards their neighbours.
            spacing = min(
                float(np.min(np.linalg.norm(np.diff(rough, axis=1), axis=2))),
                float(np.min(np.linalg.norm(np.diff(rough, axis=0), axis=2))),
            )
            half = self.subpix_window or int(np.clip(spacing * 0.35, 2, 11))
            refined = cv2.cornerSubPix(gray, rough.reshape(-1, 1, 2), (half, half), (-1, -1), _SUBPIX_CRITERIA)
            pts = np.asarray(refined, np.float64).reshape(-1, 2)
        else:
            # The sector-based detector copes with blur and uneven light where the classic one fails.
            found, corners = cv2.findChessboardCornersSB(gray, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
            if not found:
                return None
            pts = np.asarray(corners, np.float64).reshape(-1, 2)
        # 180-degree ambiguity: start at the end corner nearer the image's top-left.
        if pts[-1].sum() < pts[0].sum():
            pts = pts[::-1].copy()
        return Detection(pts, self.corner_points(), np.arange(len(pts)))

    def _detect_charuco(self, gray: np.ndarray) -> Detection | None:
        board = self.charuco_board()
        corners, ids, _markers, _marker_ids = cv2.aruco.CharucoDetector(board).detectBoard(gray)
        if corners is None or ids is None:
            return None
        # OpenCV 5 returns (N, 2) / (N,), 4.x (N, 1, 2) / (N, 1): accept both.
        idx = np.asarray(ids, np.int64).reshape(-1)
        if len(idx) < MIN_CHARUCO_CORNERS:
            return None
        if board.checkCharucoCornersCollinear(idx.astype(np.int32).reshape(-1, 1)):
            return None
        corners = self._refine_charuco(gray, np.asarray(corners, np.float32).reshape(-1, 2))
        # The stubs type detectedCorners as a list of marker quads; for ChArUco corners it is one array.
        obj, img = board.matchImagePoints(corners, ids)  # type: ignore[call-overload]
        obj = np.asarray(obj, np.float64).reshape(-1, 3)
        obj[:, :2] -= self.square_mm  # OpenCV's ChArUco frame starts at the outer corner; ours at corner id 0
        order = np.argsort(idx)
        return Detection(np.asarray(img, np.float64).reshape(-1, 2)[order], obj[order], idx[order])

    def _refine_charuco(self, gray: np.ndarray, corners: np.ndarray) -> np.ndarray:
        """Re-refine ChArUco corners with a window that fits between each corner and its nearest marker.

        The detector's fixed window reaches over the markers' edges and leaves a bias of ~0.15 px
        (measured on rendered boards); a window of about the corner-to-marker gap halves it. The gap is
        judged per corner, from its nearest detected neighbour, because a tilted board's far squares
        are smaller than its near ones.
        """
        assert self.marker_mm is not None
        if len(corners) < 2:
            return corners
        d = np.linalg.norm(corners[:, None, :] - corners[None, :, :], axis=2)
        np.fill_diagonal(d, np.inf)
        gap_px = d.min(axis=1) * (self.square_mm - self.marker_mm) / (2.0 * self.square_mm)
        halves = (
            np.full(len(corners), self.subpix_window)
            if self.subpix_window
            else np.clip(np.rint(0.8 * gap_px), 2, 11).astype(int)
        )
        out = corners.copy()
        for half in np.unique(halves):
            sel = halves == half
            refined = cv2.cornerSubPix(
                gray, corners[sel].reshape(-1, 1, 2).copy(), (int(half), int(half)), (-1, -1), _SUBPIX_CRITERIA
            )
            out[sel] = np.asarray(refined, np.float32).reshape(-1, 2)
        return out


def check_image(path: str) -> np.ndarray:
    """Read an image as 8-bit grey, or refuse naming the file."""
    img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise CalibrationError(path, "cannot read image (missing, or not an image OpenCV can decode)")
    return img
