"""From matched points to a verified homography and the target outline in the sorting image.

Shared by every matching backend so that the same checks guard whatever reaches the PLC.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from appliance.base.homography import project_points as project
from appliance.locator.settings import GeometrySettings

METHODS = {"prosac": cv2.USAC_PROSAC, "ransac": cv2.RANSAC, "magsac": cv2.USAC_MAGSAC}


@dataclass(frozen=True)
class HomographyFit:
    homography: np.ndarray | None
    inlier_mask: np.ndarray  # bool per match
    reason: str | None  # None when the fit passed every check
    model: str = "homography"  # or "similarity": the fallback of a homography refused for its shape

    @property
    def inliers(self) -> int:
        return int(self.inlier_mask.sum())


def robust_homography(
    src: np.ndarray,
    dst: np.ndarray,
    settings: GeometrySettings,
    max_iters: int | None = None,
    confidence: float | None = None,
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``cv2.findHomography`` with the configured estimator, threshold, sample budget and stopping confidence
    (``max_iters`` / ``confidence`` override the last two); (H, inlier mask), None on failure.
    ``src``/``dst`` best match first (PROSAC relies on it)."""
    h, mask = cv2.findHomography(
        src.reshape(-1, 1, 2).astype(np.float32),
        dst.reshape(-1, 1, 2).astype(np.float32),
        METHODS[settings.method],
        settings.reproj_threshold_px,
        maxIters=settings.max_iters if max_iters is None else max_iters,
        confidence=settings.confidence if confidence is None else confidence,
    )
    return h, mask


def agreeing(h: np.ndarray, src: np.ndarray, dst: np.ndarray, threshold_px: float | np.ndarray) -> np.ndarray:
    """Per match, whether ``h`` takes its recognition point within ``threshold_px`` (one for all, or one per
    match) of its sorting point."""
    return np.asarray(np.linalg.norm(project(h, src) - dst, axis=1) < threshold_px, dtype=bool)


def inlier_thresholds(settings: GeometrySettings, use: np.ndarray) -> np.ndarray | float:
    """Per match, how close a fit must take it to count as an inlier: ``reproj_threshold_px`` for the
    matches the robust fit drew from (``use``), ``weak_match_threshold_px`` (when set) for the rest, whose
    only evidence is that the fit agrees with them."""
    weak = settings.weak_match_threshold_px
    if weak <= 0 or use.all():
        return settings.reproj_threshold_px
    return np.where(use, settings.reproj_threshold_px, weak)


def fit_homography(
    src: np.ndarray,
    dst: np.ndarray,
    settings: GeometrySettings,
    target_polygon: np.ndarray,
    sample: np.ndarray | None = None,
) -> HomographyFit:
    """Robust fit of dst ~ H src. ``src``/``dst`` must be sorted best match first (PROSAC relies on it).
    ``sample`` (bool per match, default all): the matches the robust estimator draws from and counts; with
    ``settings.refine`` the least-squares refit then re-selects the inliers among all matches."""
    n = len(src)
    none = np.zeros(n, dtype=bool)
    use = sample_mask(sample, n)
    if use.sum() < max(4, settings.min_inliers):
        return HomographyFit(None, none, "few_matches")
    h, mask = robust_homography(src[use], dst[use], settings)
    if h is None or mask is None:
        return HomographyFit(None, none, "no_homography")
    inliers = none.copy()
    inliers[use] = mask.ravel().astype(bool)
    if settings.refine and inliers.sum() >= 8:
        h, inliers = _refine(src, dst, h, inliers, inlier_thresholds(settings, use))
    fit = _verified(h, inliers, n, settings, target_polygon, "homography")
    if fit.reason in SHAPE_REASONS and settings.similarity_fallback:
        similar = fit_similarity(src, dst, settings, target_polygon, use)
        if similar.reason is None:
            return similar
    return fit


def sample_mask(sample: np.ndarray | None, n: int) -> np.ndarray:
    """The robust fit's sample as a bool mask over the ``n`` matches (None: all of them)."""
    use = np.ones(n, dtype=bool) if sample is None else np.asarray(sample, dtype=bool).ravel()
    if len(use) != n:
        raise ValueError(f"sample has {len(use)} entries for {n} matches")
    return use


# Refusals for the shape of the homography, not for a lack of support: its inliers may still be right.
SHAPE_REASONS = ("perspective", "anisotropic")


def _verified(
    h: np.ndarray, inliers: np.ndarray, n: int, settings: GeometrySettings, target_polygon: np.ndarray, model: str
) -> HomographyFit:
    """The checks every fit passes, in order: enough inliers, a high enough inlier ratio (among the first
    ``n`` matches, the matcher's), a shape a flat rock seen from above can have."""
    if inliers.sum() < settings.min_inliers:
        return HomographyFit(h, inliers, "few_inliers", model)
    if inliers[:n].sum() / n < settings.min_inlier_ratio:
        return HomographyFit(h, inliers, "low_inlier_ratio", model)
    return HomographyFit(h, inliers, check_homography(h, settings, target_polygon), model)


def _as_homography(m: np.ndarray | None) -> np.ndarray | None:
    """A 2x3 similarity from ``cv2.estimateAffinePartial2D`` as a 3x3 homography."""
    return None if m is None else np.vstack([m.astype(np.float64), [0.0, 0.0, 1.0]])


def fit_similarity(
    src: np.ndarray,
    dst: np.ndarray,
    settings: GeometrySettings,
    target_polygon: np.ndarray,
    sample: np.ndarray | None = None,
) -> HomographyFit:
    """Robust rotation + uniform scale + shift, dst ~ S src, as a 3x3 homography, with the same checks.
    A flat rock seen from above moves like this; when a few clustered inliers tilt a full homography
    out of the allowed shape, four degrees of freedom still locate the target. ``sample``: as for
    :func:`fit_homography` (the inliers are then every match within the threshold of the fit)."""
    n = len(src)
    none = np.zeros(n, dtype=bool)
    use = sample_mask(sample, n)
    if use.sum() < max(3, settings.min_inliers):
        return HomographyFit(None, none, "few_matches", "similarity")
    m, mask = cv2.estimateAffinePartial2D(
        src[use].reshape(-1, 1, 2).astype(np.float32),
        dst[use].reshape(-1, 1, 2).astype(np.float32),
        method=cv2.RANSAC,
        ransacReprojThreshold=settings.reproj_threshold_px,
        maxIters=settings.max_iters,
        confidence=settings.confidence,
    )
    h = _as_homography(m)
    if h is None or mask is None:
        return HomographyFit(None, none, "no_homography", "similarity")
    # With a sample, the unsampled matches join where the fit agrees with them.
    inliers = mask.ravel().astype(bool) if use.all() else agreeing(h, src, dst, inlier_thresholds(settings, use))
    return _verified(h, inliers, n, settings, target_polygon, "similarity")


def _least_squares(src: np.ndarray, dst: np.ndarray, model: str) -> np.ndarray | None:
    """Least-squares fit of the model on (inlier) points, None when degenerate."""
    if model == "similarity":
        m, _ = cv2.estimateAffinePartial2D(
            src.reshape(-1, 1, 2).astype(np.float32), dst.reshape(-1, 1, 2).astype(np.float32), method=cv2.LMEDS
        )
        h = _as_homography(m)
    else:
        h, _ = cv2.findHomography(src.astype(np.float32), dst.astype(np.float32), 0)
    return h if h is not None and np.all(np.isfinite(h)) else None


def refit_homography(
    src: np.ndarray,
    dst: np.ndarray,
    inliers: np.ndarray,
    settings: GeometrySettings,
    target_polygon: np.ndarray,
    select: tuple[np.ndarray, np.ndarray] | None = None,
    model: str = "homography",
    sample: np.ndarray | None = None,
    putative: int | None = None,
) -> HomographyFit | None:
    """Least-squares fit on ``inliers`` of (refined) matches, the checks run again; None when the refit is
    degenerate (the caller keeps the earlier fit). The inliers are re-selected among ``select`` (the
    matches as matched, before refinement; default ``src``/``dst``): a match is an inlier when the refit
    homography takes its recognition point within the threshold of its sorting point (``sample``: as for
    :func:`fit_homography`, which decides each match's threshold). ``putative``: how many leading matches
    are the matcher's (default all); the inlier ratio is taken over them, since matches appended after a
    fit (guided ones) are inliers by construction and would inflate it."""
    n = len(src) if putative is None else putative
    if not 0 < n <= len(src):
        raise ValueError(f"putative must be in 1..{len(src)}, got {putative}")
    if inliers.sum() < max(8, settings.min_inliers):
        return None
    h = _least_squares(src[inliers], dst[inliers], model)
    if h is None:
        return None
    sel_src, sel_dst = (src, dst) if select is None else select
    again = agreeing(h, sel_src, sel_dst, inlier_thresholds(settings, sample_mask(sample, len(src))))
    return _verified(h, again, n, settings, target_polygon, model)


def _refine(
    src: np.ndarray, dst: np.ndarray, h: np.ndarray, inliers: np.ndarray, threshold: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares refit on the inliers, then the inlier set again under the refit: the robust
    estimate comes from a minimal sample, the refit from every consistent match."""
    h2, _ = cv2.findHomography(src[inliers].astype(np.float32), dst[inliers].astype(np.float32), 0)
    if h2 is None or not np.all(np.isfinite(h2)):
        return h, inliers
    again = agreeing(h2, src, dst, threshold)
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


# Texture compared by the appearance check: detail finer than this is noise and aliasing (recognition px,
# widened where the sorting image is the coarser), shading broader than the coarse scale is light, not rock.
APPEARANCE_FINE_SIGMA_PX = 1.0
APPEARANCE_COARSE_SIGMA_PX = 6.0
APPEARANCE_MIN_PIXELS = 200  # fewer target pixels in view: nothing to compare, the check abstains
# The outline is judged part by part on square cells this many coarse sigmas a side (24 recognition px at the
# finest detail): each holds a few dozen independent texture grains, so another rock's cell correlates well below
# any threshold that the target's own cells pass.
APPEARANCE_CELL_SIGMAS = 4.0
APPEARANCE_CELL_FILL = 0.5  # a cell is judged when at least this much of it lies inside the (eroded) outline, in view
# A cell whose recognition texture carries less than this fraction of the outline's mean band-passed energy is
# featureless there (a smooth face, a highlight): it can tell nothing and is not judged.
APPEARANCE_CELL_MIN_ENERGY = 0.1
# A cell that does not agree where the fit puts it, but whose texture correlates this well within half a cell of it,
# shows the target misplaced there (chance peaks over another rock stay below it in all but one cell of a hundred).
APPEARANCE_MISPLACED_NCC = 0.6


@dataclass(frozen=True)
class Appearance:
    """The appearance check's measurements under a fit. ``score``: the texture correlation over the whole
    outline. ``visible``: the fraction of the outline's judged cells (by area) whose own correlation reaches the
    cell threshold (measured where the whole outline does not): where another rock lies on the target, its cells
    there do not agree and the rest do.
    ``cells``: how many cells were judged, ``agreeing``: how many of them agree; ``misplaced``: of the cells wholly
    inside that do not agree, how many find their texture within half a cell. None: too little in view."""

    score: float | None
    visible: float | None = None
    cells: int = 0
    agreeing: int = 0
    misplaced: int = 0


def appearance_agreement(
    recognition_grey: np.ndarray, polygon: np.ndarray, sorting: np.ndarray, h: np.ndarray
) -> float | None:
    """How alike the target looks in both images under ``h``: zero-mean normalised cross-correlation of the
    band-passed texture inside the recognition outline (eroded by 3 px) and the sorting image taken back into
    recognition pixels by ``h``. About 1 for the same rock, near 0 for another rock that some matches agree on
    by chance; None when too little of the target is in view to tell. Band-passed, so gain, offset and
    gradients of the light between the cameras do not count; 1-3 ms on this 2-core VM (only the target's box).
    ``recognition_grey``: float32 single channel; ``sorting``: the sorting frame (BGR or grey)."""
    return appearance(recognition_grey, polygon, sorting, h).score


def appearance(
    recognition_grey: np.ndarray,
    polygon: np.ndarray,
    sorting: np.ndarray,
    h: np.ndarray,
    cell_threshold: float | None = None,
) -> Appearance:
    """The whole outline's texture correlation (:func:`appearance_agreement`) and, with ``cell_threshold`` where
    the whole outline correlates less, the same correlation on each cell of a grid over the outline
    (APPEARANCE_CELL_SIGMAS coarse sigmas a side): the visible fraction is the area of the cells that reach
    ``cell_threshold`` over the area of those judged."""
    poly = np.asarray(polygon, np.float64).reshape(-1, 2)
    rh, rw = recognition_grey.shape[:2]
    x0, y0 = np.maximum(np.floor(poly.min(axis=0)).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(poly.max(axis=0)).astype(int) + 1, [rw, rh])
    if x1 - x0 < 8 or y1 - y0 < 8:
        return Appearance(None)
    # The sorting side: only the box around the projected outline is converted (the frame is 1.5 Mpx).
    outline = project(h, poly)
    sh, sw = sorting.shape[:2]
    pad = 8
    bx0, by0 = np.maximum(np.floor(outline.min(axis=0)).astype(int) - pad, 0)
    bx1, by1 = np.minimum(np.ceil(outline.max(axis=0)).astype(int) + pad, [sw, sh])
    if bx1 - bx0 < 8 or by1 - by0 < 8:
        return Appearance(None)
    # Sorting pixels per recognition pixel at the centre: where the sorting image is coarser, its finest detail
    # is 1 / scale recognition pixels wide, so both images are compared at that detail.
    c = poly.mean(axis=0)
    p = project(h, c + np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    scale = float(np.sqrt(abs(np.linalg.det(np.stack([p[1] - p[0], p[2] - p[0]])))))
    fine = APPEARANCE_FINE_SIGMA_PX * max(1.0, 1.0 / max(scale, 1e-6))
    coarse = max(APPEARANCE_COARSE_SIGMA_PX, 4.0 * fine)

    def band(img: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(img, (0, 0), fine) - cv2.GaussianBlur(img, (0, 0), coarse)

    box = (int(x0), int(y0), int(x1), int(y1))
    back, seen = _taken_back(sorting, h, outline, box, pad)
    mask = np.zeros(back.shape, np.uint8)
    cv2.fillPoly(mask, [np.round(poly - [x0, y0]).astype(np.int32).reshape(-1, 1, 2)], 1)
    inner = cv2.erode(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7)))
    keep = (inner > 0) & (seen > 0)
    if keep.sum() < APPEARANCE_MIN_PIXELS:
        return Appearance(None)
    ba, bb = band(np.ascontiguousarray(recognition_grey[y0:y1, x0:x1], np.float32)), band(back)
    a = ba[keep].astype(np.float64)
    b = bb[keep].astype(np.float64)
    a -= a.mean()
    b -= b.mean()
    den = float(np.sqrt((a * a).sum() * (b * b).sum()))
    if den < 1e-6 * len(a):
        return Appearance(None)  # featureless on one side: nothing to compare
    score = float((a * b).sum() / den)
    if cell_threshold is None or score >= cell_threshold:
        return Appearance(score)  # the whole outline agrees: its cells are not asked
    side = round(APPEARANCE_CELL_SIGMAS * coarse)
    looks, grid = _cells(ba, bb, keep, score, side, cell_threshold)
    if looks.visible is None:
        return looks
    # Where the part that does not agree lies: under something else, or the target's own texture a few pixels off
    # (a transform right on one part of it only). Searched up to half a cell around, in a box taken back that much
    # larger (each pixel taken back is the same whatever the box).
    k = side // 2
    reach = pad + int(np.ceil(k * max(scale, 1.0))) + 1  # sorting px
    wide, _ = _taken_back(sorting, h, outline, (box[0] - k, box[1] - k, box[2] + k, box[3] + k), reach)
    misplaced = 0
    bw = band(wide)
    for cy, cx in zip(*np.nonzero(grid), strict=True):
        y, x = cy * side, cx * side
        window, template = bw[y : y + side + 2 * k, x : x + side + 2 * k], ba[y : y + side, x : x + side]
        peak = cv2.matchTemplate(window, template, cv2.TM_CCOEFF_NORMED)
        misplaced += int(peak.max() >= APPEARANCE_MISPLACED_NCC)
    return replace(looks, misplaced=misplaced)


def _taken_back(
    sorting: np.ndarray, h: np.ndarray, outline: np.ndarray, box: tuple[int, int, int, int], pad: int
) -> tuple[np.ndarray, np.ndarray]:
    """The sorting image around ``outline`` (its box grown by ``pad`` sorting px, grey float32) taken back by ``h``
    onto the recognition ``box`` (x0, y0, x1, y1), and where it was in view (uint8 1)."""
    sh, sw = sorting.shape[:2]
    bx0, by0 = np.maximum(np.floor(outline.min(axis=0)).astype(int) - pad, 0)
    bx1, by1 = np.minimum(np.ceil(outline.max(axis=0)).astype(int) + pad, [sw, sh])
    region = sorting[by0:by1, bx0:bx1]
    grey = cv2.cvtColor(region, cv2.COLOR_BGR2GRAY) if region.ndim == 3 else region
    grey = np.ascontiguousarray(grey, np.float32)
    x0, y0, x1, y1 = box
    # Recognition box pixel p -> sorting region pixel: shift(-bx0, -by0) . H . shift(x0, y0).
    m = (
        np.array([[1, 0, -bx0], [0, 1, -by0], [0, 0, 1]], np.float64)
        @ h
        @ np.array([[1, 0, x0], [0, 1, y0], [0, 0, 1]], np.float64)
    )
    size = (int(x1 - x0), int(y1 - y0))
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    back = cv2.warpPerspective(grey, m, size, flags=flags, borderMode=cv2.BORDER_REPLICATE)
    seen = cv2.warpPerspective(np.ones_like(grey, np.uint8), m, size, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP)
    return back, seen


def _cells(
    a: np.ndarray, b: np.ndarray, keep: np.ndarray, score: float, side: int, threshold: float
) -> tuple[Appearance, np.ndarray]:
    """Per square cell of ``side`` px: the zero-mean correlation of the band-passed textures ``a`` and ``b`` over
    its pixels in ``keep``; the visible fraction of the judged cells (see :class:`Appearance`), and the cells
    (a bool grid) that are judged, wholly inside ``keep`` and do not agree."""
    h, w = keep.shape
    ny, nx = -(-h // side), -(-w // side)
    shape = (ny * side, nx * side)

    def sums(img: np.ndarray) -> np.ndarray:  # per-cell sums over the kept pixels, (ny, nx)
        out = np.zeros(shape, np.float64)
        out[:h, :w] = np.where(keep, img, 0.0)
        return out.reshape(ny, side, nx, side).sum(axis=(1, 3))

    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    n = sums(np.ones_like(a64))
    sa, sb = sums(a64), sums(b64)
    saa, sbb, sab = sums(a64 * a64), sums(b64 * b64), sums(a64 * b64)
    var_a = saa - sa * sa / np.maximum(n, 1)
    var_b = sbb - sb * sb / np.maximum(n, 1)
    cov = sab - sa * sb / np.maximum(n, 1)
    mean_energy = float(var_a.sum() / max(n.sum(), 1))
    judged = (n >= APPEARANCE_CELL_FILL * side * side) & (var_a > APPEARANCE_CELL_MIN_ENERGY * mean_energy * n)
    if not judged.any():
        return Appearance(score), np.zeros_like(judged)
    den = np.sqrt(np.maximum(var_a, 0.0) * np.maximum(var_b, 0.0))
    # A cell flat on the sorting side (under something smooth, or saturated) does not agree.
    ncc = np.divide(cov, den, out=np.zeros_like(cov), where=den > 1e-6 * np.maximum(n, 1))
    agree = judged & (ncc >= threshold)
    visible = float(n[agree].sum() / n[judged].sum())
    return Appearance(score, visible, int(judged.sum()), int(agree.sum())), judged & ~agree & (n == side * side)


def unscale_points(points: np.ndarray, fx: float, fy: float | None = None) -> np.ndarray:
    """Pixel coordinates of an image resized by (fx, fy) taken back to the original image: pixel centres, not
    corners, scale, so (x + 0.5) / f - 0.5 (half a pixel off otherwise)."""
    f = np.array([fx, fx if fy is None else fy], np.float64)
    return np.asarray((np.asarray(points, np.float64).reshape(-1, 2) + 0.5) / f - 0.5, np.float64)


@dataclass(frozen=True)
class RefinedMatches:
    src: np.ndarray  # recognition pixels (the exact points whose images were searched for)
    dst: np.ndarray  # sorting pixels, sub-pixel
    refined: np.ndarray  # bool per match: False where the original match was kept


def refine_matches_ncc(
    recognition_grey: np.ndarray,
    sorting_grey: np.ndarray,
    h: np.ndarray,
    src: np.ndarray,
    dst: np.ndarray,
    which: np.ndarray,
    patch_px: int,
    search_px: int,
    min_ncc: float,
) -> RefinedMatches:
    """Sub-pixel refinement of matches at the sorting camera's full resolution.

    The learned keypoints sit on whole pixels of images resampled to the recognition scale, so one pixel
    there is ``scale`` sorting pixels. For each selected match the recognition image around it is warped
    into sorting pixels by the fitted ``h`` (a patch centred on the whole sorting pixel ``c`` nearest to
    H(src)), then zero-mean normalised cross-correlation finds it within +-``search_px`` in the sorting
    image and a parabola through the peak gives the sub-pixel offset ``d``. The refined match is
    (H^-1(c), c + d): the exact recognition point whose patch was searched for, and where it was found.
    Matches whose peak is weak (< ``min_ncc``), on the window border, or near the image edge keep their
    original coordinates. ``sorting_grey`` and ``recognition_grey`` are float32 single-channel images.
    """
    src = np.asarray(src, np.float64).reshape(-1, 2)
    dst = np.asarray(dst, np.float64).reshape(-1, 2)
    out_src, out_dst = src.copy(), dst.copy()
    refined = np.zeros(len(src), dtype=bool)
    idx = np.flatnonzero(which)
    if len(idx) == 0:
        return RefinedMatches(out_src, out_dst, refined)
    r, s = patch_px // 2, search_px
    hs, ws = sorting_grey.shape[:2]
    centres = np.rint(project(h, src[idx]))
    inside = (
        (centres[:, 0] - r - s - 1 >= 0)
        & (centres[:, 1] - r - s - 1 >= 0)
        & (centres[:, 0] + r + s + 1 < ws)
        & (centres[:, 1] + r + s + 1 < hs)
    )
    idx, centres = idx[inside], centres[inside]
    if len(idx) == 0:
        return RefinedMatches(out_src, out_dst, refined)
    # One remap for every template: sorting-pixel grids around each centre, taken back to recognition pixels.
    g = np.arange(-r, r + 1, dtype=np.float64)
    gx, gy = np.meshgrid(g, g)
    grid = (centres[:, None, None, :] + np.stack([gx, gy], axis=-1)[None]).reshape(-1, 2)
    back = project(np.linalg.inv(h), grid).astype(np.float32)
    size = 2 * r + 1
    maps = back.reshape(len(idx) * size, size, 2)
    templates = cv2.remap(
        recognition_grey, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    ).reshape(len(idx), size, size)
    t_std = templates.reshape(len(idx), -1).std(axis=1)  # < 1 grey level: featureless, its NCC is noise
    cx, cy = centres[:, 0].astype(np.intp), centres[:, 1].astype(np.intp)
    span = np.arange(-r - s, r + s + 1)
    windows = sorting_grey[(cy[:, None] + span)[:, :, None], (cx[:, None] + span)[:, None, :]]
    score = ncc_maps(windows, templates)
    m = 2 * s + 1
    flat = score.reshape(len(idx), -1).argmax(axis=1)
    py, px = np.divmod(flat, m)
    k = np.arange(len(idx))
    peak = score[k, py, px]
    ok = (t_std >= 1.0) & (peak >= min_ncc) & (px > 0) & (px < 2 * s) & (py > 0) & (py < 2 * s)
    k, px, py = k[ok], px[ok], py[ok]
    ox = px + _parabola(score[k, py, px - 1], score[k, py, px], score[k, py, px + 1]) - s
    oy = py + _parabola(score[k, py - 1, px], score[k, py, px], score[k, py + 1, px]) - s
    c = centres[k]
    i = idx[k]
    out_dst[i] = c + np.stack([ox, oy], axis=1)
    out_src[i] = project(np.linalg.inv(h), c)
    refined[i] = True
    return RefinedMatches(out_src, out_dst, refined)


def ncc_maps(windows: np.ndarray, templates: np.ndarray) -> np.ndarray:
    """Zero-mean normalised cross-correlation (``cv2.TM_CCOEFF_NORMED``) of each (p, p) template at every
    offset in its (w, w) window: (k, w-p+1, w-p+1), 0 where the window is flat.

    All matches at once: a Python loop of ``cv2.matchTemplate`` calls cost ~0.2 ms a match (25 ms for 120
    inliers on the sorting-time path); this is sum(t' * w) / sqrt(sum(t'^2) (sum(w^2) - sum(w)^2 / n))."""
    k, p = templates.shape[0], templates.shape[1]
    m = windows.shape[1] - p + 1
    n = p * p
    t0 = (templates - templates.mean(axis=(1, 2), keepdims=True)).astype(np.float32)
    t_energy = np.einsum("kij,kij->k", t0, t0).astype(np.float64)
    w32 = windows.astype(np.float32, copy=False)
    num = np.empty((k, m, m))
    for a in range(m):  # one product over every match per offset (strided views: no copies)
        for b in range(m):
            num[:, a, b] = np.einsum("kij,kij->k", w32[:, a : a + p, b : b + p], t0)
    w64 = windows.astype(np.float64)
    w_sum = _box_sums(w64, p)
    w_energy = _box_sums(w64 * w64, p) - w_sum * w_sum / n
    den = np.sqrt(np.maximum(w_energy, 0.0) * t_energy[:, None, None])
    return np.divide(num, den, out=np.zeros_like(num), where=den > 1e-6 * n)


def _box_sums(a: np.ndarray, size: int) -> np.ndarray:
    """Sums of every ``size`` x ``size`` square of each (k, H, W) image, from an integral image."""
    ii = np.zeros((a.shape[0], a.shape[1] + 1, a.shape[2] + 1))
    ii[:, 1:, 1:] = a.cumsum(axis=1).cumsum(axis=2)
    return ii[:, size:, size:] - ii[:, :-size, size:] - ii[:, size:, :-size] + ii[:, :-size, :-size]


def _parabola(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Offsets of the vertices of the parabolas through (-1, a), (0, b), (1, c), within [-0.5, 0.5]; 0 where
    the middle sample is not a maximum."""
    den = a - 2.0 * b + c
    off = np.divide(0.5 * (a - c), den, out=np.zeros_like(den), where=den < 0)
    return np.clip(off, -0.5, 0.5)
