"""Pinhole cameras looking down at the belt plane."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import numpy.typing as npt

from appliance.base.homography import project_points
from simulator.scene.common import FloatArray


def _rot_x(deg: float) -> FloatArray:
    t = math.radians(deg)
    c, s = math.cos(t), math.sin(t)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(deg: float) -> FloatArray:
    t = math.radians(deg)
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(deg: float) -> FloatArray:
    t = math.radians(deg)
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, eq=False)
class CameraModel:
    """A camera reduced to what a planar belt needs: the homography world mm -> image pixels."""

    image_size: tuple[int, int]  # (width, height)
    homography_img_from_world: FloatArray

    def __post_init__(self) -> None:
        w, h = self.image_size
        if int(w) != w or int(h) != h or w <= 0 or h <= 0:
            raise ValueError(f"image_size must be positive integers (width, height), got {self.image_size}")
        m = np.array(self.homography_img_from_world, dtype=np.float64).reshape(3, 3)
        if abs(np.linalg.det(m)) < 1e-12:
            raise ValueError("homography_img_from_world is singular")
        if abs(m[2, 2]) > 1e-12:
            m = m / m[2, 2]
        m.setflags(write=False)
        object.__setattr__(self, "image_size", (int(w), int(h)))
        object.__setattr__(self, "homography_img_from_world", m)

    @property
    def width(self) -> int:
        return self.image_size[0]

    @property
    def height(self) -> int:
        return self.image_size[1]

    @cached_property
    def homography_world_from_img(self) -> FloatArray:
        inv = np.linalg.inv(self.homography_img_from_world)
        inv = inv / inv[2, 2]
        inv.setflags(write=False)
        return np.asarray(inv, dtype=np.float64)

    def world_to_image(self, points_world_mm: npt.ArrayLike) -> FloatArray:
        """(N, 2) world mm -> (N, 2) pixels."""
        return project_points(self.homography_img_from_world, points_world_mm)

    def image_to_world(self, points_px: npt.ArrayLike) -> FloatArray:
        """(N, 2) pixels -> (N, 2) world mm on the belt plane."""
        return project_points(self.homography_world_from_img, points_px)

    def px_per_mm_at(self, point_world_mm: tuple[float, float]) -> float:
        """Local linear scale (sqrt of the Jacobian determinant) of world -> image at a belt point."""
        return math.sqrt(abs(_jacobian_det(self.homography_img_from_world, point_world_mm)))

    def centre_world(self) -> tuple[float, float]:
        """Belt point seen at the image centre."""
        p = self.image_to_world([[(self.width - 1) / 2.0, (self.height - 1) / 2.0]])[0]
        return float(p[0]), float(p[1])

    def footprint_world(self) -> FloatArray:
        """The four image corners on the belt, (4, 2) mm."""
        w, h = self.width, self.height
        return self.image_to_world([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])

    @classmethod
    def looking_down(
        cls,
        image_size: tuple[int, int],
        centre_mm: tuple[float, float],
        mm_per_px: float,
        yaw_deg: float = 0.0,
        tilt_deg: tuple[float, float] = (0.0, 0.0),
        distance_mm: float = 700.0,
    ) -> CameraModel:
        """A pinhole camera above the belt whose image centre sees centre_mm at mm_per_px.

        With yaw and tilt zero the camera axes are the world axes (z down), so image x grows with world
        x (travel to the right) and image y with world y. yaw_deg turns the camera about its optical
        axis from +x towards +y (the scene then appears turned by -yaw); tilt_deg = (about camera x,
        about camera y) tips the optical axis and gives the perspective. distance_mm is measured along
        the optical axis (the paper's object distances are 500-800 mm).
        """
        if mm_per_px <= 0 or distance_mm <= 0:
            raise ValueError("mm_per_px and distance_mm must be positive")
        w, h = image_size
        r_wc = _rot_z(yaw_deg) @ _rot_x(tilt_deg[0]) @ _rot_y(tilt_deg[1])  # columns: camera axes in world
        axis = r_wc[:, 2]
        if axis[2] < 0.2:
            raise ValueError("tilt too large: the camera no longer looks down at the belt")
        target = np.array([centre_mm[0], centre_mm[1], 0.0])
        centre_cam = target - distance_mm * axis
        r_cw = r_wc.T
        extrinsic = np.column_stack([r_cw[:, 0], r_cw[:, 1], -r_cw @ centre_cam])
        pp = ((w - 1) / 2.0, (h - 1) / 2.0)

        def homography(f: float) -> FloatArray:
            k = np.array([[f, 0.0, pp[0]], [0.0, f, pp[1]], [0.0, 0.0, 1.0]])
            return np.asarray(k @ extrinsic, dtype=np.float64)

        # The principal point sees the target, where the local scale is exactly proportional to f:
        # one correction makes mm_per_px exact there, tilt included.
        f0 = distance_mm / mm_per_px
        scale0 = math.sqrt(abs(_jacobian_det(homography(f0), centre_mm)))
        f = f0 * (1.0 / mm_per_px) / scale0
        return cls(image_size=(int(w), int(h)), homography_img_from_world=homography(f))


def _jacobian_det(h: FloatArray, point: tuple[float, float]) -> float:
    x, y = float(point[0]), float(point[1])
    w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    u = (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w
    v = (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w
    j = np.array(
        [
            [(h[0, 0] - u * h[2, 0]) / w, (h[0, 1] - u * h[2, 1]) / w],
            [(h[1, 0] - v * h[2, 0]) / w, (h[1, 1] - v * h[2, 1]) / w],
        ]
    )
    return float(np.linalg.det(j))
