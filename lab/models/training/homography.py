"""Random homographies and photometric augmentation, as SuperPoint's training and homographic adaptation.

Convention: a homography ``H`` (3 x 3, float64) maps pixel coordinates (x, y) of the source image to
the warped image, so ``cv2.warpPerspective(image, H, (W, H))`` is the warped image and
:func:`warp_points` moves points the same way (pixel centres at integer coordinates, as OpenCV).
:func:`sample_homography` picks a patch inside the source image (a perspective-distorted, scaled,
rotated and translated quadrilateral that stays inside it) and maps it onto the full output frame: the
warped image has no empty border. Everything is deterministic from a ``numpy.random.Generator``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float32]
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class HomographyConfig:
    """SuperPoint's homography sampler settings (the reference's names)."""

    perspective: bool = True
    scaling: bool = True
    rotation: bool = True
    translation: bool = True
    n_scales: int = 5
    n_angles: int = 25
    scaling_amplitude: float = 0.2
    perspective_amplitude_x: float = 0.2
    perspective_amplitude_y: float = 0.2
    patch_ratio: float = 0.85
    max_angle: float = np.pi / 4

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


# Homographic adaptation: the reference's adaptation settings (smaller patch, wider views).
ADAPTATION = HomographyConfig(
    scaling_amplitude=0.2,
    perspective_amplitude_x=0.2,
    perspective_amplitude_y=0.2,
    patch_ratio=0.85,
    max_angle=np.pi / 2,
)
# Training pairs (joint SuperPoint, SuperGlue): milder, as the reference's training pairs.
PAIRS = HomographyConfig(patch_ratio=0.8, max_angle=np.pi / 6)


def _truncnorm(rng: np.random.Generator, mean: float, std: float, size: int | None = None) -> F64:
    """Normal truncated at two standard deviations (resampled), as tf.truncated_normal."""
    n = 1 if size is None else size
    out = np.empty(n)
    for i in range(n):
        while True:
            v = rng.normal(0.0, 1.0)
            if abs(v) <= 2.0:
                out[i] = mean + std * v
                break
    return out


def sample_homography(
    rng: np.random.Generator,
    shape: tuple[int, int],
    config: HomographyConfig = PAIRS,
    out_shape: tuple[int, int] | None = None,
) -> F64:
    """A random homography from an image of ``shape`` (H, W) to a frame of ``out_shape`` (default the same)."""
    c = config
    margin = (1 - c.patch_ratio) / 2
    pts1 = margin + np.array([[0, 0], [0, c.patch_ratio], [c.patch_ratio, c.patch_ratio], [c.patch_ratio, 0]])
    pts2 = pts1.copy()
    if c.perspective:
        amp_x = min(c.perspective_amplitude_x, margin)
        amp_y = min(c.perspective_amplitude_y, margin)
        p = float(_truncnorm(rng, 0.0, amp_y / 2)[0])
        hl = float(_truncnorm(rng, 0.0, amp_x / 2)[0])
        hr = float(_truncnorm(rng, 0.0, amp_x / 2)[0])
        pts2 = pts2 + np.array([[hl, p], [hl, -p], [hr, p], [hr, -p]])
    if c.scaling:
        scales = np.concatenate([[1.0], _truncnorm(rng, 1.0, c.scaling_amplitude / 2, c.n_scales)])
        centre = pts2.mean(0, keepdims=True)
        scaled = (pts2 - centre)[None] * scales[:, None, None] + centre
        valid = np.where(np.all((scaled >= 0) & (scaled <= 1), axis=(1, 2)))[0]
        pts2 = scaled[int(rng.choice(valid))]
    if c.translation:
        t_min, t_max = pts2.min(0), (1 - pts2).min(0)
        pts2 = pts2 + np.array([rng.uniform(-t_min[0], t_max[0]), rng.uniform(-t_min[1], t_max[1])])
    if c.rotation:
        angles = np.concatenate([[0.0], np.linspace(-c.max_angle, c.max_angle, c.n_angles)])
        centre = pts2.mean(0, keepdims=True)
        cos, sin = np.cos(angles), np.sin(angles)
        rot = np.stack([np.stack([cos, -sin], 1), np.stack([sin, cos], 1)], 1)  # (A, 2, 2)
        rotated = np.einsum("aij,nj->ani", rot, pts2 - centre) + centre
        valid = np.where(np.all((rotated >= 0) & (rotated <= 1), axis=(1, 2)))[0]
        pts2 = rotated[int(rng.choice(valid))]
    h, w = shape
    oh, ow = out_shape or shape
    src = pts2 * [w - 1, h - 1]  # the patch in the source image
    dst = (pts1 - margin) / c.patch_ratio * [ow - 1, oh - 1]  # onto the whole output frame
    return cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32)).astype(np.float64)


def warp_points(points: NDArray[np.floating], homography: NDArray[np.floating]) -> F64:
    """(N, 2) points (x, y) through ``homography`` -> (N, 2)."""
    p = np.asarray(points, np.float64).reshape(-1, 2)
    ph = np.concatenate([p, np.ones((len(p), 1))], 1) @ np.asarray(homography, np.float64).T
    return ph[:, :2] / ph[:, 2:3]


def inside(points: NDArray[np.floating], shape: tuple[int, int], border: float = 0.0) -> NDArray[np.bool_]:
    h, w = shape
    p = np.asarray(points).reshape(-1, 2)
    return (p[:, 0] >= border) & (p[:, 0] <= w - 1 - border) & (p[:, 1] >= border) & (p[:, 1] <= h - 1 - border)


def warp_image(image: FloatArray, homography: F64, out_shape: tuple[int, int] | None = None) -> FloatArray:
    h, w = out_shape or image.shape[:2]
    return cv2.warpPerspective(image, homography, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT101)  # type: ignore[return-value]  # cv2/numpy stubs


@dataclass(frozen=True)
class PhotometricConfig:
    """Ranges of SuperPoint's photometric augmentation (image in [0, 1])."""

    brightness: float = 0.2  # additive, uniform in +-
    contrast: tuple[float, float] = (0.5, 1.5)  # multiplicative about the mean
    gamma: tuple[float, float] = (0.7, 1.4)
    noise: float = 0.03  # max std of additive Gaussian noise
    speckle: float = 0.005  # max fraction of salt-and-pepper pixels
    blur: float = 1.5  # max Gaussian / motion blur size (sigma or half length, px)
    shading: float = 0.5  # max darkening/lightening of random soft ellipses
    probability: float = 0.5  # of each operation

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def photometric(rng: np.random.Generator, image: FloatArray, config: PhotometricConfig | None = None) -> FloatArray:
    """Random brightness, contrast, gamma, shading, blur and noise, each with ``probability``, in a random order."""
    c = config or PhotometricConfig()
    img = image.astype(np.float32, copy=True)
    h, w = img.shape[:2]
    order = rng.permutation(7)
    for op in order:
        if rng.random() >= c.probability:
            continue
        if op == 0:
            img = img + np.float32(rng.uniform(-c.brightness, c.brightness))
        elif op == 1:
            m = np.float32(img.mean())  # float32, as the image (numpy 2.4 stubs take a float for float64)
            img = (img - m) * np.float32(rng.uniform(*c.contrast)) + m
        elif op == 2:
            img = np.clip(img, 0, 1) ** np.float32(rng.uniform(*c.gamma))
        elif op == 3:
            mask = np.zeros((h, w), np.float32)
            for _ in range(int(rng.integers(1, 6))):
                centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
                axes = (
                    int(rng.integers(max(2, w // 10), max(3, w // 2))),
                    int(rng.integers(max(2, h // 10), max(3, h // 2))),
                )
                cv2.ellipse(mask, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1.0, -1)
            ks = float(rng.uniform(5, max(6, min(h, w) / 6)))
            mask = cv2.GaussianBlur(mask, (0, 0), ks)  # type: ignore[assignment]  # cv2/numpy stubs
            img = img * (1 - np.float32(rng.uniform(-c.shading, c.shading)) * mask)
        elif op == 4:
            if rng.random() < 0.5:
                img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.3, c.blur)))  # type: ignore[assignment]  # cv2/numpy stubs
            else:  # motion blur along a random direction
                k = 2 * int(rng.integers(1, max(2, int(c.blur * 2) + 1))) + 1
                kernel = np.zeros((k, k), np.float32)
                kernel[k // 2, :] = 1.0
                rot = cv2.getRotationMatrix2D((k / 2 - 0.5, k / 2 - 0.5), float(rng.uniform(0, 180)), 1.0)
                kernel = cv2.warpAffine(kernel, rot, (k, k))  # type: ignore[assignment]  # cv2/numpy stubs
                img = cv2.filter2D(img, -1, kernel / max(float(kernel.sum()), 1e-6))  # type: ignore[assignment]  # cv2/numpy stubs
        elif op == 5:
            img = img + rng.normal(0, rng.uniform(0, c.noise), img.shape).astype(np.float32)
        else:
            frac = rng.uniform(0, c.speckle)
            sel = rng.random(img.shape) < frac
            img[sel] = rng.integers(0, 2, int(sel.sum())).astype(np.float32)
    return np.clip(img, 0.0, 1.0).astype(np.float32)
