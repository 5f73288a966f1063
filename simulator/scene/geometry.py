"""Geometry on the belt plane: poses, polygons, rectangles."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from simulator.scene.common import FloatArray, RotatedRect


def _as_points(points: npt.ArrayLike) -> FloatArray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.size % 2:
        raise ValueError(f"expected (N, 2) points, got shape {arr.shape}")
    return arr.reshape(-1, 2)


def _translation(tx: float, ty: float) -> FloatArray:
    return np.array([[1.0, 0.0, tx], [0.0, 1.0, ty], [0.0, 0.0, 1.0]])


def _polygon_area(points: FloatArray) -> float:
    x, y = points[:, 0], points[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _polygon_centroid(points: FloatArray) -> tuple[float, float]:
    x, y = points[:, 0], points[:, 1]
    cross = x * np.roll(y, -1) - np.roll(x, -1) * y
    area = 0.5 * float(cross.sum())
    if abs(area) < 1e-12:
        return float(x.mean()), float(y.mean())
    cx = float(((x + np.roll(x, -1)) * cross).sum()) / (6.0 * area)
    cy = float(((y + np.roll(y, -1)) * cross).sum()) / (6.0 * area)
    return cx, cy


@dataclass(frozen=True)
class Pose2D:
    """Planar rock pose in the belt frame: local mm -> world mm, theta from +x towards +y."""

    x_mm: float
    y_mm: float
    theta_deg: float

    def matrix(self) -> FloatArray:
        """3x3 homogeneous transform, local mm -> world mm."""
        t = math.radians(self.theta_deg)
        c, s = math.cos(t), math.sin(t)
        return np.array([[c, -s, self.x_mm], [s, c, self.y_mm], [0.0, 0.0, 1.0]])

    def transform(self, points_local_mm: npt.ArrayLike) -> FloatArray:
        """(N, 2) local mm -> (N, 2) world mm."""
        m = self.matrix()
        return np.asarray(_as_points(points_local_mm) @ m[:2, :2].T + m[:2, 2], dtype=np.float64)

    def moved(self, dx_mm: float = 0.0, dy_mm: float = 0.0, dtheta_deg: float = 0.0) -> Pose2D:
        """The same rock shifted in the world frame and turned about its own origin."""
        return Pose2D(self.x_mm + dx_mm, self.y_mm + dy_mm, self.theta_deg + dtheta_deg)


def outline_rect(outline_world_mm: npt.ArrayLike) -> RotatedRect:
    """Minimum-area rectangle of a polygon in mm: ((cx, cy), (length, width), angle_deg).

    length >= width; angle_deg is the direction of the long side w.r.t. +x (towards +y), in (-90, 90].
    This is the ground-truth convention of grasp targets; OpenCV's own angle convention is not used.
    """
    rect = cv2.minAreaRect(_as_points(outline_world_mm).astype(np.float32))
    (cx, cy), _, _ = rect
    box = np.asarray(cv2.boxPoints(rect), dtype=np.float64)
    e1, e2 = box[1] - box[0], box[2] - box[1]
    n1, n2 = float(np.hypot(*e1)), float(np.hypot(*e2))
    long_edge = e1 if n1 >= n2 else e2
    angle = math.degrees(math.atan2(float(long_edge[1]), float(long_edge[0])))
    # A direction, not a vector: fold into (-90, 90].
    while angle <= -90.0:
        angle += 180.0
    while angle > 90.0:
        angle -= 180.0
    return (float(cx), float(cy)), (max(n1, n2), min(n1, n2)), angle


def polygons_overlap(a: npt.ArrayLike, b: npt.ArrayLike, clearance_mm: float = 0.0) -> bool:
    """True when two polygons intersect or come closer than clearance_mm (vertex-based test).

    Outlines here are densely sampled (a few mm between vertices), so testing the vertices of each
    polygon against the other is enough for placement; it is not an exact polygon intersection.
    """
    pa, pb = _as_points(a), _as_points(b)
    lo_a, hi_a = pa.min(axis=0), pa.max(axis=0)
    lo_b, hi_b = pb.min(axis=0), pb.max(axis=0)
    if np.any(lo_a > hi_b + clearance_mm) or np.any(lo_b > hi_a + clearance_mm):
        return False
    ca, cb = pa.astype(np.float32).reshape(-1, 1, 2), pb.astype(np.float32).reshape(-1, 1, 2)
    for pts, poly in ((pa, cb), (pb, ca)):
        for x, y in pts:
            if cv2.pointPolygonTest(poly, (float(x), float(y)), True) > -clearance_mm:
                return True
    return False
