"""The belt plane: homography from undistorted sorting-image pixels to belt millimetres.

Belt frame (what the appliance and the PLC use):
- x along travel (the direction the belt moves), y across the belt; seen from the camera, y is x
  turned 90 degrees clockwise (the same sense as image x -> image y), so a camera looking straight
  down never mirrors the image;
- from a board laid flat on the belt (``belt_from_board``): the origin is the board's first inner
  corner (see calibration/boards.py; the report PNG marks it), moved to ``--board-origin-mm`` when
  given; ``--travel-axis`` says which board axis points along travel;
- from surveyed points (``belt_from_points``): the frame the survey was made in; the first point is
  usually the origin, but any right-handed frame with x along travel works.

Inputs that cannot determine a homography (fewer than 4 points, duplicates, collinear points, three
of four on a line) and a board that is not found are refused with the reason.
"""

from __future__ import annotations

import csv
import datetime as _dt
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from appliance.base.errors import CalibrationError
from calibration.belt_geometry import BeltGeometry
from calibration.boards import BoardSpec
from calibration.model import Intrinsics, SortingCalibration

# Board axis (or the reversed one) or image direction that points along belt travel.
TRAVEL_AXES = ("cols", "reverse-cols", "rows", "reverse-rows", "right", "left", "down", "up")
_IMAGE_DIRECTIONS = {"right": (1.0, 0.0), "left": (-1.0, 0.0), "down": (0.0, 1.0), "up": (0.0, -1.0)}
# Belt (x, y) from board (bx, by): rotations only, so y stays x turned clockwise as on the board.
_ROTATIONS = {
    "cols": np.array([[1.0, 0.0], [0.0, 1.0]]),
    "reverse-cols": np.array([[-1.0, 0.0], [0.0, -1.0]]),
    "rows": np.array([[0.0, 1.0], [-1.0, 0.0]]),
    "reverse-rows": np.array([[0.0, -1.0], [1.0, 0.0]]),
}
DEFAULT_MAX_RMS_MM = 1.0
DUPLICATE_PX = 0.5
DUPLICATE_MM = 0.5
ORIGIN_NOTES = {
    "board": "the board's first inner corner (ChArUco: corner id 0; chessboard: the diagonal end corner nearer "
    "the image's top-left), at board_origin_mm; marked in the report",
    "points": "the origin of the survey (see the points file)",
}
AXES_NOTE = "x along travel, y across; seen from the camera, y is x turned 90 degrees clockwise"


@dataclass(frozen=True)
class BeltResult:
    homography: np.ndarray  # undistorted pixels -> belt mm, H[2, 2] = 1
    image_size: tuple[int, int]
    image_points: np.ndarray  # (N, 2) raw image pixels
    belt_points: np.ndarray  # (N, 2) mm: where they are on the belt
    fitted_mm: np.ndarray  # (N, 2) mm: the raw pixels through the calibration, as the appliance maps them
    intrinsics: Intrinsics | None
    method: str  # "board" or "points"
    details: dict[str, Any] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    created: str = field(default_factory=lambda: _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))

    @property
    def residual_mm(self) -> np.ndarray:
        return self.fitted_mm - self.belt_points

    @property
    def rms_mm(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.residual_mm**2, axis=1))))

    @property
    def max_mm(self) -> float:
        return float(np.max(np.linalg.norm(self.residual_mm, axis=1)))

    @property
    def coverage(self) -> float:
        """Share of the image inside the points' convex hull: the rest is extrapolated."""
        return _coverage(self.image_points, self.image_size)

    def geometry(self) -> BeltGeometry:
        return _geometry(self.homography, self.intrinsics, self.image_size)

    def refusal(self, max_rms_mm: float) -> str | None:
        if self.rms_mm > max_rms_mm:
            worst = int(np.argmax(np.linalg.norm(self.residual_mm, axis=1)))
            label = self.details.get("labels", [])
            which = label[worst] if worst < len(label) else f"point {worst}"
            return (
                f"belt RMS error {self.rms_mm:.2f} mm is above the limit {max_rms_mm:g} mm "
                f"(worst: {which}, {self.max_mm:.2f} mm); check the surveyed values, --square-mm and the intrinsics"
            )
        return None

    def metadata(self) -> dict[str, Any]:
        meta: dict[str, Any] = {
            "created": self.created,
            "method": self.method,
            "points": len(self.image_points),
            "rms_mm": round(self.rms_mm, 4),
            "max_mm": round(self.max_mm, 4),
            "coverage": round(self.coverage, 3),
            "undistorted": self.intrinsics is not None,
            "origin": ORIGIN_NOTES[self.method],
            "axes": AXES_NOTE,
        }
        meta.update({k: v for k, v in self.details.items() if k != "labels"})
        return meta


def _coverage(px: np.ndarray, size: tuple[int, int]) -> float:
    hull = cv2.convexHull(np.asarray(px, np.float32).reshape(-1, 1, 2))
    return float(cv2.contourArea(hull)) / float(size[0] * size[1])


def _geometry(h: np.ndarray, intr: Intrinsics | None, size: tuple[int, int]) -> BeltGeometry:
    """The appliance's own pixel -> belt path, so the residuals are those the appliance will see."""
    cal = SortingCalibration(
        image_size=size, homography=h, counts_per_mm=1.0, recognition_offset_mm=0.0, intrinsics=intr
    )
    return BeltGeometry(cal)


def undistort(pixels: np.ndarray, intr: Intrinsics | None, size: tuple[int, int]) -> np.ndarray:
    """Raw pixels -> ideal (undistorted) pixels, exactly as the appliance undistorts them."""
    return _geometry(np.eye(3), intr, size).undistort(pixels)


def validate_correspondences(px: np.ndarray, mm: np.ndarray, labels: Sequence[str], source: str) -> None:
    """Refuse point sets that cannot determine a homography, saying which points are at fault."""
    n = len(px)
    if n < 4:
        raise CalibrationError(source, f"a homography needs at least 4 points, got {n}")
    if not (np.all(np.isfinite(px)) and np.all(np.isfinite(mm))):
        raise CalibrationError(source, "points contain non-finite values")
    for i, j in itertools.combinations(range(n), 2):
        if np.linalg.norm(px[i] - px[j]) < DUPLICATE_PX:
            raise CalibrationError(source, f"duplicate points: {labels[i]} and {labels[j]} are the same image pixel")
        if np.linalg.norm(mm[i] - mm[j]) < DUPLICATE_MM:
            raise CalibrationError(source, f"duplicate points: {labels[i]} and {labels[j]} are the same belt position")
    for name, pts in (("in the image", px), ("on the belt", mm)):
        centred = pts - pts.mean(axis=0)
        s = np.linalg.svd(centred, compute_uv=False)
        # The spread across the best line relative to the spread along it: near 0 = on one line.
        if s[1] < 0.01 * s[0]:
            raise CalibrationError(
                source, f"the points are collinear {name} ({n} points on one line): spread them over the field of view"
            )
    if n == 4:
        for tri in itertools.combinations(range(4), 3):
            for name, pts in (("in the image", px), ("on the belt", mm)):
                a, b, c = pts[list(tri)]
                u, v = b - a, c - a
                area2 = abs(float(u[0] * v[1] - u[1] * v[0]))
                longest = max(np.linalg.norm(b - a), np.linalg.norm(c - a), np.linalg.norm(c - b))
                if area2 < 0.01 * longest**2:
                    which = ", ".join(labels[k] for k in tri)
                    raise CalibrationError(
                        source,
                        f"three of the four points ({which}) are collinear {name}: "
                        "a homography needs 4 points with no 3 on a line (add more points)",
                    )


def fit_homography(ideal_px: np.ndarray, mm: np.ndarray, source: str) -> np.ndarray:
    """Least squares over all points (then Levenberg-Marquardt, OpenCV's method 0): no point is an
    outlier in a calibration; a bad one must show up in the residuals, not be dropped silently."""
    h, _ = cv2.findHomography(ideal_px.astype(np.float64), mm.astype(np.float64), 0)
    if h is None or not np.all(np.isfinite(h)) or abs(h[2, 2]) < 1e-12:
        raise CalibrationError(source, "no homography fits these points (degenerate layout)")
    h = h / h[2, 2]
    if abs(np.linalg.det(h)) < 1e-12:
        raise CalibrationError(source, "the fitted homography is singular (degenerate layout)")
    # Every point must map with the same sign of w: otherwise the "plane" folds through infinity.
    w = (np.concatenate([ideal_px, np.ones((len(ideal_px), 1))], axis=1) @ h.T)[:, 2]
    if not (np.all(w > 0) or np.all(w < 0)):
        raise CalibrationError(source, "the points are not consistent with one plane seen by one camera")
    return np.asarray(h, np.float64)


def _orientation_warnings(h: np.ndarray, size: tuple[int, int], intr: Intrinsics | None) -> list[str]:
    out = []
    geo = _geometry(h, intr, size)
    c = np.array([(size[0] - 1) / 2.0, (size[1] - 1) / 2.0])
    pts = geo.pixels_to_belt(np.array([c, c + np.array([1.0, 0.0]), c + np.array([0.0, 1.0])]))
    jac = np.stack([pts[1] - pts[0], pts[2] - pts[0]], axis=1)
    if np.linalg.det(jac) < 0:
        out.append(
            "the belt frame is mirrored against the image: y should be x turned 90 degrees clockwise seen from the "
            "camera (check the sign of y_mm, or the camera's ReverseX/ReverseY)"
        )
    return out


def _finish(
    px: np.ndarray,
    mm: np.ndarray,
    intr: Intrinsics | None,
    size: tuple[int, int],
    method: str,
    labels: Sequence[str],
    details: dict[str, Any],
    source: str,
    warnings: list[str],
) -> BeltResult:
    validate_correspondences(px, mm, labels, source)
    ideal = undistort(px, intr, size)
    h = fit_homography(ideal, mm, source)
    fitted = _geometry(h, intr, size).pixels_to_belt(px)
    warnings = warnings + _orientation_warnings(h, size, intr)
    if intr is None:
        warnings.append("no intrinsics: lens distortion is not corrected (pass --intrinsics FILE)")
    if len(px) == 4:
        warnings.append("4 points fit exactly: the residual says nothing; survey more points to check the fit")
    coverage = _coverage(px, size)
    if coverage < 0.25:
        warnings.append(
            f"the points cover only {100 * coverage:.0f} % of the image: the rest is extrapolated "
            "(use a larger board or spread the points)"
        )
    return BeltResult(h, size, px, mm, fitted, intr, method, {**details, "labels": list(labels)}, tuple(warnings))


def _check_size(intr_size: tuple[int, int] | None, size: tuple[int, int], source: str) -> None:
    if intr_size is not None and tuple(intr_size) != tuple(size):
        raise CalibrationError(
            source,
            f"image is {size[0]}x{size[1]} but the intrinsics were calibrated at {intr_size[0]}x{intr_size[1]}",
        )


def resolve_travel_axis(axis: str, board_to_image: np.ndarray, centre: np.ndarray) -> str:
    """A board axis name for ``axis``; image directions pick the board axis that points closest to it."""
    if axis in _ROTATIONS:
        return axis
    target = np.array(_IMAGE_DIRECTIONS[axis])
    base = cv2.perspectiveTransform(centre.reshape(1, 1, 2), board_to_image).reshape(2)
    best, score = "cols", -math.inf
    steps = (("cols", (1, 0)), ("reverse-cols", (-1, 0)), ("rows", (0, 1)), ("reverse-rows", (0, -1)))
    for name, step in steps:
        p = cv2.perspectiveTransform((centre + np.array(step, float)).reshape(1, 1, 2), board_to_image).reshape(2)
        d = p - base
        s = float(np.dot(d / np.linalg.norm(d), target))
        if s > score:
            best, score = name, s
    return best


def belt_from_board(
    image: np.ndarray,
    board: BoardSpec,
    intrinsics: Intrinsics | None,
    *,
    intrinsics_size: tuple[int, int] | None = None,
    travel_axis: str = "cols",
    board_origin_mm: tuple[float, float] = (0.0, 0.0),
    source: str = "",
) -> BeltResult:
    """The belt calibration from one image of a board laid flat on the belt."""
    if travel_axis not in TRAVEL_AXES:
        raise CalibrationError("", f"--travel-axis must be one of {', '.join(TRAVEL_AXES)}, got {travel_axis!r}")
    size = (int(image.shape[1]), int(image.shape[0]))
    _check_size(intrinsics_size, size, source)
    if board.kind == "chessboard" and board.cols == board.rows:
        # A square chessboard looks the same turned by 90 degrees: its axes cannot be told apart.
        raise CalibrationError(
            "", f"a square chessboard ({board.spec}) has no defined axes on the belt; use COLS != ROWS or ChArUco"
        )
    det = board.detect(image)
    if det is None:
        kind = "inner corners" if board.kind == "chessboard" else "squares"
        raise CalibrationError(
            source,
            f"board {board.spec} not found ({board.cols}x{board.rows} {kind}); check --board, the light and focus",
        )
    board_xy = det.object_points[:, :2]
    ideal = undistort(det.image_points, intrinsics, size)
    board_to_image, _ = cv2.findHomography(board_xy, ideal, 0)
    c, r = board.inner_size
    centre = np.array([(c - 1) * board.square_mm / 2.0, (r - 1) * board.square_mm / 2.0])
    axis = resolve_travel_axis(travel_axis, board_to_image, centre)
    mm = board_xy @ _ROTATIONS[axis].T + np.asarray(board_origin_mm, np.float64)
    details: dict[str, Any] = {
        "image": source,
        "board": board.describe(),
        "travel_axis": axis if axis == travel_axis else f"{axis} (from --travel-axis {travel_axis})",
        "board_origin_mm": [float(board_origin_mm[0]), float(board_origin_mm[1])],
    }
    if intrinsics is not None:
        # Camera pose over the belt: a plausibility check a technician can compare with a tape measure.
        ok, rvec, tvec = cv2.solvePnP(
            det.object_points, det.image_points, intrinsics.camera_matrix, intrinsics.dist_coeffs
        )
        if ok:
            rot = cv2.Rodrigues(rvec)[0]
            cam = -rot.T @ tvec.reshape(3)
            axis_board = rot.T @ np.array([0.0, 0.0, 1.0])
            details["camera_height_mm"] = round(float(abs(cam[2])), 1)
            details["camera_tilt_deg"] = round(math.degrees(math.acos(min(1.0, abs(float(axis_board[2]))))), 2)
    labels = [f"corner {int(i)}" for i in det.ids]
    return _finish(det.image_points, mm, intrinsics, size, "board", labels, details, source, [])


def belt_from_points(
    image_px: np.ndarray,
    belt_mm: np.ndarray,
    intrinsics: Intrinsics | None,
    image_size: tuple[int, int],
    *,
    intrinsics_size: tuple[int, int] | None = None,
    labels: Sequence[str] | None = None,
    source: str = "",
) -> BeltResult:
    """The belt calibration from surveyed points: raw image pixels and their belt positions in mm."""
    px = np.asarray(image_px, np.float64).reshape(-1, 2)
    mm = np.asarray(belt_mm, np.float64).reshape(-1, 2)
    if len(px) != len(mm):
        raise CalibrationError(source, f"{len(px)} image points but {len(mm)} belt points")
    _check_size(intrinsics_size, image_size, source)
    names = list(labels) if labels is not None else [f"point {i + 1}" for i in range(len(px))]
    w, h = image_size
    outside = [names[i] for i, (u, v) in enumerate(px) if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5)]
    if outside:
        raise CalibrationError(source, f"outside the {w}x{h} image: {', '.join(outside)}")
    return _finish(px, mm, intrinsics, image_size, "points", names, {"survey": source}, source, [])


def read_points_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """CSV with a header holding u, v, x_mm, y_mm (other columns, e.g. a name, are kept as labels)."""
    where = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(where, f"cannot read points: {getattr(exc, 'strerror', None) or exc}") from exc
    reader = csv.DictReader(text.splitlines())
    fields = [f.strip() for f in (reader.fieldnames or [])]
    need = ["u", "v", "x_mm", "y_mm"]
    missing = [c for c in need if c not in fields]
    if missing:
        raise CalibrationError(where, f"missing column(s) {', '.join(missing)}; the header must name u,v,x_mm,y_mm")
    px, mm, labels = [], [], []
    for rec in reader:
        line = reader.line_num
        rec = {(k or "").strip(): (v or "").strip() for k, v in rec.items()}
        if not any(rec.values()):
            continue
        try:
            u, v, x, y = (float(rec[c]) for c in need)
        except ValueError:
            raise CalibrationError(where, f"line {line}: not a number in {', '.join(rec[c] for c in need)}") from None
        px.append((u, v))
        mm.append((x, y))
        name = rec.get("name") or rec.get("label")
        labels.append(f"line {line}" + (f" ({name})" if name else ""))
    return np.array(px, np.float64).reshape(-1, 2), np.array(mm, np.float64).reshape(-1, 2), labels
