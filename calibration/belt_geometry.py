"""Belt geometry: sorting-image pixels -> belt-plane millimetres, and the grasp pose of a rock."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.model import SortingCalibration

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9)


@dataclass(frozen=True)
class GraspPose:
    """Minimum-area rectangle of the target on the belt, mm and degrees.

    ``angle_deg`` is the direction of the long side against +x (travel), in (-90, 90].
    """

    x_mm: float
    y_mm: float
    angle_deg: float
    length_mm: float
    width_mm: float


# Bounding rectangles within this fraction of the minimum area are equally tight boxes around the rock. A rock
# often has two such rectangles at quite different angles (0.06 % apart in area, 14 deg apart, on a GD-ST rock
# with sides 1.6 : 1), and a 0.1 px change of its outline then swaps them: fitted afresh in every view, the
# grasp angle would jump. Among the near-ties, the rectangle nearest a reference direction (the recognition
# rectangle's, carried by the homography) is taken, so that the grasp follows the rock, not the noise.
RECT_AREA_TIE = 0.01


def rect_pose(points: np.ndarray, reference_deg: float | None = None, tie: float = RECT_AREA_TIE) -> GraspPose:
    """Minimum-area rectangle of a polygon with the long-side convention of ``GraspPose``.

    ``reference_deg``: a direction the rectangle should follow where the minimum is not clear: of the
    rectangles within ``tie`` (a fraction) of the minimum area, the one whose sides lie nearest it.
    Without a reference: ``cv2.minAreaRect``.
    """
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 2)
    near = None if reference_deg is None else _rect_near(pts.astype(np.float64), reference_deg, tie)
    if near is None:
        (cx, cy), (w, h), angle = cv2.minAreaRect(pts.reshape(-1, 1, 2))
        near = float(cx), float(cy), float(w), float(h), float(angle)
    cx, cy, w, h, angle = near
    if w < h:  # length >= width always, near-squares included (the convention the PLC reads)
        w, h, angle = h, w, angle + 90.0
    return GraspPose(cx, cy, _half_turn(angle), w, h)


def direction_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Direction from point a to point b, degrees against +x."""
    return float(np.degrees(np.arctan2(b[1] - a[1], b[0] - a[0])))


def _half_turn(angle: float) -> float:
    """A direction in degrees into (-90, 90]."""
    angle = (float(angle) + 90.0) % 180.0 - 90.0
    return 90.0 if angle == -90.0 else angle


def _rect_near(pts: np.ndarray, reference_deg: float, tie: float) -> tuple[float, float, float, float, float] | None:
    """Rotating calipers over the convex hull: every rectangle with a side on a hull edge (the minimum-area
    one is among them), then the near-minimal one whose sides are nearest ``reference_deg``.
    Returns (cx, cy, side along the edge, side across it, edge direction in degrees); None for fewer than
    three distinct hull points (``cv2.minAreaRect`` handles those)."""
    if len(pts) < 3:
        return None
    hull = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    edges = np.roll(hull, -1, axis=0) - hull
    length = np.hypot(edges[:, 0], edges[:, 1])
    if len(hull) < 3 or not np.any(length > 0):
        return None
    u = edges[length > 0] / length[length > 0, None]  # one unit direction per hull edge
    v = np.stack([-u[:, 1], u[:, 0]], axis=1)
    along, across = hull @ u.T, hull @ v.T  # (points, edges)
    lo_u, hi_u, lo_v, hi_v = along.min(0), along.max(0), across.min(0), across.max(0)
    area = (hi_u - lo_u) * (hi_v - lo_v)
    angles = np.degrees(np.arctan2(u[:, 1], u[:, 0]))
    near = np.flatnonzero(area <= area.min() * (1.0 + tie))
    # Sides are perpendicular: a rectangle is as near the reference along either side (gap modulo 90 deg).
    gap = np.abs((angles[near] - reference_deg + 45.0) % 90.0 - 45.0)
    k = int(near[np.argmin(gap)])
    mid_u, mid_v = (lo_u[k] + hi_u[k]) / 2.0, (lo_v[k] + hi_v[k]) / 2.0
    centre = u[k] * mid_u + v[k] * mid_v
    return float(centre[0]), float(centre[1]), float(hi_u[k] - lo_u[k]), float(hi_v[k] - lo_v[k]), float(angles[k])


class BeltGeometry:
    """Applies a sorting calibration to pixel coordinates."""

    def __init__(self, calibration: SortingCalibration) -> None:
        self.calibration = calibration
        self._h = calibration.homography
        self._h_inv = calibration.inverse_homography
        intr = calibration.intrinsics
        self._k = intr.camera_matrix if intr is not None else None
        self._d = intr.dist_coeffs if intr is not None else None

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if self._k is None:
            return pts.reshape(-1, 2)
        # P=K keeps the result in pixel units of the ideal (undistorted) camera. The default criteria run
        # a fixed 5 iterations, which leaves ~0.1 px error towards the corners with k1=-0.2: iterate to convergence.
        return cv2.undistortPoints(pts, self._k, self._d, P=self._k, criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)

    def distort(self, pixels: np.ndarray) -> np.ndarray:
        """Ideal pixels -> raw image pixels (inverse of ``undistort``)."""
        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        if self._k is None:
            return pts
        norm = cv2.undistortPoints(pts.reshape(-1, 1, 2), self._k, None)  # pixel -> normalised (no distortion)
        obj = np.concatenate([norm.reshape(-1, 2), np.ones((len(pts), 1))], axis=1)
        raw, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), self._k, self._d)
        return raw.reshape(-1, 2)

    def pixels_to_belt(self, pixels: np.ndarray) -> np.ndarray:
        ideal = self.undistort(pixels)
        return cv2.perspectiveTransform(ideal.reshape(-1, 1, 2), self._h).reshape(-1, 2)

    def belt_to_pixels(self, belt_mm: np.ndarray) -> np.ndarray:
        pts = np.asarray(belt_mm, dtype=np.float64).reshape(-1, 1, 2)
        ideal = cv2.perspectiveTransform(pts, self._h_inv).reshape(-1, 2)
        return self.distort(ideal)

    def grasp_from_polygon(self, polygon_px: np.ndarray, axis_px: np.ndarray | None = None) -> GraspPose:
        """Map the target outline to the belt first, then fit the rectangle there: the homography is
        not a similarity, so a rectangle fitted in pixels would not be a rectangle on the belt.
        ``axis_px``: two sorting pixels along the direction the rectangle should follow where the minimum
        area does not decide (see ``RECT_AREA_TIE``), for example the recognition rectangle's long side."""
        reference = None if axis_px is None else direction_deg(*self.pixels_to_belt(np.asarray(axis_px).reshape(2, 2)))
        return rect_pose(self.pixels_to_belt(polygon_px), reference)

    def mm_per_px_at(self, belt_mm: tuple[float, float]) -> float:
        """Local scale of the sorting image on the belt (mm per pixel, geometric mean of both axes)."""
        c = self.belt_to_pixels(np.array([belt_mm], np.float64))[0]
        pts = self.pixels_to_belt(np.array([c, c + np.array([1.0, 0.0]), c + np.array([0.0, 1.0])]))
        jac = np.stack([pts[1] - pts[0], pts[2] - pts[0]], axis=1)
        return float(np.sqrt(abs(np.linalg.det(jac))))

    def search_box(
        self, centre_mm: tuple[float, float], extent_mm: float, margin_mm: float, image_size: tuple[int, int]
    ) -> tuple[int, int, int, int]:
        """Pixel box (x0, y0, x1, y1) holding a square of side ``extent_mm + 2 * margin_mm`` on the belt
        around ``centre_mm``: where the locator looks for a target predicted there."""
        x, y = centre_mm
        r = extent_mm / 2.0 + margin_mm
        px = self.belt_to_pixels(np.array([[x - r, y - r], [x + r, y - r], [x + r, y + r], [x - r, y + r]]))
        w, h = image_size
        x0, y0 = np.floor(px.min(axis=0)).astype(int)
        x1, y1 = np.ceil(px.max(axis=0)).astype(int)
        return (max(0, int(x0)), max(0, int(y0)), min(w, int(x1)), min(h, int(y1)))
