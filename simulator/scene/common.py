"""Array and kind types, and the constants the parts of a scene share."""

from __future__ import annotations

from typing import Literal

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
Float32Array = npt.NDArray[np.float32]
Image = npt.NDArray[np.uint8]
RockKind = Literal["coal", "gangue"]
# Anything lying on the belt: rocks, and the foreign objects of complex-belt scenes (wood, rubber, ...).
ObjectKind = Literal["coal", "gangue", "foreign"]
RotatedRect = tuple[tuple[float, float], tuple[float, float], float]

_KIND_CODE: dict[str, int] = {"coal": 1, "gangue": 2, "foreign": 3}
# Sub-pixel precision of cv2.fillPoly: 4 fractional bits.
_SHIFT = 4
_SHIFT_SCALE = float(1 << _SHIFT)
