"""Texture synthesis helpers: value noise, layer profiles, the photo bank, fixed-point polygons."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from simulator.scene.common import _SHIFT_SCALE, Float32Array, FloatArray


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
