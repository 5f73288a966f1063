"""Real photos under known warps, for the matcher tests: a recognition crop and a warped, noisy sorting view."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import skimage.data

REC_W, REC_H = 455, 360  # recognition image
SORT_W, SORT_H = 640, 480  # sorting crop


def _photo(name: str) -> np.ndarray:
    img = getattr(skimage.data, name)()
    img = img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    return cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2BGR)


def _scene(photo: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(recognition 455x360, sorting crop 640x480, true homography recognition px -> sorting px).

    The recognition image is a crop of the photo (enlarged so that the crop has surroundings); the sorting crop
    sees the whole photo through a random homography: rotation up to 30 deg, scale 0.7-1.4, mild perspective,
    a shift, then a gain/offset change and Gaussian noise.
    """
    f = max(1.0, 1.6 * REC_W / photo.shape[1], 1.6 * REC_H / photo.shape[0])
    big = cv2.resize(photo, None, fx=f, fy=f, interpolation=cv2.INTER_CUBIC)
    bh, bw = big.shape[:2]
    ox = (bw - REC_W) // 2 + int(rng.integers(-20, 21))
    oy = (bh - REC_H) // 2 + int(rng.integers(-20, 21))
    rec = np.ascontiguousarray(big[oy : oy + REC_H, ox : ox + REC_W])
    a, s = np.deg2rad(rng.uniform(-30, 30)), rng.uniform(0.7, 1.4)
    rot = np.eye(3)
    rot[:2, :2] = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    persp = np.eye(3)
    persp[2, :2] = rng.uniform(-3e-4, 3e-4, 2)
    to_origin, to_view, crop = np.eye(3), np.eye(3), np.eye(3)
    to_origin[:2, 2] = [-REC_W / 2, -REC_H / 2]
    to_view[:2, 2] = [SORT_W / 2 + rng.uniform(-30, 30), SORT_H / 2 + rng.uniform(-30, 30)]
    crop[:2, 2] = [-ox, -oy]
    h_true = to_view @ rot @ persp @ to_origin
    sort = cv2.warpPerspective(big, h_true @ crop, (SORT_W, SORT_H), flags=cv2.INTER_LINEAR)
    noisy = sort.astype(np.float32) * rng.uniform(0.75, 1.3) + rng.uniform(-20, 20) + rng.normal(0, 4, sort.shape)
    return rec, np.clip(noisy, 0, 255).astype(np.uint8), h_true / h_true[2, 2]


def _corner_error(h_true: np.ndarray, h_est: np.ndarray) -> float:
    c = np.array([[0, 0], [REC_W - 1, 0], [REC_W - 1, REC_H - 1], [0, REC_H - 1]], np.float64).reshape(-1, 1, 2)
    return float(
        np.linalg.norm(cv2.perspectiveTransform(c, h_true) - cv2.perspectiveTransform(c, h_est), axis=2).mean()
    )


OPENCV_DATA = "/usr/share/doc/opencv-doc/examples/data"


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
