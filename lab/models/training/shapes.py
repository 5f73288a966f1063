"""Synthetic shapes for MagicPoint pre-training (SuperPoint paper, section 4): grey images with known corners.

Each image is a smooth random background with a few primitives drawn on it: lines, triangles and
quadrilaterals (convex polygons), stars, checkerboards, cubes, stripes and ellipses (ellipses have no
corners: they teach the detector to ignore smooth curves). Every primitive is drawn in a colour that differs
from the background, later primitives occlude earlier ones, and a corner is kept only while it stays
visible: a corner under (or next to the edge of) a later primitive is dropped. Gaussian noise and blur are
applied last. Everything is deterministic from a ``numpy.random.Generator``; only numpy and OpenCV are used
(no torch).
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float32]
U8 = NDArray[np.uint8]

DEFAULT_SHAPE = (128, 160)  # H, W: multiples of 8 (the paper's 120 x 160 rounded up)


def _colour(rng: np.random.Generator, background: float | tuple[float, float], min_contrast: int = 40) -> int:
    """A grey level at least ``min_contrast`` away from the background level (or from all of a (lo, hi) range)."""
    lo, hi = background if isinstance(background, tuple) else (background, background)
    for _ in range(50):
        c = int(rng.integers(0, 256))
        if c <= lo - min_contrast or c >= hi + min_contrast:
            return c
    return 255 if 255 - hi >= lo else 0


def _background(rng: np.random.Generator, shape: tuple[int, int]) -> U8:
    h, w = shape
    base = rng.uniform(0, 255)
    small = rng.uniform(-1, 1, size=(int(rng.integers(2, 6)), int(rng.integers(2, 6))))
    smooth = cv2.resize(small.astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    img = base + rng.uniform(5, 20) * smooth
    # a few soft blobs, as the reference's background
    for _ in range(int(rng.integers(0, 6))):
        blob = np.zeros((h, w), np.float32)
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(5, w // 3)), int(rng.integers(5, h // 3)))
        cv2.ellipse(blob, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1.0, -1)
        img += rng.uniform(-15, 15) * cv2.GaussianBlur(blob, (0, 0), 6)
    return np.clip(img, 0, 255).astype(np.uint8)


def _angles_ok(pts: NDArray[np.float64], min_deg: float = 20.0, max_deg: float = 160.0) -> bool:
    """Every interior angle of the polygon within [min, max] degrees and no edge shorter than 6 px."""
    n = len(pts)
    for i in range(n):
        a, b, c = pts[i - 1], pts[i], pts[(i + 1) % n]
        u, v = a - b, c - b
        nu, nv = np.linalg.norm(u), np.linalg.norm(v)
        if nu < 6 or nv < 6:
            return False
        ang = np.degrees(np.arccos(np.clip(np.dot(u, v) / (nu * nv), -1, 1)))
        if not (min_deg <= ang <= max_deg):
            return False
    return True


class _Canvas:
    """The image being drawn, with the corners still visible."""

    def __init__(self, img: U8) -> None:
        self.img = img
        self.bg = float(img.mean())
        self.corners: list[NDArray[np.float64]] = []
        self.kernel = np.ones((5, 5), np.uint8)

    def local(self, mask: U8) -> tuple[float, float]:
        """Grey range (2nd-98th percentile) under ``mask`` (dilated): what a new primitive must stand out from."""
        sel = cv2.dilate(mask, self.kernel) > 0
        if not sel.any():
            return self.bg, self.bg
        lo, hi = np.percentile(self.img[sel], [2, 98])
        return float(lo), float(hi)

    def paint(self, mask: U8, colour: int, corners: NDArray[np.float64] | None) -> None:
        """Paint ``mask`` (uint8, 255 inside) in ``colour``; drop older corners it covers; add ``corners``."""
        h, w = self.img.shape
        if self.corners:
            near = cv2.dilate(mask, self.kernel) > 0
            kept = []
            for p in self.corners:
                x, y = round(p[0]), round(p[1])
                if not near[y, x]:
                    kept.append(p)
            self.corners = kept
        self.img[mask > 0] = colour
        if corners is not None:
            for p in np.asarray(corners, np.float64).reshape(-1, 2):
                if 0 <= p[0] <= w - 1 and 0 <= p[1] <= h - 1:
                    self.corners.append(p)


def _mask(shape: tuple[int, int]) -> U8:
    return np.zeros(shape, np.uint8)


def draw_lines(rng: np.random.Generator, cv: _Canvas) -> None:
    h, w = cv.img.shape
    for _ in range(int(rng.integers(1, 5))):
        p0 = np.array([rng.integers(0, w), rng.integers(0, h)], np.float64)
        p1 = np.array([rng.integers(0, w), rng.integers(0, h)], np.float64)
        if np.linalg.norm(p1 - p0) < 15:
            continue
        m = _mask((h, w))
        t = int(rng.integers(1, 4))
        cv2.line(m, tuple(int(v) for v in p0), tuple(int(v) for v in p1), 255, t)
        cv.paint(m, _colour(rng, cv.local(m)), np.stack([p0, p1]))


def draw_polygon(rng: np.random.Generator, cv: _Canvas) -> None:
    """A triangle or convex quadrilateral; its vertices are the corners."""
    h, w = cv.img.shape
    n = int(rng.choice([3, 4]))
    for _ in range(30):
        r = rng.uniform(0.1, 0.4) * min(h, w)
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = r * rng.uniform(0.6, 1.3, n)
        pts = np.round(np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1))
        hull = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2).astype(np.float64)
        if len(hull) == n and _angles_ok(hull):
            m = _mask((h, w))
            cv2.fillPoly(m, [hull.astype(np.int32)], 255)
            cv.paint(m, _colour(rng, cv.local(m)), hull)
            return


def draw_star(rng: np.random.Generator, cv: _Canvas) -> None:
    """Rays from a centre; the centre and the ray ends are corners."""
    h, w = cv.img.shape
    c = np.array([rng.integers(10, w - 10), rng.integers(10, h - 10)], np.float64)
    n = int(rng.integers(3, 6))
    base = np.sort(rng.uniform(0, 2 * np.pi, n))
    if n > 1 and np.min(np.diff(np.r_[base, base[0] + 2 * np.pi])) < 0.5:
        return
    length = rng.uniform(0.15, 0.4, n) * min(h, w)
    ends = np.round(c + np.stack([np.cos(base), np.sin(base)], 1) * length[:, None])
    m = _mask((h, w))
    t = int(rng.integers(1, 4))
    for e in ends:
        cv2.line(m, (int(c[0]), int(c[1])), (int(e[0]), int(e[1])), 255, t)
    cv.paint(m, _colour(rng, cv.local(m)), np.vstack([c[None], ends]))


def draw_checkerboard(rng: np.random.Generator, cv: _Canvas) -> None:
    """A perspective-warped checkerboard; every grid vertex is a corner."""
    h, w = cv.img.shape
    rows, cols = int(rng.integers(2, 6)), int(rng.integers(2, 6))
    size = rng.uniform(0.4, 0.8) * min(h, w)
    cell = size / max(rows, cols)
    grid = np.stack(np.meshgrid(np.arange(cols + 1) * cell, np.arange(rows + 1) * cell), -1).reshape(-1, 2)
    src = np.float32([[0, 0], [cols * cell, 0], [cols * cell, rows * cell], [0, rows * cell]])  # type: ignore[arg-type]  # cv2/numpy stubs
    cx, cy = rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h
    ang = rng.uniform(0, 2 * np.pi)
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    dst = (src - src.mean(0)) @ rot.T + [cx, cy] + rng.uniform(-0.15, 0.15, (4, 2)) * size
    hom = cv2.getPerspectiveTransform(src, dst.astype(np.float32))  # type: ignore[call-overload]  # cv2/numpy stubs
    pts = cv2.perspectiveTransform(grid.reshape(-1, 1, 2).astype(np.float64), hom).reshape(rows + 1, cols + 1, 2)
    pts = np.round(pts)
    whole = _mask((h, w))
    cv2.fillPoly(whole, [pts[[0, 0, -1, -1], [0, -1, -1, 0]].astype(np.int32)], 255)
    c0 = _colour(rng, cv.local(whole))
    c1 = _colour(rng, c0, 50)
    cv.paint(whole, c0, None)
    m = _mask((h, w))
    for i in range(rows):
        for j in range(cols):
            if (i + j) % 2:
                quad = np.array([pts[i, j], pts[i, j + 1], pts[i + 1, j + 1], pts[i + 1, j]], np.int32)
                cv2.fillPoly(m, [quad], 255)
    cv.img[m > 0] = c1
    for p in pts.reshape(-1, 2):
        if 0 <= p[0] <= w - 1 and 0 <= p[1] <= h - 1:
            cv.corners.append(p)  # type: ignore[arg-type]  # cv2/numpy stubs


def draw_stripes(rng: np.random.Generator, cv: _Canvas) -> None:
    """Parallel stripes clipped to a parallelogram; the stripe ends are the corners."""
    h, w = cv.img.shape
    n = int(rng.integers(2, 6))
    length = rng.uniform(0.3, 0.7) * min(h, w)
    width = rng.uniform(4, 10)
    gap = width + rng.uniform(3, 10)
    ang = rng.uniform(0, np.pi)
    d = np.array([np.cos(ang), np.sin(ang)])
    nrm = np.array([-d[1], d[0]])
    origin = np.array([rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h])
    colour = _colour(rng, cv.bg)
    for k in range(n):
        a = origin + nrm * gap * k
        quad = np.round(np.stack([a, a + d * length, a + d * length + nrm * width, a + nrm * width]))
        m = _mask((h, w))
        cv2.fillPoly(m, [quad.astype(np.int32)], 255)
        cv.paint(m, colour, quad)


def draw_cube(rng: np.random.Generator, cv: _Canvas) -> None:
    """Three visible faces of a box in shades of grey; its 7 visible vertices are the corners."""
    h, w = cv.img.shape
    s = rng.uniform(0.15, 0.3) * min(h, w)
    c = np.array([rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h])
    a0 = rng.uniform(0, 2 * np.pi)
    vecs = []
    for k in range(3):  # three axis images spread around the circle
        ang = a0 + k * 2 * np.pi / 3 + rng.uniform(-0.3, 0.3)
        vecs.append(np.array([np.cos(ang), np.sin(ang)]) * s * rng.uniform(0.7, 1.3))
    u, v, t = vecs
    faces = [(u, v), (v, t), (t, u)]
    verts = [c, c + u, c + v, c + t, c + u + v, c + v + t, c + t + u]
    colours = [_colour(rng, cv.bg) for _ in range(3)]
    for (p, q), col in zip(faces, colours, strict=True):
        quad = np.round(np.stack([c, c + p, c + p + q, c + q]))
        m = _mask((h, w))
        cv2.fillPoly(m, [quad.astype(np.int32)], 255)
        cv.paint(m, col, None)
    # faces of one colour pair may hide an edge: require pairwise contrast, else drop the cube's corners
    if min(abs(colours[0] - colours[1]), abs(colours[1] - colours[2]), abs(colours[2] - colours[0])) >= 20:
        for p in np.round(np.stack(verts)):
            if 0 <= p[0] <= w - 1 and 0 <= p[1] <= h - 1:
                cv.corners.append(p)


def draw_ellipses(rng: np.random.Generator, cv: _Canvas) -> None:
    h, w = cv.img.shape
    for _ in range(int(rng.integers(1, 4))):
        m = _mask((h, w))
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(5, w // 4)), int(rng.integers(5, h // 4)))
        cv2.ellipse(m, centre, axes, float(rng.uniform(0, 180)), 0, 360, 255, -1)
        cv.paint(m, _colour(rng, cv.local(m)), None)


PRIMITIVES: dict[str, Callable[[np.random.Generator, _Canvas], None]] = {
    "lines": draw_lines,
    "polygon": draw_polygon,
    "star": draw_star,
    "checkerboard": draw_checkerboard,
    "stripes": draw_stripes,
    "cube": draw_cube,
    "ellipses": draw_ellipses,
}


def render_shapes(
    rng: np.random.Generator,
    shape: tuple[int, int] = DEFAULT_SHAPE,
    primitives: tuple[str, ...] | None = None,
    noise: float = 0.02,
    blur: float = 0.8,
) -> tuple[FloatArray, FloatArray]:
    """One synthetic image: (H, W) float32 in [0, 1] and the (N, 2) float32 visible corners (x, y) in pixels.

    ``primitives``: the primitives to draw, in order (default: 1-3 random ones, occasionally with ellipses).
    ``noise``: standard deviation of the additive Gaussian noise (in [0, 1] units); ``blur``: Gaussian
    sigma in pixels (0: none).
    """
    cv = _Canvas(_background(rng, shape))
    if primitives is None:
        names = [n for n in PRIMITIVES if n != "ellipses"]
        chosen = [names[int(i)] for i in rng.integers(0, len(names), int(rng.integers(1, 4)))]
        if rng.random() < 0.3:
            chosen.insert(int(rng.integers(0, len(chosen) + 1)), "ellipses")
        primitives = tuple(chosen)
    for name in primitives:
        PRIMITIVES[name](rng, cv)
    img = cv.img.astype(np.float32) / 255.0
    if blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur)  # type: ignore[assignment]  # cv2/numpy stubs
    if noise > 0:
        img = img + rng.normal(0.0, noise, img.shape).astype(np.float32)
    img = np.clip(img, 0.0, 1.0).astype(np.float32)
    pts = np.asarray(cv.corners, np.float32).reshape(-1, 2)
    if len(pts):
        pts = np.unique(pts, axis=0)
    return img, pts
