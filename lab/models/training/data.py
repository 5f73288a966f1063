"""Training images for homographic adaptation, joint SuperPoint training and SuperGlue: grey float32 in [0, 1].

Three sources, loaded once and kept in memory (random crops are cut from them on the fly):

- folders of a plant's own belt images (png, jpg, bmp, tif, searched recursively);
- benchmark scenes rendered by :mod:`simulator.datasets` at seeds that the benchmark never uses
  (``TRAIN_SEED_BASE + i``; the benchmark renders seed 0), both the recognition and the sorting image;
- scikit-image's bundled photographs (textures and natural scenes, offline).

No torch here.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float32]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
TRAIN_SEED_BASE = 1000  # benchmark scenes use seed 0: training renders seed TRAIN_SEED_BASE + i
# skimage.data photos that load offline (grey or colour; colour is converted)
PHOTOS = (
    "astronaut", "brick", "camera", "cat", "chelsea", "coffee", "coins", "colorwheel", "gravel", "grass",
    "hubble_deep_field", "immunohistochemistry", "moon", "page", "retina", "rocket", "text", "rough_wall",
)  # fmt: skip
MAX_SIDE = 720  # larger images are downscaled once (the sorting camera's 1440 x 1080 -> 720 x 540)


def to_grey(image: NDArray[np.generic]) -> FloatArray:
    """Any uint8/uint16/float image, grey or BGR/BGRA -> (H, W) float32 in [0, 1]."""
    img = np.asarray(image)
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[:, :, :3]
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.shape[2] == 3 else img[:, :, 0]
    if img.dtype == np.uint8:
        out = img.astype(np.float32) / 255.0
    elif img.dtype == np.uint16:
        out = img.astype(np.float32) / 65535.0
    else:
        out = img.astype(np.float32)
        lo, hi = float(out.min()), float(out.max())
        out = (out - lo) / max(hi - lo, 1e-6) if (lo < 0 or hi > 1) else out
    return np.ascontiguousarray(out, dtype=np.float32)


def _limit(img: FloatArray, max_side: int = MAX_SIDE) -> FloatArray:
    h, w = img.shape
    s = max_side / max(h, w)
    if s < 1:
        img = cv2.resize(img, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)  # type: ignore[assignment]  # cv2/numpy stubs
    return img


@dataclass
class ImagePool:
    """Grey training images with a name for each (for the recipe's record)."""

    images: list[FloatArray] = field(default_factory=list)
    names: list[str] = field(default_factory=list)

    def add(self, name: str, image: FloatArray) -> None:
        self.images.append(_limit(image))
        self.names.append(name)

    def extend(self, other: ImagePool) -> None:
        self.images.extend(other.images)
        self.names.extend(other.names)

    def __len__(self) -> int:
        return len(self.images)

    def split(self, rng: np.random.Generator, held_out: int) -> tuple[ImagePool, ImagePool]:
        """(training, held-out) by image; the held-out pool keeps at least one image of each source if it can."""
        n = len(self)
        if n < 2 or held_out <= 0:
            return self, ImagePool(list(self.images), list(self.names))
        order = rng.permutation(n)
        k = max(1, min(held_out, n // 5))
        held, train = sorted(order[:k].tolist()), sorted(order[k:].tolist())
        return (
            ImagePool([self.images[i] for i in train], [self.names[i] for i in train]),
            ImagePool([self.images[i] for i in held], [self.names[i] for i in held]),
        )

    def crop(
        self, rng: np.random.Generator, shape: tuple[int, int], scale: tuple[float, float] = (0.5, 1.0)
    ) -> FloatArray:
        """A random crop resized to ``shape`` (H, W). The crop covers ``shape / s`` source pixels with s drawn
        from ``scale`` (s <= 1 zooms out), clipped to what the image holds."""
        img = self.images[int(rng.integers(0, len(self.images)))]
        return random_crop(rng, img, shape, scale)


def random_crop(
    rng: np.random.Generator, img: FloatArray, shape: tuple[int, int], scale: tuple[float, float] = (0.5, 1.0)
) -> FloatArray:
    oh, ow = shape
    h, w = img.shape
    s = float(rng.uniform(*scale))
    ch, cw = oh / s, ow / s
    fit = min(1.0, h / ch, w / cw)  # the crop must fit in the image
    ch, cw = max(8, int(ch * fit)), max(8, int(cw * fit))
    y = int(rng.integers(0, h - ch + 1))
    x = int(rng.integers(0, w - cw + 1))
    patch = img[y : y + ch, x : x + cw]
    interp = cv2.INTER_AREA if ch > oh else cv2.INTER_LINEAR
    out = cv2.resize(patch, (ow, oh), interpolation=interp)
    if rng.random() < 0.5:
        out = out[:, ::-1]
    return np.ascontiguousarray(out, dtype=np.float32)


def load_folders(dirs: Iterable[Path | str]) -> ImagePool:
    """Every image file under ``dirs`` (recursively, sorted by path); unreadable files are skipped."""
    pool = ImagePool()
    for d in dirs:
        root = Path(d)
        if not root.is_dir():
            raise FileNotFoundError(f"training image folder {root} does not exist")
        for path in sorted(p for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()):
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if img is not None and img.size:
                pool.add(str(path), to_grey(img))
    return pool


def render_belt_scenes(
    count: int, seed_base: int = TRAIN_SEED_BASE, log: Callable[[str], None] | None = None
) -> ImagePool:
    """``count`` simulator pairs at seeds ``seed_base + i``, cycling over datasets and levels;
    both images of each pair (recognition 455 x 360 and sorting 1440 x 1080, the latter downscaled)."""
    from simulator.datasets import DATASETS, make_pair

    if seed_base == 0:
        raise ValueError("seed 0 renders the benchmark's own scenes: train on other seeds")
    combos = [(ds.name, lv) for ds in DATASETS.values() for lv in ds.level_names]
    pool = ImagePool()
    for i in range(count):
        name, level = combos[i % len(combos)]
        seed = seed_base + i
        pair = make_pair(name, level, i // len(combos), seed)
        pool.add(f"sim:{name}/{level}/{i // len(combos)}@{seed}:recognition", to_grey(pair.recognition))
        pool.add(f"sim:{name}/{level}/{i // len(combos)}@{seed}:sorting", to_grey(pair.sorting))
        if log is not None and (i + 1) % 20 == 0:
            log(f"rendered {i + 1}/{count} belt scenes")
    return pool


def load_photos(names: Iterable[str] = PHOTOS) -> ImagePool:
    """scikit-image's bundled photographs (those that load offline; missing ones are skipped)."""
    import skimage.data

    pool = ImagePool()
    for name in names:
        fn = getattr(skimage.data, name, None)
        if fn is None:
            continue
        try:
            img = np.asarray(fn())
        except Exception:
            continue
        if img.ndim == 3 and img.shape[2] >= 3:
            img = img[:, :, 2::-1] if img.shape[2] == 3 else img[:, :, [2, 1, 0]]  # RGB -> BGR for to_grey
        pool.add(f"skimage:{name}", to_grey(img))
    return pool
