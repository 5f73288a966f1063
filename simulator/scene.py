"""Synthetic scenes of coal and gangue rocks on the sorting belt, seen by both cameras.

Conventions
- World (belt) frame of the SORTING camera, millimetres: x along travel (rocks move towards +x), y across
  the belt, z = x cross y pointing down into the belt, belt surface at z = 0. Rocks are flat-ish rigid
  bodies lying on the belt with a :class:`Pose2D` in this frame; theta turns from +x towards +y.
- Rock local frame, millimetres: the outline is centred near 0, long axis roughly along local x.
- Pixels follow OpenCV: the centre of pixel (row i, column j) is at image point (x=j, y=i).
- Every random draw comes from a numpy Generator seeded by the caller: same seeds, same pixels.

Layout: geometry (poses, rectangles, placement) -> cameras -> lighting -> texture synthesis helpers ->
rocks -> belt -> belt contamination and foreign objects -> renderer -> views. The benchmark pairs
(simulator/datasets.py) are built from these pieces.
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from statistics import NormalDist
from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
Float32Array = npt.NDArray[np.float32]
Image = npt.NDArray[np.uint8]
RockKind = Literal["coal", "gangue"]
# Anything lying on the belt: rocks, and the foreign objects of complex-belt scenes (wood, rubber, ...).
ObjectKind = Literal["coal", "gangue", "foreign"]
RotatedRect = tuple[tuple[float, float], tuple[float, float], float]

_KIND_CODE: dict[str, int] = {"coal": 1, "gangue": 2, "foreign": 3}
# Default strength of the view-dependent highlight per kind (Rock.gloss overrides it).
_GLOSS: dict[str, float] = {"coal": 1.0, "gangue": 0.3, "foreign": 0.5}
# Sub-pixel precision of cv2.fillPoly: 4 fractional bits.
_SHIFT = 4
_SHIFT_SCALE = float(1 << _SHIFT)


# --------------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------------


def _as_points(points: npt.ArrayLike) -> FloatArray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.size % 2:
        raise ValueError(f"expected (N, 2) points, got shape {arr.shape}")
    return arr.reshape(-1, 2)


def apply_homography(h: npt.ArrayLike, points: npt.ArrayLike) -> FloatArray:
    """Map (N, 2) points through a 3x3 homography."""
    m = np.asarray(h, dtype=np.float64)
    p = _as_points(points)
    q = p @ m[:2, :2].T + m[:2, 2]
    w = p @ m[2, :2] + m[2, 2]
    return np.asarray(q / w[:, None], dtype=np.float64)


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


# --------------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------------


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
        return apply_homography(self.homography_img_from_world, points_world_mm)

    def image_to_world(self, points_px: npt.ArrayLike) -> FloatArray:
        """(N, 2) pixels -> (N, 2) world mm on the belt plane."""
        return apply_homography(self.homography_world_from_img, points_px)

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


# --------------------------------------------------------------------------------------------------
# Lighting and sensor
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Lighting:
    """Photometric conditions of one exposure, applied after the scene is composed.

    gain scales the irradiance; gradient is the strength of a linear illumination gradient along
    gradient_angle_deg plus half as much vignetting; noise_sigma is sensor noise in grey levels (before
    the tone curve); gamma and offset form the tone curve; specular is the strength of view-dependent
    highlights on rocks (coal is glossier than gangue); blur_px is motion blur along image x;
    jpeg_quality, when set, adds a JPEG round trip.
    """

    gain: float = 1.0
    gamma: float = 1.0
    offset: float = 0.0
    gradient: float = 0.0
    gradient_angle_deg: float = 0.0
    noise_sigma: float = 2.0
    specular: float = 0.0
    blur_px: float = 0.0
    jpeg_quality: int | None = None

    def __post_init__(self) -> None:
        if self.gain <= 0 or self.gamma <= 0:
            raise ValueError("gain and gamma must be positive")
        if not 0.0 <= self.gradient <= 1.0:
            raise ValueError("gradient must be in [0, 1]")
        if self.noise_sigma < 0 or self.specular < 0 or self.blur_px < 0:
            raise ValueError("noise_sigma, specular and blur_px must be >= 0")
        if self.jpeg_quality is not None and not 1 <= self.jpeg_quality <= 100:
            raise ValueError("jpeg_quality must be in 1..100")

    @classmethod
    def random(cls, rng: np.random.Generator, strength: float = 1.0) -> Lighting:
        """Plausible belt-side conditions; strength 0 is neutral (bar mild noise), 1 is a harsh shift."""
        s = max(0.0, float(strength))
        return cls(
            gain=float(np.exp(rng.normal(0.0, 0.15 * s))),
            gamma=float(np.exp(rng.normal(0.0, 0.12 * s))),
            offset=float(rng.uniform(-8.0, 8.0) * s),
            gradient=float(min(1.0, rng.uniform(0.0, 0.35) * s)),
            gradient_angle_deg=float(rng.uniform(0.0, 360.0)),
            noise_sigma=float(rng.uniform(1.0, 1.0 + 3.0 * s)),
            specular=float(rng.uniform(0.0, 0.6) * s),
            blur_px=float(rng.uniform(0.0, 2.0) * s) if rng.random() < 0.5 * s else 0.0,
            jpeg_quality=int(rng.integers(70, 96)) if rng.random() < 0.5 * s else None,
        )


def _illumination_map(width: int, height: int, lighting: Lighting) -> tuple[Image, float]:
    """gain x (linear gradient) x (vignetting) for an image viewed as (H, W*3) single channel.

    Returns the map in 8-bit fixed point and its scale (factor = value * scale): a quarter of the memory
    traffic of float32, at a quantisation far below the sensor noise. Illumination is smooth, so it is
    built on a coarse grid and interpolated; going straight to 3*W columns replicates it over the
    interleaved B, G, R samples without a merge.
    """
    step = 8
    gw, gh = width // step + 2, height // step + 2
    xs = (np.arange(gw, dtype=np.float64) * step - (width - 1) / 2.0) / (width / 2.0)
    ys = (np.arange(gh, dtype=np.float64) * step - (height - 1) / 2.0) / (width / 2.0)
    gx, gy = np.meshgrid(xs, ys)
    a = math.radians(lighting.gradient_angle_deg)
    aspect = math.hypot(1.0, height / width)
    lin = 1.0 + lighting.gradient * (gx * math.cos(a) + gy * math.sin(a)) / aspect
    vig = 1.0 - 0.5 * lighting.gradient * (gx**2 + gy**2) / aspect**2
    small = np.maximum(lighting.gain * lin * vig, 0.02)
    scale = max(float(small.max()), 1e-3) / 255.0
    small_u8 = np.round(small / scale).astype(np.uint8)
    # Coarse node k sits at pixel k*step, i.e. at interleaved column 3*k*step + 1 (dst -> src map).
    m = np.array([[1.0 / (3 * step), 0.0, -1.0 / (3 * step)], [0.0, 1.0 / step, 0.0]])
    full = cv2.warpAffine(
        small_u8,
        m,
        (3 * width, height),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return np.asarray(full, dtype=np.uint8), scale


def _noise_table(sigma: float) -> Image:
    """128 + sigma * z for 256 equiprobable quantiles z of N(0, 1), rounded: integer sensor noise."""
    z = np.array([NormalDist().inv_cdf((i + 0.5) / 256.0) for i in range(256)], dtype=np.float64)
    return np.clip(np.round(128.0 + z / z.std() * sigma), 0, 255).astype(np.uint8)


def _gaussian_noise(rng: np.random.Generator, shape: tuple[int, ...], sigma: float) -> Image:
    """Gaussian noise offset by 128 (uint8): raw generator bytes through an inverse-CDF table.

    Raw bytes are ~10x cheaper than drawing normals, which matters at 4.7 M samples per frame.
    """
    n = int(np.prod(shape))
    raw = rng.bit_generator.random_raw((n + 7) // 8).view(np.uint8)[:n].reshape(shape)
    return np.asarray(cv2.LUT(raw, _noise_table(sigma)), dtype=np.uint8)


def _motion_kernel(length_px: float) -> Float32Array:
    """Box of width length_px along x, with fractional end taps."""
    half = max(1, math.ceil((length_px - 1.0) / 2.0))
    taps = np.clip((length_px + 1.0) / 2.0 - np.abs(np.arange(-half, half + 1, dtype=np.float64)), 0.0, 1.0)
    return (taps / taps.sum()).astype(np.float32).reshape(1, -1)


def apply_lighting(image: Image, lighting: Lighting, rng: np.random.Generator) -> Image:
    """Illumination, motion blur, sensor noise, tone curve and optional JPEG on a BGR uint8 image.

    Returns a new array. Noise is added before the tone curve, as in a sensor.
    """
    h, w = image.shape[:2]
    channels = image.shape[2] if image.ndim == 3 else 1
    out: Image = image
    if lighting.gain != 1.0 or lighting.gradient > 0.0:
        if channels not in (1, 3):
            raise ValueError("apply_lighting expects grey or BGR images")
        illum, scale = _illumination_map(w, h, lighting)
        if channels == 1:
            illum = np.ascontiguousarray(illum[:, 1::3])
        flat = cv2.multiply(out.reshape(h, w * channels), illum, scale=scale, dtype=cv2.CV_8U)
        out = np.asarray(flat, dtype=np.uint8).reshape(image.shape)
    if lighting.blur_px > 0.0:
        kernel = _motion_kernel(lighting.blur_px)
        out = np.asarray(cv2.filter2D(out, -1, kernel, borderType=cv2.BORDER_REFLECT), dtype=np.uint8)
    if lighting.noise_sigma > 0.0:
        noise = _gaussian_noise(rng, out.shape, lighting.noise_sigma)
        out = np.asarray(cv2.addWeighted(out, 1.0, noise, 1.0, -128.0), dtype=np.uint8)
    if lighting.gamma != 1.0 or lighting.offset != 0.0:
        levels = np.arange(256, dtype=np.float64) / 255.0
        lut = np.clip(255.0 * levels**lighting.gamma + lighting.offset, 0.0, 255.0)
        out = np.asarray(cv2.LUT(out, np.round(lut).astype(np.uint8)), dtype=np.uint8)
    if lighting.jpeg_quality is not None:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(lighting.jpeg_quality)])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        flag = cv2.IMREAD_COLOR if channels == 3 else cv2.IMREAD_GRAYSCALE
        out = np.asarray(cv2.imdecode(buf, flag), dtype=np.uint8).reshape(image.shape)
    if out is image:
        out = image.copy()
    return out


# --------------------------------------------------------------------------------------------------
# Texture synthesis helpers
# --------------------------------------------------------------------------------------------------


def _value_noise(rng: np.random.Generator, shape: tuple[int, int], cell_px: float) -> Float32Array:
    """Smooth zero-mean unit-std noise with features of about cell_px pixels (cubic-interpolated grid)."""
    h, w = shape
    if cell_px < 1.5:
        white = rng.standard_normal((h, w)).astype(np.float32)
        out = np.asarray(cv2.GaussianBlur(white, (0, 0), 0.6), dtype=np.float32)
    else:
        gh, gw = math.ceil(h / cell_px) + 3, math.ceil(w / cell_px) + 3
        grid = rng.standard_normal((gh, gw)).astype(np.float32)
        big = np.asarray(
            cv2.resize(grid, (round(gw * cell_px), round(gh * cell_px)), interpolation=cv2.INTER_CUBIC),
            dtype=np.float32,
        )
        o = round(cell_px)
        out = big[o : o + h, o : o + w]
    out = out - out.mean()
    return np.asarray(out / (out.std() + 1e-6), dtype=np.float32)


def _divisors(n: int) -> list[int]:
    small = [d for d in range(1, math.isqrt(n) + 1) if n % d == 0]
    return sorted(set(small + [n // d for d in small]))


def _periodic_value_noise(rng: np.random.Generator, shape: tuple[int, int], cell_px: float) -> Float32Array:
    """Like _value_noise but exactly periodic along x (the cell snaps to a divisor of the width)."""
    h, w = shape
    cell = min(_divisors(w), key=lambda d: abs(math.log(d / max(cell_px, 1.0))))
    gw, gh = w // cell, math.ceil(h / cell) + 3
    grid = rng.standard_normal((gh, gw)).astype(np.float32)
    pad = 2
    grid = np.concatenate([grid[:, -pad:], grid, grid[:, :pad]], axis=1)
    # An integer zoom is shift-equivariant, so the wrapped grid gives a seamless tile along x.
    big = np.asarray(
        cv2.resize(grid, (grid.shape[1] * cell, gh * cell), interpolation=cv2.INTER_CUBIC), dtype=np.float32
    )
    out = np.ascontiguousarray(big[cell : cell + h, pad * cell : pad * cell + w])
    # Statistics from a subsample: tiles run to tens of megapixels and these are only normalisers.
    sub = out[::7, ::7]
    out -= np.float32(sub.mean())
    out *= np.float32(1.0 / (float(sub.std()) + 1e-6))
    return out


def _periodic_noise_1d(rng: np.random.Generator, n: int, cell: float) -> FloatArray:
    """Exactly periodic smooth 1-D noise (Gaussian low-pass in the Fourier domain), unit std."""
    spec = np.fft.rfft(rng.standard_normal(n))
    freqs = np.fft.rfftfreq(n)
    spec *= np.exp(-0.5 * (freqs * cell * 2.0) ** 2)
    out = np.fft.irfft(spec, n)
    return np.asarray((out - out.mean()) / (out.std() + 1e-9), dtype=np.float64)


def _layer_profile(
    rng: np.random.Generator, t: Float32Array, mean_thickness_mm: float, soften_mm: float
) -> Float32Array:
    """Random sedimentary layering: piecewise-constant unit values along t (mm), edges softened."""
    lo, hi = float(t.min()) - 1.0, float(t.max()) + 1.0
    step = 0.2
    grid = np.arange(lo, hi, step)
    n_layers = int((hi - lo) / mean_thickness_mm * 3) + 4
    bounds = lo + np.cumsum(rng.exponential(mean_thickness_mm, n_layers))
    values = rng.standard_normal(n_layers + 1)
    profile = values[np.searchsorted(bounds, grid)].astype(np.float32).reshape(1, -1)
    profile = np.asarray(cv2.GaussianBlur(profile, (0, 0), max(soften_mm / step, 0.5)), dtype=np.float32)
    flat = np.interp(t.ravel(), grid, profile.ravel())
    return flat.reshape(t.shape).astype(np.float32)


class _PhotoBank:
    """Real photo textures shipped offline with scikit-image, high-passed and normalised once.

    scikit-image is a dev dependency only: without it the textures are purely procedural.
    """

    NAMES = ("gravel.png", "moon.png", "grass.png")

    def __init__(self, enabled: bool = True) -> None:
        self.photos: dict[str, Float32Array] = {}
        if not enabled:
            return
        spec = importlib.util.find_spec("skimage")
        if spec is None or not spec.submodule_search_locations:
            return
        data_dir = Path(next(iter(spec.submodule_search_locations))) / "data"
        for name in self.NAMES:
            img = cv2.imread(str(data_dir / name), cv2.IMREAD_GRAYSCALE)
            if img is None:
                continue
            f = np.asarray(img, dtype=np.float32)
            f = f - np.asarray(cv2.GaussianBlur(f, (0, 0), 24.0), dtype=np.float32)
            self.photos[name] = np.asarray(f / (f.std() + 1e-6), dtype=np.float32)

    def layer(
        self, rng: np.random.Generator, name: str, shape: tuple[int, int], photo_px_per_px: float
    ) -> Float32Array | None:
        """A randomly rotated, scaled and shifted view of one photo, mirror-tiled to any size."""
        photo = self.photos.get(name)
        if photo is None:
            return None
        h, w = shape
        ph, pw = photo.shape
        ang = math.radians(rng.uniform(0.0, 360.0))
        s = photo_px_per_px
        c, si = math.cos(ang) * s, math.sin(ang) * s
        cx, cy = rng.uniform(0, pw), rng.uniform(0, ph)
        # dst -> src: rotate/scale about the output centre, land on a random photo point.
        m = np.array(
            [
                [c, -si, cx - c * w / 2.0 + si * h / 2.0],
                [si, c, cy - si * w / 2.0 - c * h / 2.0],
            ]
        )
        if rng.random() < 0.5:
            m[:, 0] = -m[:, 0]
            m[:, 2] += m[:, 0] * -w
        out = cv2.warpAffine(
            photo, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT_101
        )
        return np.asarray(out, dtype=np.float32)


def _draw_layer(shape: tuple[int, int]) -> Float32Array:
    return np.zeros(shape, dtype=np.float32)


def _fixed_point(points: FloatArray) -> npt.NDArray[np.int32]:
    """Polygon vertices for cv2.fillPoly with _SHIFT fractional bits."""
    return np.round(points * _SHIFT_SCALE).astype(np.int32)


def _pt(x: float, y: float) -> tuple[int, int]:
    return round(x * _SHIFT_SCALE), round(y * _SHIFT_SCALE)


# --------------------------------------------------------------------------------------------------
# Rocks
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Rock:
    """A rigid flat-ish rock: outline and texture in its local frame (mm).

    outline_mm is (N, 2), counter-clockwise in the local (x, y) axes (positive shoelace area).
    texture covers the outline's bounding box; its pixel (0, 0) centre sits at texture_origin_mm and
    pixel (row i, column j) at texture_origin_mm + (j, i) / texture_px_per_mm. gloss scales the
    view-dependent highlight; None takes the kind's default (coal is glossier than gangue).
    """

    rock_id: int
    kind: ObjectKind
    outline_mm: FloatArray
    texture: Image
    texture_px_per_mm: float
    texture_origin_mm: tuple[float, float]
    gloss: float | None = None

    def __post_init__(self) -> None:
        outline = np.array(self.outline_mm, dtype=np.float64).reshape(-1, 2)
        tex = np.ascontiguousarray(self.texture, dtype=np.uint8)
        if outline.shape[0] < 3 or _polygon_area(outline) <= 0:
            raise ValueError("a rock outline needs at least 3 points, counter-clockwise")
        if tex.ndim != 3 or tex.shape[2] != 3:
            raise ValueError(f"texture must be HxWx3 BGR uint8, got {tex.shape}")
        if self.kind not in _KIND_CODE:
            raise ValueError(f"unknown rock kind {self.kind!r}")
        if self.gloss is not None and self.gloss < 0:
            raise ValueError("gloss must be >= 0")
        outline.setflags(write=False)
        tex.setflags(write=False)
        object.__setattr__(self, "outline_mm", outline)
        object.__setattr__(self, "texture", tex)

    @property
    def size_mm(self) -> float:
        """Length of the minimum-area rectangle of the outline."""
        return outline_rect(self.outline_mm)[1][0]

    def local_from_texture(self) -> FloatArray:
        """3x3: texture pixel (x=column, y=row) -> local mm."""
        s = 1.0 / self.texture_px_per_mm
        ox, oy = self.texture_origin_mm
        return np.array([[s, 0.0, ox], [0.0, s, oy], [0.0, 0.0, 1.0]])

    @cached_property
    def mip_levels(self) -> tuple[tuple[Image, FloatArray], ...]:
        """The texture and successive 2x area-averaged reductions, each with its local_from_texture."""
        levels = [(self.texture, self.local_from_texture())]
        while len(levels) < 5 and min(levels[-1][0].shape[:2]) >= 16:
            prev, prev_m = levels[-1]
            th, tw = prev.shape[:2]
            nw, nh = (tw + 1) // 2, (th + 1) // 2
            small = np.asarray(cv2.resize(prev, (nw, nh), interpolation=cv2.INTER_AREA), dtype=np.uint8)
            small.setflags(write=False)
            sx, sy = nw / tw, nh / th
            # New pixel centre c sits at old pixel coordinate (c + 0.5) / s - 0.5.
            old_from_new = np.array([[1.0 / sx, 0.0, 0.5 / sx - 0.5], [0.0, 1.0 / sy, 0.5 / sy - 0.5], [0.0, 0.0, 1.0]])
            levels.append((small, prev_m @ old_from_new))
        return tuple(levels)

    def outline_world(self, pose: Pose2D) -> FloatArray:
        return pose.transform(self.outline_mm)

    @property
    def gloss_value(self) -> float:
        return _GLOSS[self.kind] if self.gloss is None else float(self.gloss)

    def with_texture(self, texture: Image, gloss: float | None = None) -> Rock:
        """The same rock (id, outline, texture frame) with another texture, e.g. dusted or wet."""
        return Rock(
            rock_id=self.rock_id,
            kind=self.kind,
            outline_mm=self.outline_mm,
            texture=texture,
            texture_px_per_mm=self.texture_px_per_mm,
            texture_origin_mm=self.texture_origin_mm,
            gloss=self.gloss if gloss is None else gloss,
        )

    def texture_mask(self) -> Image:
        """255 inside the outline, in texture pixels."""
        h, w = self.texture.shape[:2]
        ox, oy = self.texture_origin_mm
        pts = (self.outline_mm - (ox, oy)) * self.texture_px_per_mm
        mask = np.zeros((h, w), dtype=np.uint8)
        cv2.fillPoly(mask, [_fixed_point(pts)], 255, cv2.LINE_8, _SHIFT)
        return mask


def _rock_outline(rng: np.random.Generator, size_mm: float, aspect: float, n: int = 160) -> FloatArray:
    """Irregular, mostly convex blob with a few flat fracture faces, long axis along x."""
    phi = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    r = np.ones(n)
    for k in range(2, 9):
        r += rng.uniform(0.0, 0.16) / k**1.3 * np.cos(k * phi + rng.uniform(0.0, 2.0 * math.pi))
    # Fracture faces: clip the radius by a few random half-planes (flat sides, blunt corners).
    for _ in range(int(rng.integers(3, 8))):
        a = rng.uniform(0.0, 2.0 * math.pi)
        d = rng.uniform(0.78, 0.97) * float(r.mean())
        cos_d = np.cos(phi - a)
        cut = cos_d > 1e-6
        r[cut] = np.minimum(r[cut], d / cos_d[cut])
    stretch = math.sqrt(aspect)
    pts = np.column_stack([r * np.cos(phi) * stretch, r * np.sin(phi) / stretch])
    # Cuts and harmonics change the elongation: turn the bounding rectangle's long side onto x and
    # re-stretch until its length/width matches the requested aspect (a few rounds converge).
    for _ in range(4):
        (cx, cy), (length, width), angle = outline_rect(pts)
        t = math.radians(-angle)
        rot = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
        pts = (pts - (cx, cy)) @ rot.T
        f = math.sqrt(aspect / (length / width))
        pts[:, 0] *= f
        pts[:, 1] /= f
    pts *= size_mm / outline_rect(pts)[1][0]
    cx, cy = _polygon_centroid(pts)
    pts -= (cx, cy)
    return np.asarray(pts, dtype=np.float64)


def _random_polygon(rng: np.random.Generator, centre: tuple[float, float], radius: float) -> FloatArray:
    """A small irregular convex polygon (4-7 vertices) around centre."""
    n = int(rng.integers(4, 8))
    angles = np.sort(rng.uniform(0.0, 2.0 * math.pi, n))
    radii = radius * rng.uniform(0.55, 1.0, n)
    pts = np.column_stack([centre[0] + radii * np.cos(angles), centre[1] + radii * np.sin(angles)])
    hull = np.asarray(cv2.convexHull(pts.astype(np.float32)), dtype=np.float64).reshape(-1, 2)
    return hull


def _texture_grid(shape: tuple[int, int], ppm: float) -> tuple[Float32Array, Float32Array]:
    h, w = shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    return xs / np.float32(ppm), ys / np.float32(ppm)


def _random_walk(
    rng: np.random.Generator,
    start: tuple[float, float],
    heading: float,
    length: float,
    step: float,
    jitter: float,
) -> FloatArray:
    n = max(2, int(length / step))
    headings = heading + np.cumsum(rng.normal(0.0, jitter, n))
    steps = np.column_stack([np.cos(headings), np.sin(headings)]) * step
    return np.asarray(np.vstack([start, start + np.cumsum(steps, axis=0)]), dtype=np.float64)


def _gangue_texture(
    rng: np.random.Generator, shape: tuple[int, int], ppm: float, size_mm: float, photos: _PhotoBank
) -> Float32Array:
    """Grey banded sandstone/mudstone: layers, grains, mottling, cracks and calcite veins (BGR float)."""
    h, w = shape
    xs, ys = _texture_grid(shape, ppm)
    base = rng.uniform(80.0, 135.0)
    # Bedding: layers along a random direction, warped so they undulate.
    a = rng.uniform(0.0, math.pi)
    warp = _value_noise(rng, shape, 40.0 * ppm) * np.float32(rng.uniform(2.0, 8.0))
    t = xs * np.float32(math.cos(a)) + ys * np.float32(math.sin(a)) + warp
    bands = _layer_profile(rng, t, rng.uniform(3.0, 12.0), rng.uniform(0.2, 1.0)) * np.float32(rng.uniform(14, 30))
    bands += _layer_profile(rng, t, rng.uniform(0.8, 2.0), 0.15) * np.float32(rng.uniform(5, 10))
    lum = np.full(shape, base, dtype=np.float32) + bands
    # Mottling (weathering, iron staining) at two scales.
    lum += _value_noise(rng, shape, rng.uniform(8.0, 18.0) * ppm) * np.float32(rng.uniform(8, 16))
    lum += _value_noise(rng, shape, rng.uniform(2.0, 5.0) * ppm) * np.float32(rng.uniform(5, 9))
    # Grains: a real gravel photo and a stipple of drawn grains.
    gravel = photos.layer(rng, "gravel.png", shape, rng.uniform(0.9, 1.8))
    if gravel is not None:
        lum += gravel * np.float32(rng.uniform(18.0, 30.0))
    coarse = photos.layer(rng, "gravel.png", shape, rng.uniform(0.45, 0.7))  # a second, coarser grain
    if coarse is not None:
        lum += coarse * np.float32(rng.uniform(8.0, 14.0))
    moon = photos.layer(rng, "moon.png", shape, rng.uniform(0.5, 1.0))
    if moon is not None:
        lum += moon * np.float32(rng.uniform(5.0, 10.0))
    marks = _draw_layer(shape)
    area = h * w / ppm**2
    for _ in range(int(area * rng.uniform(0.02, 0.05))):
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        radius = round(math.exp(rng.uniform(math.log(0.4), math.log(2.0))) * ppm * _SHIFT_SCALE)
        cv2.circle(marks, _pt(x, y), radius, float(rng.normal(0.0, 45.0)), -1, cv2.LINE_8, _SHIFT)
    # Clasts: angular pebbles and mud flakes a few mm across, lighter or darker than the matrix.
    for _ in range(int(area * rng.uniform(0.005, 0.012))):
        poly = _random_polygon(rng, (rng.uniform(0, w), rng.uniform(0, h)), rng.uniform(1.0, 4.5) * ppm)
        value = float(rng.choice([-1.0, 1.0]) * rng.uniform(20.0, 50.0))
        cv2.fillConvexPoly(marks, _fixed_point(poly), value, cv2.LINE_8, _SHIFT)
    # Cracks (dark, branching random walks) and calcite veins (bright, straighter).
    for _ in range(int(rng.integers(2, 6))):
        start = (rng.uniform(0, w), rng.uniform(0, h))
        walk = _random_walk(
            rng, start, rng.uniform(0, 2 * math.pi), rng.uniform(0.2, 0.8) * size_mm * ppm, 2.0 * ppm, 0.35
        )
        cv2.polylines(
            marks,
            [np.round(walk * _SHIFT_SCALE).astype(np.int32)],
            False,
            -float(rng.uniform(35.0, 70.0)),
            int(rng.integers(1, 3)),
            cv2.LINE_8,
            _SHIFT,
        )
        if rng.random() < 0.6 and len(walk) > 4:
            j = int(rng.integers(1, len(walk) - 1))
            branch = _random_walk(
                rng,
                (float(walk[j, 0]), float(walk[j, 1])),
                rng.uniform(0, 2 * math.pi),
                rng.uniform(0.1, 0.3) * size_mm * ppm,
                1.5 * ppm,
                0.4,
            )
            cv2.polylines(
                marks,
                [np.round(branch * _SHIFT_SCALE).astype(np.int32)],
                False,
                -float(rng.uniform(25.0, 50.0)),
                1,
                cv2.LINE_8,
                _SHIFT,
            )
    for _ in range(int(rng.integers(0, 3))):
        start = (rng.uniform(0, w), rng.uniform(0, h))
        walk = _random_walk(
            rng, start, rng.uniform(0, 2 * math.pi), rng.uniform(0.3, 1.0) * size_mm * ppm, 3.0 * ppm, 0.12
        )
        cv2.polylines(
            marks,
            [np.round(walk * _SHIFT_SCALE).astype(np.int32)],
            False,
            float(rng.uniform(40.0, 80.0)),
            int(rng.integers(2, 5)),
            cv2.LINE_8,
            _SHIFT,
        )
    lum += np.asarray(cv2.GaussianBlur(marks, (0, 0), 0.6), dtype=np.float32)
    # Colour: a per-rock tint plus faint chroma mottling.
    tint = np.array(
        [(0.96, 0.99, 1.04), (0.98, 1.01, 0.99), (1.0, 1.0, 1.0), (1.03, 1.0, 0.97), (0.95, 0.98, 1.05)][
            int(rng.integers(0, 5))
        ],
        dtype=np.float32,
    )
    chroma = _value_noise(rng, shape, 25.0 * ppm) * np.float32(0.012)
    bgr = np.empty((h, w, 3), dtype=np.float32)
    for ch in range(3):
        sign = np.float32(1.0 if ch == 2 else -0.5)
        bgr[:, :, ch] = lum * tint[ch] * (1.0 + sign * chroma)
    return bgr


def _coal_texture(
    rng: np.random.Generator, shape: tuple[int, int], ppm: float, size_mm: float, photos: _PhotoBank
) -> Float32Array:
    """Dark glossy coal: facets, conchoidal fracture ridges, cleats, bright/dull bands, specular flecks."""
    h, w = shape
    xs, ys = _texture_grid(shape, ppm)
    base = rng.uniform(32.0, 52.0)
    lum = np.full(shape, base, dtype=np.float32)
    # Planar facets (Voronoi cells), each tilted a little so it catches the light differently.
    area = h * w / ppm**2
    facet_mm = rng.uniform(12.0, 26.0)
    n_facets = max(6, int(area / facet_mm**2))
    sx = rng.uniform(0, w, n_facets)
    sy = rng.uniform(0, h, n_facets)
    src = np.ones(shape, dtype=np.uint8)
    src[sy.astype(int).clip(0, h - 1), sx.astype(int).clip(0, w - 1)] = 0
    _, labels = cv2.distanceTransformWithLabels(src, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    labels = np.asarray(labels, dtype=np.int64)
    seed_labels = labels[sy.astype(int).clip(0, h - 1), sx.astype(int).clip(0, w - 1)]
    n_lab = int(labels.max()) + 1
    off, gx, gy, cx, cy = (np.zeros(n_lab, dtype=np.float32) for _ in range(5))
    # A few glassy (vitrain) facets stand out brighter than the rest.
    glassy = rng.random(n_facets) < 0.2
    off[seed_labels] = rng.normal(0.0, 18.0, n_facets) + glassy * rng.uniform(20.0, 45.0, n_facets)
    gx[seed_labels] = rng.normal(0.0, 0.8, n_facets)
    gy[seed_labels] = rng.normal(0.0, 0.8, n_facets)
    cx[seed_labels] = sx / ppm
    cy[seed_labels] = sy / ppm
    lum += off[labels] + gx[labels] * (xs - cx[labels]) + gy[labels] * (ys - cy[labels])
    edges = (labels != np.roll(labels, 1, axis=0)) | (labels != np.roll(labels, 1, axis=1))
    lum += np.asarray(cv2.GaussianBlur(edges.astype(np.float32), (0, 0), 0.7), dtype=np.float32) * np.float32(
        rng.uniform(6.0, 14.0)
    )
    # Bright (vitrain) and dull (durain) bands along the bedding.
    a = rng.uniform(0.0, math.pi)
    t = xs * np.float32(math.cos(a)) + ys * np.float32(math.sin(a))
    t += _value_noise(rng, shape, 30.0 * ppm) * np.float32(rng.uniform(1.0, 4.0))
    lum += _layer_profile(rng, t, rng.uniform(2.0, 6.0), 0.2) * np.float32(rng.uniform(10.0, 18.0))
    marks = _draw_layer(shape)
    # Conchoidal fractures: nested arcs, each a bright ridge with a dark trough just outside.
    for _ in range(int(rng.integers(3, 8))):
        cxp, cyp = rng.uniform(-0.1 * w, 1.1 * w), rng.uniform(-0.1 * h, 1.1 * h)
        radius = rng.uniform(3.0, 12.0) * ppm
        ecc = rng.uniform(0.55, 1.0)
        rot = rng.uniform(0.0, 360.0)
        start = rng.uniform(0.0, 360.0)
        span = rng.uniform(70.0, 220.0)
        ridge = float(rng.uniform(22.0, 40.0))
        for _ in range(int(rng.integers(3, 8))):
            axes = (round(radius), round(radius * ecc))
            centre = (round(cxp), round(cyp))
            cv2.ellipse(marks, centre, axes, rot, start, start + span, ridge, 2, cv2.LINE_8)
            axes_out = (round(radius + 2), round(radius * ecc + 2))
            cv2.ellipse(marks, centre, axes_out, rot, start, start + span, -0.6 * ridge, 2, cv2.LINE_8)
            radius += rng.uniform(1.5, 5.0) * ppm
            start += rng.uniform(-15.0, 15.0)
            span *= rng.uniform(0.9, 1.1)
    # Cleats: two nearly orthogonal families of short thin cracks.
    c_ang = rng.uniform(0.0, math.pi)
    for fam in range(2):
        ang = c_ang + fam * math.pi / 2 + rng.normal(0.0, 0.08)
        d = np.array([math.cos(ang), math.sin(ang)])
        nrm = np.array([-d[1], d[0]])
        spacing = rng.uniform(5.0, 14.0) * ppm
        span_px = math.hypot(w, h)
        mid = np.array([w / 2.0, h / 2.0])
        for k in np.arange(-span_px / 2, span_px / 2, spacing):
            if rng.random() < 0.35:
                continue
            s0 = rng.uniform(-span_px / 2, span_px / 2)
            s1 = s0 + rng.uniform(8.0, 40.0) * ppm
            p0 = mid + nrm * k + d * s0
            p1 = mid + nrm * k + d * s1
            cv2.line(marks, _pt(*p0), _pt(*p1), -float(rng.uniform(8.0, 18.0)), 1, cv2.LINE_8, _SHIFT)
    # Specular facets: small planes that mirror the light (the sparkle of a coal surface), in clusters.
    for _ in range(int(area * rng.uniform(0.008, 0.014))):
        fx, fy = rng.uniform(0, w), rng.uniform(0, h)
        spread = rng.uniform(2.0, 7.0) * ppm
        for _ in range(1 + int(rng.poisson(2.5))):
            at = (fx + rng.normal(0.0, spread), fy + rng.normal(0.0, spread))
            radius = math.exp(rng.uniform(math.log(1.0), math.log(4.0))) * ppm
            glint = float(min(12.0 + rng.exponential(35.0), 170.0))  # mostly a dull sheen, a few mirrors
            cv2.fillConvexPoly(marks, _fixed_point(_random_polygon(rng, at, radius)), glint, cv2.LINE_8, _SHIFT)
    # Specular flecks: glints of vitrinite and pyrite, clustered along the cleats, mostly dim.
    fleck_ang = math.degrees(c_ang)
    for _ in range(int(area * rng.uniform(0.003, 0.006))):
        fx, fy = rng.uniform(0, w), rng.uniform(0, h)
        spread = rng.uniform(1.5, 6.0) * ppm
        for _ in range(1 + int(rng.poisson(3.0))):
            x, y = fx + rng.normal(0.0, spread), fy + rng.normal(0.0, spread)
            ax = math.exp(rng.uniform(math.log(0.3), math.log(2.0))) * ppm  # log-uniform: many small
            axes = (max(1, round(ax)), max(1, round(ax * rng.uniform(0.3, 1.0))))
            glint = float(min(25.0 + rng.exponential(45.0), 180.0))
            ang = fleck_ang + rng.normal(0.0, 20.0)
            cv2.ellipse(marks, (round(x), round(y)), axes, ang, 0, 360, glint, -1, cv2.LINE_8)
    lum += np.asarray(cv2.GaussianBlur(marks, (0, 0), 0.6), dtype=np.float32)
    # Fine structure, kept low in contrast: coal is dark.
    lum += _value_noise(rng, shape, 1.0) * np.float32(1.5)
    lum += _value_noise(rng, shape, rng.uniform(1.0, 2.5) * ppm) * np.float32(rng.uniform(2.0, 4.0))
    gravel = photos.layer(rng, "gravel.png", shape, rng.uniform(0.7, 1.6))
    if gravel is not None:
        lum += gravel * np.float32(rng.uniform(10.0, 16.0))
    moon = photos.layer(rng, "moon.png", shape, rng.uniform(0.5, 1.0))
    if moon is not None:  # pits and pores
        lum += moon * np.float32(rng.uniform(8.0, 12.0))
    grass = photos.layer(rng, "grass.png", shape, rng.uniform(0.5, 1.0))
    if grass is not None:
        lum += grass * np.float32(rng.uniform(1.5, 3.0))
    tint = np.array([1.06, 1.01, 0.96], dtype=np.float32) * np.float32(rng.uniform(0.97, 1.03))
    return np.asarray(lum[:, :, None] * tint[None, None, :], dtype=np.float32)


def _shade(bgr: Float32Array, mask: Image, ppm: float, size_mm: float, rng: np.random.Generator) -> Float32Array:
    """Brighter centre, darker rim: the rock's curvature towards the belt under diffuse light."""
    dist = np.asarray(cv2.distanceTransform(mask, cv2.DIST_L2, 5), dtype=np.float32) / np.float32(ppm)
    rim_width = np.float32(rng.uniform(0.08, 0.16) * size_mm)
    rim = np.float32(rng.uniform(0.5, 0.7))
    peak = float(dist.max()) + 1e-6
    shade = rim + (1.0 - rim) * (1.0 - np.exp(-dist / rim_width))
    shade *= 1.0 + np.float32(rng.uniform(0.05, 0.15)) * (dist / np.float32(peak))
    return np.asarray(bgr * shade[:, :, None], dtype=np.float32)


class RockFactory:
    """Makes unique rocks; a rock depends only on (seed, kind, rock_id), not on the call order."""

    def __init__(self, seed: int, texture_px_per_mm: float = 3.0, use_photos: bool = True) -> None:
        if seed < 0:
            raise ValueError("seed must be >= 0")
        if texture_px_per_mm <= 0:
            raise ValueError("texture_px_per_mm must be positive")
        self.seed = int(seed)
        self.texture_px_per_mm = float(texture_px_per_mm)
        self._photos = _PhotoBank(enabled=use_photos)

    def make(self, kind: RockKind, rock_id: int, size_mm: float | None = None, aspect: float | None = None) -> Rock:
        """A rock of the given kind.

        size_mm is the long side of its minimum-area rectangle (default: drawn from 70..190 mm; belt rocks
        are 60..220 mm); aspect is that rectangle's length / width (default: drawn from 1.05..1.8).
        """
        if kind not in ("coal", "gangue"):
            raise ValueError(f"unknown rock kind {kind!r} (coal or gangue; foreign objects: make_foreign_object)")
        if rock_id < 0:
            raise ValueError("rock_id must be >= 0")
        rng = np.random.default_rng([self.seed, _KIND_CODE[kind], int(rock_id)])
        size = float(rng.uniform(70.0, 190.0) if size_mm is None else size_mm)
        if not 20.0 <= size <= 400.0:
            raise ValueError(f"size_mm {size} is outside 20..400 mm")
        elong = float(rng.uniform(1.05, 1.8) if aspect is None else aspect)
        outline = _rock_outline(rng, size, elong)
        ppm = self.texture_px_per_mm
        margin = 2.0  # mm of texture beyond the outline, so bilinear sampling at the edge stays on rock
        lo = outline.min(axis=0) - margin
        hi = outline.max(axis=0) + margin
        w = math.ceil((hi[0] - lo[0]) * ppm) + 1
        h = math.ceil((hi[1] - lo[1]) * ppm) + 1
        shape = (h, w)
        maker = _coal_texture if kind == "coal" else _gangue_texture
        bgr = maker(rng, shape, ppm, size, self._photos)
        mask = np.zeros(shape, dtype=np.uint8)
        tex_pts = (outline - lo) * ppm
        cv2.fillPoly(mask, [np.round(tex_pts * _SHIFT_SCALE).astype(np.int32)], 255, cv2.LINE_8, _SHIFT)
        bgr = _shade(bgr, mask, ppm, size, rng)
        texture = np.clip(bgr, 0.0, 255.0).astype(np.uint8)
        return Rock(
            rock_id=int(rock_id),
            kind=kind,
            outline_mm=outline,
            texture=texture,
            texture_px_per_mm=ppm,
            texture_origin_mm=(float(lo[0]), float(lo[1])),
        )


# --------------------------------------------------------------------------------------------------
# Belt
# --------------------------------------------------------------------------------------------------


class BeltTexture:
    """Dark rubber belt surface, periodic along travel, fixed to the belt.

    Tile column c covers belt coordinate u in [c, c+1) / px_per_mm (u = mm along the belt), row r covers
    y in -width/2 + [r, r+1) / px_per_mm. At belt offset B (mm travelled) the world point x shows belt
    coordinate u = x - B, so the surface moves towards +x with B. Across the belt the tile wraps too
    (a seam at +-width/2, outside any normal view).
    """

    def __init__(self, seed: int, px_per_mm: float = 2.0, period_mm: float = 4000.0, width_mm: float = 1200.0):
        if px_per_mm <= 0 or period_mm <= 0 or width_mm <= 0:
            raise ValueError("px_per_mm, period_mm and width_mm must be positive")
        # Multiples of 16 px keep the 2x/4x mip levels exact, and noise cells divide the period.
        w = max(16, round(period_mm * px_per_mm / 16) * 16)
        h = max(16, round(width_mm * px_per_mm / 16) * 16)
        self.px_per_mm = float(px_per_mm)
        self.period_mm = w / self.px_per_mm
        self.width_mm = h / self.px_per_mm
        tile = _make_belt_tile(np.random.default_rng([int(seed), 77]), (h, w), self.px_per_mm)
        tile.setflags(write=False)
        levels: list[tuple[float, Image]] = [(self.px_per_mm, tile)]
        for _ in range(2):
            prev_ppm, prev = levels[-1]
            half = np.asarray(
                cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA),
                dtype=np.uint8,
            )
            half.setflags(write=False)
            levels.append((prev_ppm / 2.0, half))
        self._levels = levels

    @property
    def tile(self) -> Image:
        """Full-resolution tile (read-only)."""
        return self._levels[0][1]

    def _level_for(self, px_per_mm: float) -> tuple[float, Image]:
        # Coarsest level still at least 0.8x the camera's sampling rate: avoids aliasing on far cameras.
        chosen = self._levels[0]
        for level in self._levels:
            if level[0] >= 0.8 * px_per_mm:
                chosen = level
        return chosen

    def tile_from_world(self, belt_offset_mm: float, px_per_mm: float) -> FloatArray:
        """3x3: world mm -> tile pixel of a level sampled at px_per_mm, at the given belt offset."""
        b = math.fmod(belt_offset_mm, self.period_mm)  # keeps remap coordinates small
        s = px_per_mm
        return np.array([[s, 0.0, -s * b - 0.5], [0.0, s, s * self.width_mm / 2.0 - 0.5], [0.0, 0.0, 1.0]])

    def render(self, camera: CameraModel, belt_offset_mm: float) -> Image:
        """The bare belt as seen by camera (BGR uint8, a new array)."""
        ppm, tile = self._level_for(camera.px_per_mm_at(camera.centre_world()))
        m = self.tile_from_world(belt_offset_mm, ppm) @ camera.homography_world_from_img
        out = cv2.warpPerspective(
            tile,
            m,
            camera.image_size,
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_WRAP,
        )
        return np.asarray(out, dtype=np.uint8)


def _draw_wrapped(width: int, x_lo: float, x_hi: float, draw: Callable[[float], None]) -> None:
    """Draw at x offset 0 and again shifted by one period where the primitive crosses the seam."""
    draw(0.0)
    if x_lo < 0:
        draw(float(width))
    if x_hi >= width:
        draw(-float(width))


def _periodic_zoom(small: Float32Array, factor: int) -> Float32Array:
    """Upsample a tile that is periodic along x by an integer factor, keeping it seamless."""
    pad = 2
    wrapped = np.concatenate([small[:, -pad:], small, small[:, :pad]], axis=1)
    big = cv2.resize(wrapped, (wrapped.shape[1] * factor, small.shape[0] * factor), interpolation=cv2.INTER_LINEAR)
    return np.ascontiguousarray(np.asarray(big, dtype=np.float32)[:, pad * factor : (pad + small.shape[1]) * factor])


def _make_belt_tile(rng: np.random.Generator, shape: tuple[int, int], ppm: float) -> Image:
    """Rubber belt luminance, then BGR. The tile has tens of megapixels: every full-size pass counts."""
    h, w = shape
    # Rubber texture (~1.5 mm), then dirt mottling at 30 and 150 mm summed on a 1/8 grid and zoomed once.
    lum = _periodic_value_noise(rng, shape, 1.5 * ppm)
    lum *= np.float32(2.0)
    coarse_shape = (h // 8, w // 8)
    coarse = _periodic_value_noise(rng, coarse_shape, 30.0 * ppm / 8) * np.float32(3.0)
    coarse += _periodic_value_noise(rng, coarse_shape, 150.0 * ppm / 8) * np.float32(3.0)
    coarse += np.float32(rng.uniform(36.0, 48.0))
    lum += _periodic_zoom(coarse, 8)
    # Pixel-level grain from raw generator bytes (white noise is periodic anyway), added in place.
    cv2.add(lum, _gaussian_noise(rng, shape, 3.0), dst=lum, dtype=cv2.CV_32F)
    lum -= np.float32(128.0)
    # Longitudinal wear lines: narrow bands along x whose strength varies along the belt.
    rows = np.arange(h, dtype=np.float32)
    for _ in range(int(rng.integers(2, 5))):
        y0 = rng.uniform(0.1 * h, 0.9 * h)
        sigma = rng.uniform(1.0, 6.0) * ppm
        amp = rng.choice([-1.0, 1.0]) * rng.uniform(4.0, 9.0)
        profile = np.exp(-0.5 * ((rows - y0) / sigma) ** 2).astype(np.float32)
        along = (1.0 + 0.6 * _periodic_noise_1d(rng, w, 120.0 * ppm)).clip(0.0, None).astype(np.float32)
        lo, hi = max(0, int(y0 - 4 * sigma)), min(h, int(y0 + 4 * sigma) + 1)  # only rows it reaches
        lum[lo:hi] += (np.float32(amp) * profile[lo:hi])[:, None] * along[None, :]
    base = float(np.median(coarse))
    area = (h / ppm) * (w / ppm)
    # Scuffs, slag and dust are opaque: drawn straight into the luminance with absolute grey values.
    for _ in range(int(area * 1.5e-4)):  # scuffs: polished or abraded streaks, mostly along travel
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        half_len = rng.uniform(3.0, 30.0) * ppm
        axes = (max(1, round(half_len)), max(1, round(rng.uniform(0.2, 1.0) * ppm)))
        ang = float(rng.normal(0.0, 10.0))
        val = base + float(rng.uniform(5.0, 16.0) if rng.random() < 0.7 else -rng.uniform(4.0, 8.0))

        def scuff(
            dx: float,
            x: float = x,
            y: float = y,
            axes: tuple[int, int] = axes,
            ang: float = ang,
            val: float = val,
        ) -> None:
            cv2.ellipse(lum, (round(x + dx), round(y)), axes, ang, 0, 360, val, -1, cv2.LINE_8)

        _draw_wrapped(w, x - half_len, x + half_len, scuff)
    specks = [(1.2e-3, True), (2.5e-3, False)]  # (density per mm^2, coal slag?) else rock dust
    for density, is_slag in specks:
        for _ in range(int(area * density)):
            x, y = rng.uniform(0, w), rng.uniform(0, h)
            if is_slag:
                r = min(rng.exponential(0.8) + 0.4, 4.0) * ppm
                val = float(rng.uniform(10.0, 24.0))
            else:
                r = rng.uniform(0.25, 1.0) * ppm
                val = base + float(rng.uniform(12.0, 40.0))

            def speck(dx: float, x: float = x, y: float = y, r: float = r, val: float = val) -> None:
                cv2.circle(lum, _pt(x + dx, y), round(r * _SHIFT_SCALE), val, -1, cv2.LINE_8, _SHIFT)

            _draw_wrapped(w, x - r, x + r, speck)
    # Water stains: darker blotches with a faint lighter tide mark; columns wrap around the seam.
    for _ in range(int(rng.integers(3, 9))):
        size = int(rng.uniform(60.0, 250.0) * ppm)
        pw, ph = size, max(8, int(size * rng.uniform(0.4, 1.0)))
        yy, xx = np.mgrid[0:ph, 0:pw].astype(np.float32)
        rr = ((xx - pw / 2) / (pw / 2)) ** 2 + ((yy - ph / 2) / (ph / 2)) ** 2
        blob = (1.0 - rr + 0.35 * _value_noise(rng, (ph, pw), 15.0 * ppm) > 0.4).astype(np.float32)
        blob = np.asarray(cv2.GaussianBlur(blob, (0, 0), 1.5 * ppm), dtype=np.float32)
        rim = np.abs(np.asarray(cv2.Laplacian(blob, cv2.CV_32F, ksize=5), dtype=np.float32))
        patch = -float(rng.uniform(4.0, 9.0)) * blob + 6.0 * rim / (float(rim.max()) + 1e-6)
        x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, max(1, h - ph)))
        cols = (x0 + np.arange(pw)) % w
        lum[y0 : y0 + ph, :][:, cols] += patch[: min(ph, h - y0)]
    # Soften the drawn edges and the grain a little, in place; GaussianBlur knows no wrap border, so the
    # columns at the seam are redone from a wrapped strip.
    strip = np.concatenate([lum[:, -16:], lum[:, :16]], axis=1)
    cv2.GaussianBlur(lum, (0, 0), 0.6, dst=lum)
    strip = np.asarray(cv2.GaussianBlur(strip, (0, 0), 0.6), dtype=np.float32)
    lum[:, -8:] = strip[:, 8:16]
    lum[:, :8] = strip[:, 16:24]
    tint = 1.0 + rng.normal(0.0, 0.005, 3)
    # convertScaleAbs saturates to uint8; values below 0 cannot occur after the clamp.
    np.maximum(lum, 6.0, out=lum)
    chans = [cv2.convertScaleAbs(lum, alpha=float(tint[c])) for c in range(3)]
    return np.asarray(cv2.merge(chans), dtype=np.uint8)


# --------------------------------------------------------------------------------------------------
# Belt contamination and foreign objects (complex-belt scenes)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Stain:
    """A translucent film fixed to the belt (a water stain, or a film of coal fines), world mm.

    Inside it the belt keeps (1 - depth * tint[c]) of its light per channel; soft_mm blurs the edge.
    gloss > 0 adds the sheen of a wet patch: the reflection of the lamp, which sits elsewhere for each
    camera and exposure, so the two views of one stain differ (a matcher cannot rely on it).
    """

    outline_mm: FloatArray
    depth: float
    soft_mm: float
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gloss: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.depth <= 1.0 or self.soft_mm < 0 or self.gloss < 0:
            raise ValueError("need 0 <= depth <= 1, soft_mm >= 0 and gloss >= 0")


@dataclass(frozen=True, eq=False)
class Particles:
    """Coal slag on the belt, world mm: small discs (fines, grit) and larger angular lumps.

    glint is the chance that a particle catches the light in one exposure (view-dependent as well).
    """

    centres_mm: FloatArray  # (N, 2)
    radii_mm: FloatArray  # (N,)
    grey: FloatArray  # (N,) grey level before lighting
    lumps: tuple[FloatArray, ...] = ()  # polygons, world mm
    lump_grey: tuple[float, ...] = ()
    glint: float = 0.05


@dataclass(frozen=True, eq=False)
class BeltContamination:
    """Everything lying flat on the belt under the rocks: drawn by SceneRenderer after the belt."""

    stains: tuple[Stain, ...] = ()
    particles: tuple[Particles, ...] = ()

    def __add__(self, other: BeltContamination) -> BeltContamination:
        return BeltContamination(self.stains + other.stains, self.particles + other.particles)

    @property
    def empty(self) -> bool:
        return not self.stains and not self.particles

    def draw(
        self, frame: Image, camera: CameraModel, lighting: Lighting, light_dir: float, rng: np.random.Generator
    ) -> None:
        """Draw into frame (BGR uint8, in place) as seen by camera."""
        for stain in self.stains:
            _draw_stain(frame, camera, stain, lighting, light_dir, rng)
        for parts in self.particles:
            _draw_particles(frame, camera, parts, lighting, light_dir, rng)


def _pixel_box(pts: FloatArray, margin: int, shape: tuple[int, ...]) -> tuple[int, int, int, int] | None:
    fh, fw = shape[:2]
    x0 = max(0, math.floor(float(pts[:, 0].min())) - margin)
    y0 = max(0, math.floor(float(pts[:, 1].min())) - margin)
    x1 = min(fw, math.ceil(float(pts[:, 0].max())) + margin + 1)
    y1 = min(fh, math.ceil(float(pts[:, 1].max())) + margin + 1)
    return None if x1 <= x0 or y1 <= y0 else (x0, y0, x1, y1)


def _draw_stain(
    frame: Image, camera: CameraModel, stain: Stain, lighting: Lighting, light_dir: float, rng: np.random.Generator
) -> None:
    pts = camera.world_to_image(stain.outline_mm)
    c_mm = stain.outline_mm.mean(axis=0)
    ppm = camera.px_per_mm_at((float(c_mm[0]), float(c_mm[1])))
    soft = max(0.6, stain.soft_mm * ppm)
    box = _pixel_box(pts, math.ceil(3.0 * soft) + 2, frame.shape)
    # The sheen is drawn for every stain, seen or not, so that the generator's draws do not depend on
    # what lies in view.
    size = pts.max(axis=0) - pts.min(axis=0)
    shift = 0.25 * size * np.array([math.cos(light_dir), math.sin(light_dir)]) + rng.normal(0.0, 0.15, 2) * size
    axes_f = np.maximum(2.0, 0.5 * size * rng.uniform(0.25, 0.7, 2))
    angle = float(rng.uniform(0.0, 180.0))
    amp = stain.gloss * (70.0 + 150.0 * lighting.specular) * float(rng.uniform(0.4, 1.0))
    sub_seed = int(rng.integers(0, 2**31))
    if box is None:
        return
    x0, y0, x1, y1 = box
    h, w = y1 - y0, x1 - x0
    mask = np.zeros((h, w), dtype=np.float32)
    cv2.fillPoly(mask, [_fixed_point(pts - (x0, y0))], 1.0, cv2.LINE_AA, _SHIFT)
    mask = np.asarray(cv2.GaussianBlur(mask, (0, 0), soft), dtype=np.float32)
    roi = frame[y0:y1, x0:x1].astype(np.float32)
    for ch in range(3):
        roi[:, :, ch] *= np.float32(1.0) - np.float32(stain.depth * stain.tint[ch]) * mask
    if amp > 0.0:
        spot = np.zeros((h, w), dtype=np.float32)
        centre = pts.mean(axis=0) - (x0, y0) + shift
        axes = (max(1, round(float(axes_f[0]))), max(1, round(float(axes_f[1]))))
        cv2.ellipse(spot, (round(float(centre[0])), round(float(centre[1]))), axes, angle, 0, 360, 1.0, -1, cv2.LINE_AA)
        spot = np.asarray(cv2.GaussianBlur(spot, (0, 0), 0.35 * min(axes) + 0.5), dtype=np.float32)
        # Small waves break the reflection up.
        ripple = _value_noise(np.random.default_rng(sub_seed), (h, w), max(2.0, 2.0 * ppm))
        sheen = np.float32(amp) * spot * mask * np.clip(np.float32(1.0) + np.float32(0.6) * ripple, 0.0, None)
        roi += sheen[:, :, None]
    frame[y0:y1, x0:x1] = np.clip(roi, 0.0, 255.0).astype(np.uint8)


def _draw_particles(
    frame: Image, camera: CameraModel, parts: Particles, lighting: Lighting, light_dir: float, rng: np.random.Generator
) -> None:
    fh, fw = frame.shape[:2]
    ppm = camera.px_per_mm_at(camera.centre_world())
    n = len(parts.radii_mm)
    # One draw per particle, seen or not: the views stay independent of each other's footprint.
    glints = rng.random(n) < parts.glint
    glint_grey = rng.uniform(60.0, 200.0, n) * (0.5 + lighting.specular)
    toward = np.array([math.cos(light_dir), math.sin(light_dir)])
    if n:
        c = camera.world_to_image(parts.centres_mm)
        r = parts.radii_mm * ppm
        seen = (c[:, 0] > -r - 2) & (c[:, 0] < fw + r + 2) & (c[:, 1] > -r - 2) & (c[:, 1] < fh + r + 2)
        for i in np.flatnonzero(seen):
            g = float(parts.grey[i])
            radius = max(1, round(float(r[i]) * _SHIFT_SCALE))
            cv2.circle(frame, _pt(*c[i]), radius, (g * 1.03, g, g * 0.97), -1, cv2.LINE_AA, _SHIFT)
            if glints[i] and r[i] >= 1.2:
                at = c[i] + 0.4 * r[i] * toward
                v = float(min(255.0, glint_grey[i]))
                cv2.circle(
                    frame, _pt(*at), max(1, round(0.3 * float(r[i]) * _SHIFT_SCALE)), (v, v, v), -1, cv2.LINE_AA, _SHIFT
                )
    for poly, g in zip(parts.lumps, parts.lump_grey, strict=True):
        px = camera.world_to_image(poly)
        if _pixel_box(px, 1, frame.shape) is None:
            continue
        cv2.fillPoly(frame, [_fixed_point(px)], (g * 1.03, g, g * 0.97), cv2.LINE_AA, _SHIFT)
        # A lump's edge facing the light catches a little of it.
        edge = px + 0.8 * toward
        cv2.polylines(frame, [_fixed_point(edge)], True, (g + 25.0,) * 3, 1, cv2.LINE_AA, _SHIFT)


def _blob_outline(rng: np.random.Generator, size_mm: float, aspect: float, n: int = 64) -> FloatArray:
    """Smooth irregular blob (a puddle, a patch), long axis along x, size_mm long, centred, CCW."""
    phi = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    r = np.ones(n)
    for k in range(2, 7):
        r += rng.uniform(0.0, 0.3) / k * np.cos(k * phi + rng.uniform(0.0, 2.0 * math.pi))
    r = np.clip(r, 0.35, None)
    pts = np.column_stack([r * np.cos(phi) * math.sqrt(aspect), r * np.sin(phi) / math.sqrt(aspect)])
    pts *= size_mm / float(pts[:, 0].max() - pts[:, 0].min())
    cx, cy = _polygon_centroid(pts)
    return np.asarray(pts - (cx, cy), dtype=np.float64)


def random_water_stains(
    rng: np.random.Generator, centre_mm: tuple[float, float], spread_mm: float, count: int
) -> BeltContamination:
    """Puddles and wet streaks around centre_mm: dark, translucent, glossy; stretched along travel."""
    stains = []
    for _ in range(count):
        at = np.asarray(centre_mm) + rng.normal(0.0, spread_mm, 2)
        blob = _blob_outline(rng, float(rng.uniform(40.0, 240.0)), float(rng.uniform(1.0, 3.0)))
        blob = Pose2D(float(at[0]), float(at[1]), float(rng.normal(0.0, 20.0))).transform(blob)
        tint = (float(rng.uniform(0.85, 0.95)), float(rng.uniform(0.95, 1.0)), 1.0)  # wet rubber turns bluish-black
        stains.append(
            Stain(
                blob, float(rng.uniform(0.35, 0.65)), float(rng.uniform(1.0, 5.0)), tint, float(rng.uniform(0.5, 1.0))
            )
        )
    return BeltContamination(stains=tuple(stains))


def random_slag(
    rng: np.random.Generator,
    centre_mm: tuple[float, float],
    spread_mm: float,
    region_mm: tuple[float, float],
    patches: int,
) -> BeltContamination:
    """Coal slag: patches of fines (a dull dark film under hundreds of grains), lumps, and sparse grit.

    region_mm is the (x, y) half-size of the area that gets the sparse grit, around centre_mm.
    """
    films, centres, radii = [], [], []
    for _ in range(patches):
        at = np.asarray(centre_mm) + rng.normal(0.0, spread_mm, 2)
        size = float(rng.uniform(60.0, 260.0))
        blob = _blob_outline(rng, size, float(rng.uniform(1.0, 2.5)))
        films.append(
            Stain(
                Pose2D(float(at[0]), float(at[1]), float(rng.uniform(0.0, 180.0))).transform(blob),
                float(rng.uniform(0.15, 0.4)),
                float(rng.uniform(8.0, 25.0)),
            )
        )
        k = int(rng.integers(300, 1200))
        centres.append(at + rng.normal(0.0, size / 3.5, (k, 2)))
        radii.append(np.clip(rng.lognormal(math.log(0.9), 0.6, k), 0.2, 5.0))
    half = np.asarray(region_mm, dtype=np.float64)
    k = int(4e-4 * 4.0 * half[0] * half[1])
    centres.append(np.asarray(centre_mm) + rng.uniform(-1.0, 1.0, (k, 2)) * half)
    radii.append(np.clip(rng.lognormal(math.log(0.5), 0.5, k), 0.2, 2.5))
    all_c = np.concatenate(centres) if centres else np.zeros((0, 2))
    all_r = np.concatenate(radii) if radii else np.zeros(0)
    grey = rng.uniform(10.0, 34.0, len(all_r))
    lumps, lump_grey = [], []
    for _ in range(int(rng.integers(8, 25))):
        at = np.asarray(centre_mm) + rng.normal(0.0, spread_mm, 2)
        lumps.append(_random_polygon(rng, (float(at[0]), float(at[1])), float(rng.uniform(3.0, 14.0))))
        lump_grey.append(float(rng.uniform(14.0, 40.0)))
    parts = Particles(all_c, all_r, grey, tuple(lumps), tuple(lump_grey), glint=float(rng.uniform(0.05, 0.15)))
    return BeltContamination(stains=tuple(films), particles=(parts,))


def dusted(rock: Rock, rng: np.random.Generator, density_per_mm2: float) -> Rock:
    """The rock with coal fines stuck to it (dark grains, some in clusters), inside its outline."""
    tex = np.array(rock.texture, copy=True)
    mask = rock.texture_mask()
    ppm = rock.texture_px_per_mm
    h, w = mask.shape
    area_mm2 = float(np.count_nonzero(mask)) / ppm**2
    n = int(area_mm2 * density_per_mm2)
    clusters = rng.uniform((0.0, 0.0), (w, h), (max(1, n // 60), 2))
    pick = rng.integers(0, len(clusters), n)
    xy = np.where(
        (rng.random(n) < 0.5)[:, None],
        rng.uniform((0.0, 0.0), (w, h), (n, 2)),
        clusters[pick] + rng.normal(0.0, 6.0 * ppm, (n, 2)),
    )
    radii = np.clip(rng.lognormal(math.log(0.35), 0.6, n), 0.15, 2.0) * ppm
    grey = rng.uniform(10.0, 34.0, n)
    for (x, y), r, g in zip(xy, radii, grey, strict=True):
        xi, yi = int(x), int(y)
        if 0 <= xi < w and 0 <= yi < h and mask[yi, xi]:
            cv2.circle(
                tex, _pt(float(x), float(y)), max(1, round(float(r) * _SHIFT_SCALE)), (g, g, g), -1, cv2.LINE_AA, _SHIFT
            )
    return rock.with_texture(tex)


def wetted(rock: Rock, darken: float = 0.75, gloss_factor: float = 2.5) -> Rock:
    """The rock wet: darker, a little more contrast, and glossier."""
    f = rock.texture.astype(np.float32) / np.float32(255.0)
    tex = np.clip(np.float32(255.0 * darken) * f ** np.float32(1.15), 0.0, 255.0).astype(np.uint8)
    return rock.with_texture(tex, gloss=rock.gloss_value * gloss_factor)


ForeignMaterial = Literal["wood", "rubber", "metal", "plastic"]
FOREIGN_MATERIALS: tuple[ForeignMaterial, ...] = ("wood", "rubber", "metal", "plastic")
_FOREIGN_GLOSS: dict[str, float] = {"wood": 0.2, "rubber": 0.15, "metal": 2.0, "plastic": 0.9}


def _densify(poly: FloatArray, step_mm: float) -> FloatArray:
    """Extra vertices along each edge (placement tests the vertices only)."""
    out = []
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        k = max(1, math.ceil(float(np.hypot(*(b - a))) / step_mm))
        out.append(a + (b - a) * (np.arange(k)[:, None] / k))
    return np.asarray(np.vstack(out), dtype=np.float64)


def _stretched_noise(rng: np.random.Generator, shape: tuple[int, int], cell_x: float, cell_y: float) -> Float32Array:
    """Zero-mean unit noise with features cell_x long along x and cell_y across (grain, brushing)."""
    h, w = shape
    grid = rng.standard_normal((math.ceil(h / cell_y) + 3, math.ceil(w / cell_x) + 3)).astype(np.float32)
    big = cv2.resize(
        grid, (round(grid.shape[1] * cell_x), round(grid.shape[0] * cell_y)), interpolation=cv2.INTER_CUBIC
    )
    out = np.asarray(big, dtype=np.float32)[round(cell_y) : round(cell_y) + h, round(cell_x) : round(cell_x) + w]
    out = out - out.mean()
    return np.asarray(out / (out.std() + 1e-6), dtype=np.float32)


def _foreign_outline(rng: np.random.Generator, material: str) -> FloatArray:
    if material == "wood":  # a splinter: long, thin, tapering to ragged ends
        length = float(rng.uniform(50.0, 160.0))
        width = float(np.clip(length / rng.uniform(4.0, 10.0), 6.0, 30.0))
        xs = np.linspace(-length / 2, length / 2, 40)
        taper = np.clip((length / 2 - np.abs(xs)) / (rng.uniform(0.1, 0.3) * length), 0.05, 1.0) ** 0.6
        lo = -width / 2 * taper * (1 + rng.normal(0.0, 0.06, xs.size))
        hi = width / 2 * taper * (1 + rng.normal(0.0, 0.06, xs.size))
        poly = np.vstack([np.column_stack([xs, lo]), np.column_stack([xs[::-1], hi[::-1]])])
    elif material == "metal":  # a plate or strip with chamfered corners
        length = float(rng.uniform(25.0, 100.0))
        width = length / float(rng.uniform(1.5, 6.0))
        c = min(width, length) * float(rng.uniform(0.05, 0.25))
        hl, hw = length / 2, width / 2
        corners = [
            (-hl + c, -hw),
            (hl - c, -hw),
            (hl, -hw + c),
            (hl, hw - c),
            (hl - c, hw),
            (-hl + c, hw),
            (-hl, hw - c),
            (-hl, -hw + c),
        ]
        poly = _densify(np.asarray(corners, dtype=np.float64), 2.0)
    elif material == "rubber":  # a scrap of old belt: angular
        poly = _rock_outline(rng, float(rng.uniform(30.0, 110.0)), float(rng.uniform(1.3, 3.0)), n=96)
    else:  # plastic: a crumpled fragment
        poly = _blob_outline(rng, float(rng.uniform(40.0, 140.0)), float(rng.uniform(1.0, 2.2)), n=96)
    cx, cy = _polygon_centroid(poly)
    return np.asarray(poly - (cx, cy), dtype=np.float64)


def _foreign_texture(rng: np.random.Generator, material: str, shape: tuple[int, int], ppm: float) -> Float32Array:
    h, w = shape
    bgr = np.empty((h, w, 3), dtype=np.float32)
    if material == "wood":
        colour = np.array([rng.uniform(50, 80), rng.uniform(95, 125), rng.uniform(140, 175)]) * rng.uniform(0.7, 1.1)
        grain = _stretched_noise(rng, shape, 20.0 * ppm, 0.6 * ppm)
        bands = _stretched_noise(rng, shape, 60.0 * ppm, 3.0 * ppm)
        dirt = np.clip(_value_noise(rng, shape, 8.0 * ppm), 0.0, None)
        lum = 1.0 + 0.12 * grain + 0.1 * bands - 0.25 * dirt + 0.03 * _value_noise(rng, shape, 1.0)
        for ch in range(3):
            bgr[:, :, ch] = np.float32(colour[ch]) * lum
    elif material == "rubber":
        lum = rng.uniform(20.0, 38.0) + 3.0 * _value_noise(rng, shape, 1.0) + 4.0 * _value_noise(rng, shape, 4.0 * ppm)
        # Textile plies of the belt carcass show as faint parallel lines.
        rows = np.arange(h, dtype=np.float32)
        for _ in range(int(rng.integers(1, 4))):
            y = rng.uniform(0, h)
            lum = lum + 10.0 * np.exp(-0.5 * ((rows - y) / (0.5 * ppm)) ** 2)[:, None]
        bgr[:] = np.asarray(lum, dtype=np.float32)[:, :, None]
    elif material == "metal":
        base = rng.uniform(100.0, 170.0)
        lum = (
            base
            + 10.0 * _stretched_noise(rng, shape, 15.0 * ppm, 0.4 * ppm)
            + 6.0 * _value_noise(rng, shape, 6.0 * ppm)
        )
        rust = np.clip((_value_noise(rng, shape, 7.0 * ppm) - rng.uniform(0.3, 1.2)) * 2.0, 0.0, 1.0)
        rust_bgr = np.array([30.0, 65.0, 130.0]) * rng.uniform(0.7, 1.0)
        for ch in range(3):
            bgr[:, :, ch] = lum * (1.0 - rust) + np.float32(rust_bgr[ch]) * rust * (
                1.0 + 0.1 * _value_noise(rng, shape, 1.0)
            )
        for _ in range(int(rng.integers(0, 3))):  # bolt holes
            cv2.circle(
                bgr,
                (int(rng.uniform(0.25, 0.75) * w), int(rng.uniform(0.3, 0.7) * h)),
                int(rng.uniform(2.0, 5.0) * ppm),
                (18.0, 18.0, 18.0),
                -1,
                cv2.LINE_AA,
            )
    else:
        palette = [(180, 90, 30), (40, 40, 190), (30, 190, 220), (215, 215, 210), (60, 150, 40), (40, 40, 40)]
        colour = np.array(palette[int(rng.integers(0, len(palette)))], dtype=np.float64) * rng.uniform(0.8, 1.05)
        folds = _draw_layer(shape)
        for _ in range(int(rng.integers(3, 9))):
            p0 = (rng.uniform(0, w), rng.uniform(0, h))
            p1 = (rng.uniform(0, w), rng.uniform(0, h))
            cv2.line(
                folds,
                _pt(*p0),
                _pt(*p1),
                float(rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 0.25)),
                max(1, int(ppm)),
                cv2.LINE_AA,
                _SHIFT,
            )
        folds = np.asarray(cv2.GaussianBlur(folds, (0, 0), 1.5 * ppm), dtype=np.float32)
        dirt = np.clip(_value_noise(rng, shape, 6.0 * ppm), 0.0, None)
        lum = 1.0 + folds - 0.3 * dirt + 0.02 * _value_noise(rng, shape, 1.0)
        for ch in range(3):
            bgr[:, :, ch] = np.float32(colour[ch]) * lum
    return bgr


def make_foreign_object(seed: int, material: ForeignMaterial, object_id: int, texture_px_per_mm: float = 3.0) -> Rock:
    """A foreign object on the belt (wood splinter, scrap of rubber, bit of metal, piece of plastic).

    A Rock of kind "foreign" so that it is placed, shadowed and lit like any rock; depends only on
    (seed, material, object_id).
    """
    if material not in FOREIGN_MATERIALS:
        raise ValueError(f"unknown foreign material {material!r}; valid: {', '.join(FOREIGN_MATERIALS)}")
    rng = np.random.default_rng([int(seed), _KIND_CODE["foreign"], FOREIGN_MATERIALS.index(material), int(object_id)])
    outline = _foreign_outline(rng, material)
    ppm = float(texture_px_per_mm)
    lo = outline.min(axis=0) - 2.0
    hi = outline.max(axis=0) + 2.0
    shape = (math.ceil((hi[1] - lo[1]) * ppm) + 1, math.ceil((hi[0] - lo[0]) * ppm) + 1)
    texture = np.clip(_foreign_texture(rng, material, shape, ppm), 0.0, 255.0).astype(np.uint8)
    return Rock(
        rock_id=int(object_id),
        kind="foreign",
        outline_mm=outline,
        texture=texture,
        texture_px_per_mm=ppm,
        texture_origin_mm=(float(lo[0]), float(lo[1])),
        gloss=_FOREIGN_GLOSS[material],
    )


# --------------------------------------------------------------------------------------------------
# Renderer
# --------------------------------------------------------------------------------------------------


class SceneRenderer:
    """Composes rocks onto the belt for one camera and applies the lighting."""

    def __init__(self, belt: BeltTexture, shadow_strength: float = 0.5, shadow_blur_mm: float = 2.5) -> None:
        self.belt = belt
        self.shadow_strength = float(shadow_strength)
        self.shadow_blur_mm = float(shadow_blur_mm)

    def render(
        self,
        camera: CameraModel,
        rocks: Sequence[tuple[Rock, Pose2D]],
        belt_offset_mm: float,
        lighting: Lighting,
        rng: np.random.Generator,
        contamination: BeltContamination | None = None,
    ) -> Image:
        """BGR uint8 image of size camera.image_size; later rocks are drawn over earlier ones.

        contamination (water stains, slag) lies on the belt, under the rocks.
        """
        frame = self.belt.render(camera, belt_offset_mm)
        light_dir = float(rng.uniform(0.0, 2.0 * math.pi))  # where highlights sit and shadows fall
        if contamination is not None:
            contamination.draw(frame, camera, lighting, light_dir, rng)
        for rock, pose in rocks:
            self._composite(frame, camera, rock, pose, lighting, light_dir)
        return apply_lighting(frame, lighting, rng)

    def _composite(
        self,
        frame: Image,
        camera: CameraModel,
        rock: Rock,
        pose: Pose2D,
        lighting: Lighting,
        light_dir: float,
    ) -> None:
        """Warp, shade and blend one rock into its bounding box of the frame (in place)."""
        img_from_local = camera.homography_img_from_world @ pose.matrix()
        pts = apply_homography(img_from_local, rock.outline_mm)
        cam_ppm = camera.px_per_mm_at((pose.x_mm, pose.y_mm))
        blur_px = max(0.5, self.shadow_blur_mm * cam_ppm)
        away = light_dir + math.pi
        shadow_shift = 0.6 * blur_px * np.array([math.cos(away), math.sin(away)])
        margin = math.ceil(2.5 * blur_px + float(np.abs(shadow_shift).max()) + 2.0)
        fh, fw = frame.shape[:2]
        x0 = max(0, math.floor(float(pts[:, 0].min())) - margin)
        y0 = max(0, math.floor(float(pts[:, 1].min())) - margin)
        x1 = min(fw, math.ceil(float(pts[:, 0].max())) + margin + 1)
        y1 = min(fh, math.ceil(float(pts[:, 1].max())) + margin + 1)
        if x1 <= x0 or y1 <= y0:
            return  # culled: entirely outside the view
        w, h = x1 - x0, y1 - y0
        tex, local_from_tex = _texture_for_scale(rock, cam_ppm)
        m = _translation(-x0, -y0) @ img_from_local @ local_from_tex
        warped = np.asarray(
            cv2.warpPerspective(tex, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE),
            dtype=np.uint8,
        )
        local_pts = pts - (x0, y0)
        alpha = np.zeros((h, w), dtype=np.uint8)
        cv2.fillPoly(alpha, [_fixed_point(local_pts)], 255, cv2.LINE_AA, _SHIFT)
        shadow = np.zeros((h, w), dtype=np.uint8)
        cv2.fillPoly(shadow, [_fixed_point(local_pts + shadow_shift)], 255, cv2.LINE_8, _SHIFT)
        k = 2 * round(2.0 * blur_px) + 1
        shadow = np.asarray(cv2.stackBlur(shadow, (k, k)), dtype=np.uint8)  # ~5x cheaper than GaussianBlur
        if lighting.specular > 0.0:
            glare = self._highlight(warped, local_pts, rock.gloss_value, lighting.specular, light_dir)
            warped = np.asarray(cv2.add(warped, cv2.merge([glare, glare, glare]), dtype=cv2.CV_8U), dtype=np.uint8)
        roi = frame[y0:y1, x0:x1]
        keep = shadow.astype(np.float32) * np.float32(-self.shadow_strength / 255.0) + np.float32(1.0)
        # blendLinear computes (w1*a + w2*b) / (w1 + w2): with b = 0 it is a plain per-pixel scale.
        darkened = cv2.blendLinear(roi, np.zeros_like(roi), keep, 1.0 - keep)
        a = alpha.astype(np.float32) * np.float32(1.0 / 255.0)
        roi[...] = cv2.blendLinear(warped, darkened, a, 1.0 - a)

    @staticmethod
    def _highlight(warped: Image, pts: FloatArray, gloss: float, strength: float, light_dir: float) -> Float32Array:
        """A soft view-dependent glare spot towards the light, brightest on already bright texture."""
        h, w = warped.shape[:2]
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centre = 0.5 * (lo + hi)
        radius = 0.25 * float((hi - lo).sum())
        spot = centre + 0.3 * radius * np.array([math.cos(light_dir), math.sin(light_dir)])
        sigma = 0.35 * radius
        gx = np.exp(-0.5 * ((np.arange(w, dtype=np.float32) - spot[0]) / sigma) ** 2).astype(np.float32)
        gy = np.exp(-0.5 * ((np.arange(h, dtype=np.float32) - spot[1]) / sigma) ** 2).astype(np.float32)
        gray = np.asarray(cv2.cvtColor(warped, cv2.COLOR_BGR2GRAY), dtype=np.float32)
        mod = gray * np.float32(0.6 / 255.0) + np.float32(0.4)
        peak = np.float32(strength * gloss * 150.0)
        return np.asarray((peak * gy)[:, None] * gx[None, :] * mod, dtype=np.float32)


def _texture_for_scale(rock: Rock, cam_px_per_mm: float) -> tuple[Image, FloatArray]:
    """The coarsest mip level still sampled at least as finely as the camera, and its local_from_texture.

    warpPerspective samples bilinearly and would alias when minifying much more than 2x; the levels are
    built once per rock, so a frame only pays for the warps.
    """
    levels = rock.mip_levels
    k = 0
    while k + 1 < len(levels) and rock.texture_px_per_mm / 2 ** (k + 1) >= cam_px_per_mm:
        k += 1
    return levels[k]


# --------------------------------------------------------------------------------------------------
# Views and placement
# --------------------------------------------------------------------------------------------------


def recognition_view(
    renderer: SceneRenderer,
    camera: CameraModel,
    rock: Rock,
    pose: Pose2D,
    clutter: Sequence[tuple[Rock, Pose2D]],
    belt_offset_mm: float,
    lighting: Lighting,
    rng: np.random.Generator,
) -> tuple[Image, Float32Array]:
    """The recognition image and the target outline in its pixels, (N, 2) float32.

    The target is drawn last, so clutter never covers it and the outline is its visible boundary.
    """
    image = renderer.render(camera, [*clutter, (rock, pose)], belt_offset_mm, lighting, rng)
    outline = camera.world_to_image(pose.transform(rock.outline_mm)).astype(np.float32)
    return image, outline


def place_touching(
    anchor_world_mm: npt.ArrayLike,
    rock: Rock,
    rng: np.random.Generator,
    theta_deg: float | None = None,
    direction_deg: float | None = None,
    gap_mm: float = 0.0,
    avoid: Sequence[npt.ArrayLike] = (),
    tries: int = 24,
) -> Pose2D:
    """A pose that puts rock against the anchor outline (within gap_mm + 0.25 mm), clear of avoid."""
    anchor = _as_points(anchor_world_mm)
    centre = np.array(_polygon_centroid(anchor))
    reach = float(np.linalg.norm(anchor - centre, axis=1).max()) + float(np.linalg.norm(rock.outline_mm, axis=1).max())
    for attempt in range(tries):
        theta = float(rng.uniform(-180.0, 180.0)) if theta_deg is None else float(theta_deg)
        if direction_deg is None or attempt > 0:
            direction = float(rng.uniform(0.0, 2.0 * math.pi))
        else:
            direction = math.radians(direction_deg)
        u = np.array([math.cos(direction), math.sin(direction)])

        def pose_at(d: float, u: FloatArray = u, theta: float = theta) -> Pose2D:
            return Pose2D(float(centre[0] + d * u[0]), float(centre[1] + d * u[1]), theta)

        near, far = 0.0, reach + gap_mm + 5.0
        if polygons_overlap(anchor, rock.outline_world(pose_at(far)), gap_mm):
            continue
        while far - near > 0.25:  # bisect the contact distance
            mid = 0.5 * (near + far)
            if polygons_overlap(anchor, rock.outline_world(pose_at(mid)), gap_mm):
                near = mid
            else:
                far = mid
        pose = pose_at(far)
        placed = rock.outline_world(pose)
        if not any(polygons_overlap(placed, other, 0.0) for other in avoid):
            return pose
    raise RuntimeError(f"could not place rock {rock.rock_id} against the anchor in {tries} tries")


def scatter_rocks(
    rocks: Sequence[Rock],
    region_mm: tuple[tuple[float, float], tuple[float, float]],
    rng: np.random.Generator,
    avoid: Sequence[npt.ArrayLike] = (),
    clearance_mm: float = 3.0,
    tries: int = 200,
) -> list[tuple[Rock, Pose2D]]:
    """Random non-overlapping poses with centres inside region ((xmin, ymin), (xmax, ymax)).

    Rocks that find no free spot in `tries` draws are left out of the result.
    """
    (xmin, ymin), (xmax, ymax) = region_mm
    occupied = [_as_points(a) for a in avoid]
    placed: list[tuple[Rock, Pose2D]] = []
    for rock in rocks:
        for _ in range(tries):
            pose = Pose2D(
                float(rng.uniform(xmin, xmax)),
                float(rng.uniform(ymin, ymax)),
                float(rng.uniform(-180.0, 180.0)),
            )
            outline = rock.outline_world(pose)
            if not any(polygons_overlap(outline, o, clearance_mm) for o in occupied):
                occupied.append(outline)
                placed.append((rock, pose))
                break
    return placed


PHOTO_DETAIL_FLOOR = 6.0  # grey levels of fine detail (photo minus its 8 px blur, std) a rock surface needs
PHOTO_PLACEMENT_TRIES = 8


def photographed(rock: Rock, photo: Float32Array, rng: np.random.Generator) -> Rock:
    """The rock (outline, kind, texture frame) dressed in a patch of a real photograph instead of its own
    texture: the photo turned, scaled and placed at random (mirror-tiled), its grey levels mapped to the
    kind's brightness and contrast, tinted like the rock and shaded like one (bright centre, dark rim).

    A placement on a featureless part of the photo (sky, a wall, a blurred background) is drawn again, up to
    PHOTO_PLACEMENT_TRIES times, keeping the most detailed: rocks have surface texture, and a smooth patch
    would only test that every method fails on a blank surface."""
    h, w = rock.texture.shape[:2]
    ph, pw = photo.shape[:2]
    mask = rock.texture_mask()
    inside = mask > 0
    best: tuple[float, Float32Array] | None = None
    for _ in range(PHOTO_PLACEMENT_TRIES):
        ang = math.radians(rng.uniform(0.0, 360.0))
        s = rng.uniform(0.5, 1.2)  # photo px per texture px (3 px/mm): 1.5 to 3.6 photo px per mm of rock
        c, si = math.cos(ang) * s, math.sin(ang) * s
        cx, cy = rng.uniform(0, pw), rng.uniform(0, ph)
        m = np.array([[c, -si, cx - c * w / 2.0 + si * h / 2.0], [si, c, cy - si * w / 2.0 - c * h / 2.0]])
        patch = np.asarray(
            cv2.warpAffine(
                photo, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT_101
            ),
            dtype=np.float32,
        )
        detail = float((patch - np.asarray(cv2.GaussianBlur(patch, (0, 0), 8.0), dtype=np.float32))[inside].std())
        if best is None or detail > best[0]:
            best = (detail, patch)
        if detail >= PHOTO_DETAIL_FLOOR:
            break
    assert best is not None
    patch = best[1]
    values = patch[inside]
    z = (patch - np.float32(values.mean())) / np.float32(values.std() + 1e-3)
    base, contrast = (rng.uniform(32.0, 52.0), rng.uniform(10.0, 16.0))
    if rock.kind == "gangue":
        base, contrast = (rng.uniform(80.0, 135.0), rng.uniform(18.0, 30.0))
    own = rock.texture[inside].astype(np.float32)
    tint = own.mean(axis=0) / np.float32(max(float(own.mean()), 1.0))  # the rock's colour cast, per channel
    lum = np.float32(base) + np.float32(contrast) * z
    bgr = lum[:, :, None] * tint.astype(np.float32)[None, None, :]
    size_mm = float(np.ptp(rock.outline_mm, axis=0).max())
    shaded = _shade(np.asarray(bgr, dtype=np.float32), mask, rock.texture_px_per_mm, size_mm, rng)
    return rock.with_texture(np.clip(shaded, 0.0, 255.0).astype(np.uint8))
