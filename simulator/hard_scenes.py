"""Pieces of the harder benchmark levels (simulator/datasets.py: GD-SL, GD-OC, GD-LA, GD-DU).

- Occlusion (GD-OC): the fraction of the target's belt area that rocks lying on it cover, measured on a fine
  grid in belt mm, and occluders placed to reach a drawn fraction.
- Dust (GD-DU): a fine dust coat on a rock's surface and airborne dust haze over an image.
- Motion blur (GD-DU): the blur length of a belt moving at a speed during an exposure, in sorting pixels.

Everything is a pure function of its inputs and the numpy Generator it is handed: same draws, same pixels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
import numpy.typing as npt

from simulator.scene import FloatArray, Image, Pose2D, Rock, outline_rect

HIDDEN_GRID_MM = 0.5  # cell of the occlusion grid: 1/200 of the smallest target, far below the 1 % tolerance
HIDDEN_TOLERANCE = 0.01  # how close the bisection brings the covered fraction to the drawn one
DUST_GREY = (158.0, 166.0, 172.0)  # BGR of a light grey-brown coal-and-shale dust


def _mask(polygon_mm: FloatArray, origin: FloatArray, shape: tuple[int, int], step_mm: float) -> npt.NDArray[np.bool_]:
    pts = np.round((polygon_mm - origin) / step_mm * 16.0).astype(np.int32).reshape(-1, 1, 2)
    out = np.zeros(shape, np.uint8)
    cv2.fillPoly(out, [pts], 1, cv2.LINE_8, 4)
    return np.asarray(out, dtype=bool)


def hidden_fraction(
    target_world_mm: npt.ArrayLike, covers_world_mm: Sequence[npt.ArrayLike], step_mm: float = HIDDEN_GRID_MM
) -> float:
    """Fraction of the target polygon's area that the union of the cover polygons hides (belt plane, mm)."""
    target = np.asarray(target_world_mm, dtype=np.float64).reshape(-1, 2)
    lo = target.min(axis=0) - step_mm
    hi = target.max(axis=0) + step_mm
    shape = (math.ceil((hi[1] - lo[1]) / step_mm) + 1, math.ceil((hi[0] - lo[0]) / step_mm) + 1)
    inside = _mask(target, lo, shape, step_mm)
    area = int(inside.sum())
    if not area:
        raise ValueError("the target polygon has no area on the occlusion grid")
    covered = np.zeros(shape, dtype=bool)
    for cover in covers_world_mm:
        covered |= _mask(np.asarray(cover, dtype=np.float64).reshape(-1, 2), lo, shape, step_mm)
    return float((inside & covered).sum()) / area


def place_occluders(
    target_world_mm: FloatArray,
    rocks: Sequence[Rock],
    rng: np.random.Generator,
    goal: float,
    tries: int = 6,
) -> tuple[list[tuple[Rock, Pose2D]], float]:
    """Rocks lying over the target so that together they hide about ``goal`` of its area.

    Each rock k of n comes in from a random direction and is slid towards the target's centre until the
    rocks so far hide goal * (k + 1) / n (bisection on its distance; a rock too small to reach its share
    lies centred and the next one makes up the rest). Of ``tries`` attempts the closest to the goal is kept.
    Returns the poses and the fraction they hide.
    """
    if not 0.0 < goal < 1.0:
        raise ValueError(f"occlusion goal must be in (0, 1), got {goal}")
    if not rocks:
        raise ValueError("place_occluders needs at least one rock")
    (cx, cy), _, _ = outline_rect(target_world_mm)
    reach_t = float(np.linalg.norm(target_world_mm - (cx, cy), axis=1).max())
    best: tuple[list[tuple[Rock, Pose2D]], float] | None = None
    for _ in range(tries):
        placed: list[tuple[Rock, Pose2D]] = []
        covers: list[FloatArray] = []
        for k, rock in enumerate(rocks):
            share = goal * (k + 1) / len(rocks)
            a = float(rng.uniform(0.0, 2.0 * math.pi))
            theta = float(rng.uniform(-180.0, 180.0))
            reach = reach_t + float(np.linalg.norm(rock.outline_mm, axis=1).max()) + 1.0

            def pose_at(d: float, a: float = a, theta: float = theta) -> Pose2D:
                return Pose2D(cx + d * math.cos(a), cy + d * math.sin(a), theta)

            def hides(d: float, rock: Rock = rock, covers: list[FloatArray] = covers) -> float:
                return hidden_fraction(target_world_mm, [*covers, rock.outline_world(pose_at(d))])

            near, far = 0.0, reach
            if hides(near) <= share:
                d = near
            else:
                d = far
                for _ in range(24):
                    d = 0.5 * (near + far)
                    f = hides(d)
                    if abs(f - share) <= HIDDEN_TOLERANCE:
                        break
                    if f > share:
                        near = d
                    else:
                        far = d
            pose = pose_at(d)
            placed.append((rock, pose))
            covers.append(rock.outline_world(pose))
        fraction = hidden_fraction(target_world_mm, covers)
        if best is None or abs(fraction - goal) < abs(best[1] - goal):
            best = (placed, fraction)
        if abs(fraction - goal) <= HIDDEN_TOLERANCE:
            break
    assert best is not None
    return best


def dust_coat(rock: Rock, rng: np.random.Generator, cover: float) -> Rock:
    """The rock under a fine dust coat: its texture blended towards the dust grey by up to ``cover``, in
    patches a few mm to a few cm across (dust settles unevenly; ridges and flat faces hold more)."""
    if not 0.0 <= cover <= 1.0:
        raise ValueError(f"dust cover must be in [0, 1], got {cover}")
    tex = rock.texture.astype(np.float32)
    h, w = tex.shape[:2]
    ppm = rock.texture_px_per_mm
    coarse = _smooth_noise(rng, (h, w), 25.0 * ppm)
    fine = _smooth_noise(rng, (h, w), 3.0 * ppm)
    weight = np.clip(0.55 + 0.3 * coarse + 0.15 * fine, 0.0, 1.0) * np.float32(cover)
    grey = np.asarray(DUST_GREY, dtype=np.float32)
    out = tex * (1.0 - weight[:, :, None]) + grey[None, None, :] * weight[:, :, None]
    return rock.with_texture(np.clip(out, 0.0, 255.0).astype(np.uint8), gloss=rock.gloss_value * (1.0 - cover))


def add_haze(image: Image, rng: np.random.Generator, strength: float) -> Image:
    """Airborne dust between the camera and the belt: the image veiled towards the dust grey by ``strength``
    on average, thicker and thinner in drifting clouds (a new array)."""
    if not 0.0 <= strength < 1.0:
        raise ValueError(f"haze strength must be in [0, 1), got {strength}")
    h, w = image.shape[:2]
    cloud = _smooth_noise(rng, (h, w), 0.25 * w)
    veil = np.clip(np.float32(strength) * (1.0 + 0.35 * cloud), 0.0, 0.95).astype(np.float32)
    grey = np.asarray(DUST_GREY, dtype=np.float32)
    out = image.astype(np.float32) * (1.0 - veil[:, :, None]) + grey[None, None, :] * veil[:, :, None]
    return np.clip(np.round(out), 0.0, 255.0).astype(np.uint8)


def motion_blur_px(speed_mps: float, exposure_s: float, mm_per_px: float) -> float:
    """Blur length along travel, sorting px: the belt travel during the exposure (speed x exposure)."""
    if speed_mps <= 0 or exposure_s <= 0 or mm_per_px <= 0:
        raise ValueError("speed, exposure and mm_per_px must be positive")
    return speed_mps * 1000.0 * exposure_s / mm_per_px


def log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    """A draw between lo and hi, uniform in log (exposures: 1/4000 s is as likely as 1/250 s's octaves)."""
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cell_px: float) -> npt.NDArray[np.float32]:
    """Zero-mean unit-std noise with features of about cell_px pixels (a coarse grid, cubic-interpolated)."""
    h, w = shape
    gh, gw = max(2, math.ceil(h / cell_px) + 2), max(2, math.ceil(w / cell_px) + 2)
    grid = rng.standard_normal((gh, gw)).astype(np.float32)
    big = np.asarray(cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC), dtype=np.float32)
    big -= big.mean()
    return np.asarray(big / (big.std() + 1e-6), dtype=np.float32)
