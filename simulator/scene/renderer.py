"""The renderer: rocks composed onto the belt for one camera, shadowed and lit."""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from appliance.base.homography import project_points
from simulator.scene.belt_texture import BeltTexture
from simulator.scene.camera_model import CameraModel
from simulator.scene.common import _SHIFT, Float32Array, FloatArray, Image
from simulator.scene.contamination import BeltContamination
from simulator.scene.geometry import Pose2D, _translation
from simulator.scene.lighting import Lighting, NoiseBank, apply_lighting
from simulator.scene.rocks import Rock
from simulator.scene.textures import _fixed_point


class SceneRenderer:
    """Composes rocks onto the belt for one camera and applies the lighting.

    ``fast`` (the simulated cameras, simulator/camera_hardware.py): the warps take a constant border, the
    case OpenCV vectorises (the belt through ``BeltTexture.render(fast=True)``; a rock's texture reaches 2
    mm beyond its outline, so no pixel its mask keeps samples the border), shadows are blurred by two box
    filters and the blends are 8-bit: the same pixels whatever OpenCV's thread count. About one sample in a
    hundred differs from the default's, by a few grey levels at most; the benchmark datasets render with
    the default.
    """

    def __init__(
        self, belt: BeltTexture, shadow_strength: float = 0.5, shadow_blur_mm: float = 2.5, fast: bool = False
    ) -> None:
        self.belt = belt
        self.shadow_strength = float(shadow_strength)
        self.shadow_blur_mm = float(shadow_blur_mm)
        self.fast = fast
        self._texture_border = cv2.BORDER_CONSTANT if fast else cv2.BORDER_REPLICATE

    def render(
        self,
        camera: CameraModel,
        rocks: Sequence[tuple[Rock, Pose2D]],
        belt_offset_mm: float,
        lighting: Lighting,
        rng: np.random.Generator,
        contamination: BeltContamination | None = None,
        noise: NoiseBank | None = None,
    ) -> Image:
        """BGR uint8 image of size camera.image_size; later rocks are drawn over earlier ones.

        contamination (water stains, slag) lies on the belt, under the rocks. noise: the camera stream's
        sensor noise (see ``apply_lighting``).
        """
        frame = self.belt.render(camera, belt_offset_mm, self.fast)
        light_dir = float(rng.uniform(0.0, 2.0 * math.pi))  # where highlights sit and shadows fall
        if contamination is not None:
            contamination.draw(frame, camera, lighting, light_dir, rng)
        for rock, pose in rocks:
            self._composite(frame, camera, rock, pose, lighting, light_dir)
        return apply_lighting(frame, lighting, rng, noise)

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
        pts = project_points(img_from_local, rock.outline_mm)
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
            cv2.warpPerspective(tex, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=self._texture_border),
            dtype=np.uint8,
        )
        local_pts = pts - (x0, y0)
        alpha = np.zeros((h, w), dtype=np.uint8)
        cv2.fillPoly(alpha, [_fixed_point(local_pts)], 255, cv2.LINE_AA, _SHIFT)
        shadow = np.zeros((h, w), dtype=np.uint8)
        cv2.fillPoly(shadow, [_fixed_point(local_pts + shadow_shift)], 255, cv2.LINE_8, _SHIFT)
        radius = round(2.0 * blur_px)
        if self.fast:
            shadow = _tent_blur(shadow, radius)
        else:
            k = 2 * radius + 1
            shadow = np.asarray(cv2.stackBlur(shadow, (k, k)), dtype=np.uint8)  # ~5x cheaper than GaussianBlur
        if lighting.specular > 0.0:
            glare = self._highlight(warped, local_pts, rock.gloss_value, lighting.specular, light_dir)
            warped = np.asarray(cv2.add(warped, cv2.merge([glare, glare, glare]), dtype=cv2.CV_8U), dtype=np.uint8)
        roi = frame[y0:y1, x0:x1]
        if self.fast:
            roi[...] = _blend_u8(roi, warped, alpha, shadow, self.shadow_strength)
            return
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


def _tent_blur(mask: Image, radius: int) -> Image:
    """The stack blur's tent of ``radius`` as two box filters of radius + 1 (within a grey level of it):
    cheaper, and the same pixels whatever OpenCV's thread count, which the stack blur's are not."""
    size = (radius + 1, radius + 1)
    first = cv2.blur(mask, size, anchor=((radius + 1) // 2, (radius + 1) // 2), borderType=cv2.BORDER_REPLICATE)
    return np.asarray(
        cv2.blur(first, size, anchor=(radius // 2, radius // 2), borderType=cv2.BORDER_REPLICATE), dtype=np.uint8
    )


def _blend_u8(roi: Image, warped: Image, alpha: Image, shadow: Image, strength: float) -> Image:
    """``warped`` over ``roi`` darkened by ``shadow``, in 8-bit fixed point (within a grey level of the float
    blend): the belt keeps the weight (255 - alpha) * (255 - strength * shadow) / 255."""
    keep = cv2.convertScaleAbs(shadow, alpha=-strength, beta=255.0)
    rest = cv2.multiply(cv2.bitwise_not(alpha), keep, scale=1.0 / 255.0)
    over = cv2.multiply(warped, cv2.cvtColor(alpha, cv2.COLOR_GRAY2BGR), scale=1.0 / 255.0)
    under = cv2.multiply(roi, cv2.cvtColor(rest, cv2.COLOR_GRAY2BGR), scale=1.0 / 255.0)
    return np.asarray(cv2.add(over, under), dtype=np.uint8)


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
