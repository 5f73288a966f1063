"""The belt surface: a periodic rubber texture fixed to the belt."""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from appliance.base.homography import project_points
from simulator.scene.camera_model import CameraModel
from simulator.scene.common import _SHIFT, _SHIFT_SCALE, Float32Array, FloatArray, Image
from simulator.scene.lighting import _gaussian_noise
from simulator.scene.textures import _periodic_noise_1d, _periodic_value_noise, _pt, _value_noise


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

    def render(self, camera: CameraModel, belt_offset_mm: float, fast: bool = False) -> Image:
        """The bare belt as seen by camera (BGR uint8, a new array).

        ``fast``: the warp samples the window of the tile the view covers (wrapped round the seams) with a
        constant border, the case OpenCV vectorises: about a quarter of the wrapping warp's CPU. Its samples
        differ from the default's by one grey level at a few in a hundred at most (rounding of the
        coordinates); the benchmark datasets keep the default.
        """
        ppm, tile = self._level_for(camera.px_per_mm_at(camera.centre_world()))
        m = self.tile_from_world(belt_offset_mm, ppm) @ camera.homography_world_from_img
        if fast:
            return _warp_window(tile, m, camera.image_size)
        out = cv2.warpPerspective(
            tile,
            m,
            camera.image_size,
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_WRAP,
        )
        return np.asarray(out, dtype=np.uint8)


def _warp_window(tile: Image, tile_from_img: FloatArray, size: tuple[int, int]) -> Image:
    """``warpPerspective`` of a periodic tile (dst -> src map ``tile_from_img``) through the window that the
    image's corners span, a view of the tile or, across a seam, a wrapped copy of it."""
    w, h = size
    corners = project_points(tile_from_img, [[0.0, 0.0], [w - 1.0, 0.0], [w - 1.0, h - 1.0], [0.0, h - 1.0]])
    th, tw = tile.shape[:2]
    # A homography of a view looking down maps the image to a convex quadrilateral: its corners bound the
    # samples, and bilinear sampling reads one pixel beyond each.
    x0, y0 = math.floor(float(corners[:, 0].min())) - 1, math.floor(float(corners[:, 1].min())) - 1
    x1, y1 = math.ceil(float(corners[:, 0].max())) + 2, math.ceil(float(corners[:, 1].max())) + 2
    xs, ys = _wrapped_spans(x0, x1, tw), _wrapped_spans(y0, y1, th)
    if len(xs) == 1 and len(ys) == 1:
        window = tile[ys[0], xs[0]]
    else:
        window = np.concatenate([np.concatenate([tile[r, c] for c in xs], axis=1) for r in ys], axis=0)
    m = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]]) @ tile_from_img
    out = cv2.warpPerspective(
        window, m, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT
    )
    return np.asarray(out, dtype=np.uint8)


def _wrapped_spans(lo: int, hi: int, period: int) -> list[slice]:
    """Slices of [0, period) that, laid end to end, cover positions lo..hi-1 taken modulo period."""
    spans = []
    while lo < hi:
        start = lo % period
        stop = min(period, start + hi - lo)
        spans.append(slice(start, stop))
        lo += stop - start
    return spans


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
