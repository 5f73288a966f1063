"""Real photos under known warps, for the matcher tests: a recognition crop and a warped, noisy sorting view."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

# The scenes are the package's (the fine-tuning rehearses on the same kind of warp, of other photos).
from lab.models.training.photo_warps import REC_H, REC_W, SORT_H, SORT_W
from lab.models.training.photo_warps import skimage_photo as _photo
from lab.models.training.photo_warps import warp_scene as _scene
from simulator.photos import OPENCV_DOC_DATA

__all__ = ["REC_H", "REC_W", "SORT_H", "SORT_W", "_photo", "_scene"]


def _corner_error(h_true: np.ndarray, h_est: np.ndarray) -> float:
    c = np.array([[0, 0], [REC_W - 1, 0], [REC_W - 1, REC_H - 1], [0, REC_H - 1]], np.float64).reshape(-1, 1, 2)
    return float(
        np.linalg.norm(cv2.perspectiveTransform(c, h_true) - cv2.perspectiveTransform(c, h_est), axis=2).mean()
    )


OPENCV_DATA = str(OPENCV_DOC_DATA)


def opencv_photo(name: str) -> np.ndarray | None:
    """A photo of Debian's opencv-doc (BGR), None when the package is not installed."""
    img = cv2.imread(f"{OPENCV_DATA}/{name}", cv2.IMREAD_COLOR)
    return None if img is None else np.ascontiguousarray(img)


def locate_homography(models: Any, rec: np.ndarray, sort: np.ndarray) -> tuple[np.ndarray | None, int]:
    """Extract both images with the models' budgets, match, PROSAC: (homography or None, match count)."""
    f0 = models.extractor.extract(rec, top_k=models.settings.top_k_recognition)
    f1 = models.extractor.extract(sort, top_k=models.settings.top_k_sorting)
    m = models.matcher.match_features(f0, f1)
    assert np.all(np.diff(m.confidences) <= 0), "matches must come best first (PROSAC)"
    if len(m) < 4:
        return None, len(m)
    src, dst = f0.keypoints[m.matches[:, 0]], f1.keypoints[m.matches[:, 1]]
    h_est, _ = cv2.findHomography(src, dst, cv2.USAC_PROSAC, 3.0)
    return h_est, len(m)
