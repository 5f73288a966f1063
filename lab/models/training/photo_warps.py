"""Real photographs under random homographies, as matcher training samples (no torch here).

Fine-tuning the matcher on belt scenes alone made it forget some of what the published network learned from
real photographs (fewer real photo warps matched within 3 px than by the published network). Mixing these
samples into the fine-tuning rehearses that: each is one whole-image matcher call, the recognition-sized
crop of a photo against the photo seen through a random rotation, scale and mild perspective with a gain /
offset change and noise. The photos are disjoint from every check: GD-PH's (simulator.photos) and
tools/matcher_photo_warps.py's.

``warp_scene`` is also the matcher tests' scene (tests/photo_scenes.py).
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from appliance.models.runtime import Models
from lab.models.training.matcher_data import MatcherSample
from simulator.photos import OPENCV_DOC_DATA  # one place says where Debian puts opencv-doc's images

REC_W, REC_H = 455, 360  # recognition image
SORT_W, SORT_H = 640, 480  # the sorting view
# Neither GD-PH's nor the photo-warp check's: what the fine-tuning may learn from.
TRAINING_SKIMAGE = ("camera", "coins", "immunohistochemistry", "retina", "cell", "moon")
TRAINING_OPENCV_DOC = (
    "aloeL.jpg",
    "apple.jpg",
    "basketball1.png",
    "box_in_scene.png",
    "ela_original.jpg",
    "licenseplate_motion.jpg",
    "Blender_Suzanne1.jpg",
)
PHOTO_SCENE_BASE = -1  # photo samples take scene ids -1, -2, ...: below every belt scene, never held out


def skimage_photo(name: str) -> np.ndarray:
    """A scikit-image sample photo as BGR uint8."""
    import skimage.data

    img = getattr(skimage.data, name)()
    img = img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    return np.ascontiguousarray(cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2BGR))


def training_photos() -> list[tuple[str, np.ndarray]]:
    """(name, BGR image) of every training photo; FileNotFoundError naming what is missing."""
    out = [(f"skimage/{n}", skimage_photo(n)) for n in TRAINING_SKIMAGE]
    missing = []
    for name in TRAINING_OPENCV_DOC:
        img = cv2.imread(str(OPENCV_DOC_DATA / name), cv2.IMREAD_COLOR)
        if img is None:
            missing.append(name)
        else:
            out.append((f"opencv-doc/{name}", img))
    if missing:
        raise FileNotFoundError(
            f"photo-warp samples need Debian's opencv-doc images under {OPENCV_DOC_DATA} (missing: "
            f"{', '.join(missing)}); install the package opencv-doc, or pass --photo-warps 0"
        )
    return out


def warp_scene(photo: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(recognition 455x360, sorting view 640x480, true homography recognition px -> sorting px).

    The recognition image is a crop of the photo (enlarged so that the crop has surroundings); the sorting view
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


def photo_samples(
    count: int, models: Models, *, seed: int = 0, log: Callable[[str], None] | None = None
) -> list[MatcherSample]:
    """``count`` photo-warp matcher calls, cycling through the training photos, extracted with the models'
    keypoint budgets (whole images, as the published network was trained and as the check runs)."""
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    if count == 0:
        return []
    photos = training_photos()
    rng = np.random.default_rng([seed, 0x70A7])
    out: list[MatcherSample] = []
    for k in range(count):
        name, photo = photos[k % len(photos)]
        rec, sort, h_true = warp_scene(photo, rng)
        f0 = models.extractor.extract(rec, top_k=models.settings.top_k_recognition)
        f1 = models.extractor.extract(sort, top_k=models.settings.top_k_sorting)
        out.append(
            MatcherSample(
                kpts0=f0.keypoints,
                desc0=f0.descriptors,
                size0=(REC_W, REC_H),
                kpts1=f1.keypoints,
                desc1=f1.descriptors,
                size1=(SORT_W, SORT_H),
                src=f0.keypoints.astype(np.float64),
                dst=f1.keypoints.astype(np.float64),
                homography=np.asarray(h_true, np.float64),
                recognition_shape=(REC_H, REC_W),
                sorting_shape=(SORT_H, SORT_W),
                level=("photo", name),
                scene=PHOTO_SCENE_BASE - k,
                first=True,
            )
        )
        if log is not None and (k + 1) % 200 == 0:
            log(f"warped and extracted {k + 1}/{count} photo samples")
    return out
