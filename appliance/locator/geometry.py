"""From matched points to a verified homography and the target outline in the sorting image.

Shared by every matching backend so that the same checks guard whatever reaches the PLC.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from appliance.config import GeometrySettings

METHODS = {"prosac": cv2.USAC_PROSAC, "ransac": cv2.RANSAC, "magsac": cv2.USAC_MAGSAC}


@dataclass(frozen=True)
class HomographyFit:
    homography: np.ndarray | None
    inlier_mask: np.ndarray  # bool per match
    reason: str | None  # None when the fit passed every check

    @property
    def inliers(self) -> int:
        return int(self.inlier_mask.sum())


def fit_homography(
    src: np.ndarray, dst: np.ndarray, settings: GeometrySettings, target_polygon: np.ndarray
) -> HomographyFit:
    """Robust fit of dst ~ H src. ``src``/``dst`` must be sorted best match first (PROSAC relies on it)."""
    n = len(src)
    none = np.zeros(n, dtype=bool)
    if n < max(4, settings.min_inliers):
        return HomographyFit(None, none, "few_matches")
    h, mask = cv2.findHomography(
        src.reshape(-1, 1, 2).astype(np.float32),
        dst.reshape(-1, 1, 2).astype(np.float32),
        METHODS[settings.method],
        settings.reproj_threshold_px,
        maxIters=5000,
        confidence=0.999,
    )
    if h is None or mask is None:
        return HomographyFit(None, none, "no_homography")
    inliers = mask.ravel().astype(bool)
    if settings.refine and inliers.sum() >= 8:
        h, inliers = _refine(src, dst, h, inliers, settings.reproj_threshold_px)
    if inliers.sum() < settings.min_inliers:
        return HomographyFit(h, inliers, "few_inliers")
    if inliers.sum() / n < settings.min_inlier_ratio:
        return HomographyFit(h, inliers, "low_inlier_ratio")
    return HomographyFit(h, inliers, check_homography(h, settings, target_polygon))


def _refine(
    src: np.ndarray, dst: np.ndarray, h: np.ndarray, inliers: np.ndarray, threshold: float
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares refit on the inliers, then the inlier set again under the refit: the robust
    estimate comes from a minimal sample, the refit from every consistent match."""
    h2, _ = cv2.findHomography(src[inliers].astype(np.float32), dst[inliers].astype(np.float32), 0)
    if h2 is None or not np.all(np.isfinite(h2)):
        return h, inliers
    residual = np.linalg.norm(project(h2, src) - dst, axis=1)
    again = residual < threshold
    if again.sum() < 8:
        return h, inliers
    return h2, again


def check_homography(h: np.ndarray, settings: GeometrySettings, target_polygon: np.ndarray) -> str | None:
    """Reject homographies a flat rock seen from above cannot produce."""
    if not np.all(np.isfinite(h)) or abs(h[2, 2]) < 1e-12:
        return "degenerate_homography"
    h = h / h[2, 2]
    pts = np.asarray(target_polygon, dtype=np.float64).reshape(-1, 2)
    w = h[2, 0] * pts[:, 0] + h[2, 1] * pts[:, 1] + 1.0
    if np.any(w <= 0):
        return "degenerate_homography"
    if w.max() / w.min() > settings.max_perspective_ratio:
        return "perspective"
    # Linear part at the target centre (Jacobian of the projective map there).
    cx, cy = pts.mean(axis=0)
    wc = h[2, 0] * cx + h[2, 1] * cy + 1.0
    u = (h[0, 0] * cx + h[0, 1] * cy + h[0, 2]) / wc
    v = (h[1, 0] * cx + h[1, 1] * cy + h[1, 2]) / wc
    jac = (
        np.array([[h[0, 0] - u * h[2, 0], h[0, 1] - u * h[2, 1]], [h[1, 0] - v * h[2, 0], h[1, 1] - v * h[2, 1]]]) / wc
    )
    det = np.linalg.det(jac)
    if det <= 0:
        return "reflection"
    scale = float(np.sqrt(det))
    lo, hi = settings.scale_range
    if not lo <= scale <= hi:
        return "scale_out_of_range"
    sv = np.linalg.svd(jac, compute_uv=False)
    if sv[0] / sv[1] > settings.max_anisotropy:
        return "anisotropic"
    return None


def project(h: np.ndarray, points: np.ndarray) -> np.ndarray:
    return cv2.perspectiveTransform(np.asarray(points, np.float64).reshape(-1, 1, 2), h).reshape(-1, 2)
