"""Real photographs for the held-out validation dataset (GD-PH): surfaces nothing in the project was tuned on.

The benchmark's own rocks are procedural textures with three scikit-image photos mixed in (gravel, moon,
grass: simulator.scene.textures._PhotoBank), and the matcher fine-tuning (``gangue models finetune``) renders those
same rocks. A matcher that learned the simulator's textures would look better on the seed's datasets than
it is. GD-PH dresses every rock in a patch of a photograph from a different set: Debian's opencv-doc images
(installed by ``make``) and scikit-image photos other than the three, none of them rock or belt pictures.

Photos are read once per process, as grey float32 (0..255).
"""

from __future__ import annotations

import functools
import importlib.util
import os
from pathlib import Path

import cv2
import numpy as np

from simulator.scene import Float32Array

OPENCV_DOC_DATA = Path("/usr/share/doc/opencv-doc/examples/data")
OPENCV_DOC_ENV = "GANGUE_OPENCV_DOC_DATA"  # another copy of that folder (a machine without the package)
# Natural, textured photographs; no charts, text, logos or synthetic renders.
OPENCV_DOC_PHOTOS = (
    "baboon.jpg",
    "fruits.jpg",
    "building.jpg",
    "home.jpg",
    "aero1.jpg",
    "board.jpg",
    "butterfly.jpg",
    "starry_night.jpg",
    "stuff.jpg",
    "messi5.jpg",
    "orange.jpg",
    "graf1.png",
    "leuvenA.jpg",
    "rubberwhale1.png",
    "squirrel_cls.jpg",
)
SKIMAGE_PHOTOS = ("astronaut.png", "brick.png", "coffee.png", "chelsea.png", "rocket.jpg", "motorcycle_left.png")
MIN_SIDE_PX = 200  # smaller pictures are icons, not surfaces


class PhotosMissing(FileNotFoundError):
    """The validation photos are not installed; the message says which and how to install them."""


def _skimage_data() -> Path | None:
    spec = importlib.util.find_spec("skimage")
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(next(iter(spec.submodule_search_locations))) / "data"


def _read(path: Path) -> Float32Array | None:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None or min(img.shape[:2]) < MIN_SIDE_PX:
        return None
    return np.asarray(img, dtype=np.float32)


def validation_photos(
    opencv_doc: Path | None = None, skimage_data: Path | None = None
) -> tuple[tuple[str, Float32Array], ...]:
    """(name, grey image) of every validation photo, in a fixed order. All are required: with fewer the
    dataset would be a different one, so a missing photo raises PhotosMissing naming it and the fix.
    ``opencv_doc``: default $GANGUE_OPENCV_DOC_DATA, else Debian's folder; ``skimage_data``: scikit-image's
    data folder (default: the installed package's)."""
    doc = opencv_doc or Path(os.environ.get(OPENCV_DOC_ENV) or OPENCV_DOC_DATA)
    return _load(doc, skimage_data if skimage_data is not None else _skimage_data())


def clear_cache() -> None:
    """Forget the photos read (tests: a fresh process reads them again)."""
    _load.cache_clear()


def _read_all(
    folder: Path | None, names: tuple[str, ...], label: str
) -> tuple[list[tuple[str, Float32Array]], list[str]]:
    found, missing = [], []
    for name in names:
        img = None if folder is None else _read(folder / name)
        if img is None:
            missing.append(name)
        else:
            img.setflags(write=False)
            found.append((f"{label}/{name}", img))
    return found, missing


@functools.lru_cache(maxsize=2)
def _load(opencv_doc: Path, data: Path | None) -> tuple[tuple[str, Float32Array], ...]:
    doc_found, missing = _read_all(opencv_doc, OPENCV_DOC_PHOTOS, "opencv-doc")
    if missing:
        raise PhotosMissing(
            f"GD-PH needs Debian's opencv-doc photos under {opencv_doc} (missing or unreadable: "
            f"{', '.join(missing)}); install the package opencv-doc (`make` does where apt is available)"
        )
    sk_found, missing = _read_all(data, SKIMAGE_PHOTOS, "skimage")
    if missing:
        raise PhotosMissing(
            f"GD-PH needs scikit-image's sample photos ({', '.join(missing)} not found under "
            f"{data or 'an installed skimage'}); scikit-image is a dev dependency: `make venv` installs it"
        )
    return tuple(doc_found + sk_found)
