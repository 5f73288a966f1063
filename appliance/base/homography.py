"""Points through a planar homography (numpy only)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def project_points(h: npt.ArrayLike, points: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """(N, 2) points (any array of N x, y pairs) through a 3x3 homography, as (N, 2) float64."""
    m = np.asarray(h, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    if p.size % 2:
        raise ValueError(f"expected (N, 2) points, got shape {p.shape}")
    p = p.reshape(-1, 2)
    q = p @ m[:2, :2].T + m[:2, 2]
    w = p @ m[2, :2] + m[2, 2]
    return np.asarray(q / w[:, None], dtype=np.float64)
