"""Views and placement: the recognition view, rocks placed touching or scattered, photographed surfaces."""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
import numpy.typing as npt

from simulator.scene.camera_model import CameraModel
from simulator.scene.common import Float32Array, FloatArray, Image
from simulator.scene.geometry import Pose2D, _as_points, _polygon_centroid, polygons_overlap
from simulator.scene.lighting import Lighting, NoiseBank
from simulator.scene.renderer import SceneRenderer
from simulator.scene.rocks import Rock, _shade


def recognition_view(
    renderer: SceneRenderer,
    camera: CameraModel,
    rock: Rock,
    pose: Pose2D,
    clutter: Sequence[tuple[Rock, Pose2D]],
    belt_offset_mm: float,
    lighting: Lighting,
    rng: np.random.Generator,
    noise: NoiseBank | None = None,
) -> tuple[Image, Float32Array]:
    """The recognition image and the target outline in its pixels, (N, 2) float32.

    The target is drawn last, so clutter never covers it and the outline is its visible boundary. noise:
    the recognition camera's sensor-noise bank (see ``apply_lighting``).
    """
    image = renderer.render(camera, [*clutter, (rock, pose)], belt_offset_mm, lighting, rng, noise=noise)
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
