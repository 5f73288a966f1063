"""Rocks: outlines, coal and gangue textures, and the factory that makes them."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from simulator.scene.common import (
    _KIND_CODE,
    _SHIFT,
    _SHIFT_SCALE,
    Float32Array,
    FloatArray,
    Image,
    ObjectKind,
    RockKind,
)
from simulator.scene.geometry import Pose2D, _polygon_area, _polygon_centroid, outline_rect
from simulator.scene.textures import _draw_layer, _fixed_point, _layer_profile, _PhotoBank, _pt, _value_noise

# Default strength of the view-dependent highlight per kind (Rock.gloss overrides it).
_GLOSS: dict[str, float] = {"coal": 1.0, "gangue": 0.3, "foreign": 0.5}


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
