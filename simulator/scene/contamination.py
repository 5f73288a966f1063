"""Belt contamination and foreign objects of complex-belt scenes: water stains, slag, dusted and wet rocks,
wood, rubber, metal and plastic."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from simulator.scene.camera_model import CameraModel
from simulator.scene.common import _KIND_CODE, _SHIFT, _SHIFT_SCALE, Float32Array, FloatArray, Image
from simulator.scene.geometry import Pose2D, _polygon_centroid
from simulator.scene.lighting import Lighting
from simulator.scene.rocks import Rock, _random_polygon, _rock_outline
from simulator.scene.textures import _draw_layer, _fixed_point, _pt, _value_noise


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
