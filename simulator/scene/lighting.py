"""Lighting and sensor: gain, gamma, gradients, vignetting, highlights, noise, blur, JPEG."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from statistics import NormalDist

import cv2
import numpy as np

from simulator.scene.common import Float32Array, Image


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


@functools.lru_cache(maxsize=64)
def _noise_table(sigma: float) -> Image:
    """128 + sigma * z for 256 equiprobable quantiles z of N(0, 1), rounded: integer sensor noise (read-only)."""
    z = np.array([NormalDist().inv_cdf((i + 0.5) / 256.0) for i in range(256)], dtype=np.float64)
    table = np.clip(np.round(128.0 + z / z.std() * sigma), 0, 255).astype(np.uint8)
    table.setflags(write=False)
    return table


def _gaussian_noise(rng: np.random.Generator, shape: tuple[int, ...], sigma: float) -> Image:
    """Gaussian noise offset by 128 (uint8): raw generator bytes through an inverse-CDF table.

    Raw bytes are ~10x cheaper than drawing normals, which matters at 4.7 M samples per frame.
    """
    n = int(np.prod(shape))
    raw = rng.bit_generator.random_raw((n + 7) // 8).view(np.uint8)[:n].reshape(shape)
    return np.asarray(cv2.LUT(raw, _noise_table(sigma)), dtype=np.uint8)


class NoiseBank:
    """A camera stream's sensor noise: raw generator bytes drawn once, read at a random offset per exposure.

    An exposure's noise is the bank's bytes from an offset drawn from the stream's generator, through the
    inverse-CDF table of its sigma (as ``_gaussian_noise``): the same distribution and sigma as fresh draws,
    a different stretch in every frame, without generating millions of bytes per frame. The table's pass
    over the whole bank is kept for the sigma asked twice in a row (a sorting camera's fixed sigma).
    """

    def __init__(self, rng: np.random.Generator, size: int) -> None:
        if size <= 0:
            raise ValueError(f"NoiseBank size must be positive, got {size}")
        raw = rng.bit_generator.random_raw((size + 7) // 8).view(np.uint8)[:size]
        raw.setflags(write=False)
        self._raw = raw
        self._last_sigma: float | None = None
        self._mapped: tuple[float, Image] | None = None  # (sigma, the whole bank through its table)

    @property
    def size(self) -> int:
        return int(self._raw.size)

    def noise(self, rng: np.random.Generator, shape: tuple[int, ...], sigma: float) -> Image:
        """Gaussian noise offset by 128 (uint8) of ``shape``; one draw from ``rng`` picks the offset."""
        n = int(np.prod(shape))
        if n > self.size:
            raise ValueError(f"NoiseBank of {self.size} bytes cannot hold an exposure of {n} samples {shape}")
        start = int(rng.integers(0, self.size - n + 1))
        if self._mapped is None or self._mapped[0] != sigma:
            if self._last_sigma == sigma:
                self._mapped = (sigma, np.asarray(cv2.LUT(self._raw, _noise_table(sigma)), dtype=np.uint8))
            self._last_sigma = sigma
        if self._mapped is not None and self._mapped[0] == sigma:
            return self._mapped[1][start : start + n].reshape(shape)
        return np.asarray(cv2.LUT(self._raw[start : start + n], _noise_table(sigma)), dtype=np.uint8).reshape(shape)


def _motion_kernel(length_px: float) -> Float32Array:
    """Box of width length_px along x, with fractional end taps."""
    half = max(1, math.ceil((length_px - 1.0) / 2.0))
    taps = np.clip((length_px + 1.0) / 2.0 - np.abs(np.arange(-half, half + 1, dtype=np.float64)), 0.0, 1.0)
    return (taps / taps.sum()).astype(np.float32).reshape(1, -1)


def apply_lighting(image: Image, lighting: Lighting, rng: np.random.Generator, noise: NoiseBank | None = None) -> Image:
    """Illumination, motion blur, sensor noise, tone curve and optional JPEG on a BGR uint8 image.

    Returns a new array. Noise is added before the tone curve, as in a sensor; it comes from ``noise``
    when given (a camera stream's bank), else it is drawn from ``rng``.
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
        if noise is None:
            grain = _gaussian_noise(rng, out.shape, lighting.noise_sigma)
        else:
            grain = noise.noise(rng, out.shape, lighting.noise_sigma)
        out = np.asarray(cv2.addWeighted(out, 1.0, grain, 1.0, -128.0), dtype=np.uint8)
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
