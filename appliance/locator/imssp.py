"""IMSSP locator: improved MSRCR -> learned keypoints/descriptors (XFeat, ONNX) -> attention matcher
(LighterGlue, ONNX) -> matches sorted by confidence for PROSAC (the shared fit and verification in ``fit``).

Speed by design: everything that depends on the recognition image alone (enhancement, features of the
image turned by ``rotations_deg``, 45-degree steps by default) is computed once in ``prepare``, when the
target arrives. At sorting time only the crop around the tracker's prediction is resampled to the
recognition scale, enhanced and extracted, and matched against the turned copy nearest to the rock's
turn, estimated from the descriptors alone (see :func:`_turn_order`; its fit also places the copy in the crop,
and the sorting keypoints near that placement go to the matcher first); the next (up to
``rotation_candidates``) only when one homography explains too few of the first copy's matches. With
``onnx.fallback_matcher`` set, a copy whose matches are too weakly supported is matched again by that
(deeper) matcher before the next copy is tried. When no copy gives a verified target, the classical
``second_opinion`` (SIFT by default) matches the same search region.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace

import cv2
import numpy as np

from appliance.enhance import improved_msrcr
from appliance.locator.base import Locator
from appliance.locator.classical import ClassicalLocator
from appliance.locator.geometry import robust_homography, unscale_points
from appliance.locator.settings import GeometrySettings, GuidedMatchSettings, LocatorSettings, MatchRefineSettings
from appliance.locator.types import MatchSet, PreparedTarget
from appliance.models.runtime import Features, OnnxSettings, load_models

# Copies this near the nearest one's turn rank by evidence, not angle: near half-way the farther one can match better.
TURN_TIE_DEG = 15.0
# Cosine similarity a mutual nearest neighbour needs as turn evidence: low enough for harsh light, blur and JPEG.
TURN_MIN_SIMILARITY = 0.7


@dataclass(frozen=True)
class TurnedFeatures:
    """Features of the recognition image turned by ``angle_deg`` (clockwise in image terms), with the
    keypoints already mapped back to the unturned image."""

    angle_deg: float
    features: Features  # keypoints in turned-image pixels (what the matcher needs)
    keypoints_original: np.ndarray  # the same keypoints in recognition-image pixels
    network_scale: float = 1.0  # network pixels per recognition pixel of the image they were extracted from


def turn_matrix(angle_deg: float, w: int, h: int) -> tuple[np.ndarray, tuple[int, int]]:
    """Affine 2x3 taking pixels of a w x h image to the canvas of the image turned clockwise (on screen)
    by ``angle_deg``, and that canvas's size; the canvas holds the whole turned image."""
    a = np.deg2rad(angle_deg)
    c, s = np.cos(a), np.sin(a)
    rot = np.array([[c, -s], [s, c]])  # clockwise on screen: image y points down
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64) @ rot.T
    lo = corners.min(axis=0)
    size = np.ceil(corners.max(axis=0) - lo + 1).astype(int)
    return np.hstack([rot, -lo.reshape(2, 1)]), (int(size[0]), int(size[1]))


def turn_image(image: np.ndarray, angle_deg: float, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    h, w = image.shape[:2]
    if angle_deg % 360 == 0:
        return image
    m, size = turn_matrix(angle_deg, w, h)
    # Outside the original image the canvas is 0: the mask keeps keypoints off it.
    return cv2.warpAffine(image, m, size, flags=interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _place(points: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Points through a 2x3 affine transform."""
    return np.asarray(points, np.float64).reshape(-1, 2) @ m[:, :2].T + m[:, 2]


def _unturn(points: np.ndarray, angle: float, w: int, h: int) -> np.ndarray:
    """Map pixel coordinates of the turned canvas back to the original w x h image."""
    if angle % 360 == 0:
        return np.asarray(points, np.float64).reshape(-1, 2)
    m, _ = turn_matrix(angle, w, h)
    return _place(points, cv2.invertAffineTransform(m))


class ImsspLocator(Locator):
    backend_name = "imssp"

    def __init__(self, settings: LocatorSettings) -> None:
        super().__init__(settings)
        self.imssp = settings.imssp
        bad = [a for a in self.imssp.rotations_deg if not 0 <= a < 360]
        if bad or not self.imssp.rotations_deg:
            raise ValueError(f"locator.imssp.rotations_deg: angles in [0, 360), at least one; got {bad}")
        self.onnx = self._onnx_settings(settings)
        self.models = load_models(settings=self.onnx)  # verifies sha256 of every model file
        self.second_opinion = self._open_second_opinion(settings)

    def _open_second_opinion(self, settings: LocatorSettings) -> Locator | None:
        """The classical locator asked when the networks find nothing (``locator.imssp.second_opinion``): it
        fails differently (gradient histograms of the unenhanced images, no learned attention), so it finds
        some of the rocks that harsh light, gloss and dust hide from the networks."""
        detector = self.imssp.second_opinion
        if not detector:
            return None
        classical = replace(settings.classical, detector=detector)
        return ClassicalLocator(replace(settings, backend=ClassicalLocator.backend_name, classical=classical))

    def _onnx_settings(self, settings: LocatorSettings) -> OnnxSettings:
        """The models this backend runs (XFeat + LighterGlue here)."""
        return settings.imssp.onnx

    def warm_up(self) -> None:
        self.models.warm_up()
        super().warm_up()

    def _second_opinion_ahead(self) -> bool:
        return self.imssp.second_opinion_ahead

    def _refine_settings(self) -> MatchRefineSettings:
        return self.imssp.refine

    def _guided_settings(self) -> GuidedMatchSettings:
        return self.imssp.guided

    def _fit_sample(self, matches: MatchSet) -> np.ndarray | None:
        if self.imssp.fit_min_confidence <= 0 or len(matches.scores) != len(matches.src):
            return None
        return self._voting(matches.scores)

    def _voting(self, confidences: np.ndarray) -> np.ndarray:
        """The matches confident enough to draw the robust fit's samples and vote (``fit_min_confidence``)."""
        return np.asarray(confidences >= self.imssp.fit_min_confidence, dtype=bool)

    def _enhance(self, image: np.ndarray) -> np.ndarray:
        return improved_msrcr(image, self.imssp.msrcr) if self.imssp.enhance else image

    def _prepare_features(self, prepared: PreparedTarget, yield_to: Callable[[], None]) -> list[TurnedFeatures]:
        # Enhance the whole image (the MSRCR normalisation is global), then extract only around the target:
        # keypoints off the mask are dropped anyway, and eight turned copies of the full frame cost 3x more.
        # Where the sorting camera resolves the rock more coarsely than the recognition image (scale hint < 1),
        # its crop reaches the network enlarged, without the finer detail: the recognition image is low-passed
        # to the same detail first, so that both descriptors describe the same thing.
        source, s = prepared.image, self.imssp.network_scale
        hint = prepared.scale_hint
        if self.imssp.recognition_lowpass and hint is not None and 0 < hint < 1.0:
            source = _lowpass(source, hint)
        enhanced = self._enhance(source)
        x0, y0, x1, y1 = _context_box(prepared.mask, self.imssp.recognition_context_px)
        image, target_mask = enhanced[y0:y1, x0:x1], prepared.mask[y0:y1, x0:x1]
        origin = np.array([x0, y0], np.float64)
        if abs(s - 1.0) > 1e-6:
            size = (max(32, round(image.shape[1] * s)), max(32, round(image.shape[0] * s)))
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
            target_mask = cv2.resize(target_mask, size, interpolation=cv2.INTER_NEAREST)
        h, w = image.shape[:2]
        sx, sy = w / (x1 - x0), h / (y1 - y0)
        k = self.onnx.top_k_recognition
        out = []
        for angle in self.imssp.rotations_deg:
            yield_to()  # one turned extraction (~35 ms) at a time: sorting-time matching goes first
            img = turn_image(image, angle)
            # Outside the turned image the canvas is black: the turned mask keeps keypoints off it.
            mask = turn_image(target_mask, angle, cv2.INTER_NEAREST)
            f = self.models.extractor.extract(img, top_k=k, mask=mask, pad=self.imssp.pad)
            unturned = unscale_points(_unturn(f.keypoints.astype(np.float64), angle, w, h), sx, sy)
            out.append(TurnedFeatures(angle, f, unturned + origin, min(sx, sy)))
        return out

    def _sorting_features(
        self, sorting_crop: np.ndarray, timings: dict[str, float], scale_hint: float | None, network_scale: float
    ) -> tuple[Features, np.ndarray, float]:
        """XFeat features of the crop resampled to the recognition features' scale (``network_scale`` network
        pixels per recognition pixel) and enhanced; their keypoints in crop pixels; and the resampling factor
        (network pixels per crop pixel, the smaller axis's)."""
        t0 = time.perf_counter()
        # Resample the crop to the recognition scale: the network then sees the rock at the size it was
        # recognised at, and a smaller crop is faster.
        ch, cw = sorting_crop.shape[:2]
        f = network_scale  # the recognition features' scale
        if self.imssp.rescale and scale_hint is not None and scale_hint > 0:
            f /= scale_hint
        f = min(f, self.imssp.max_crop_side_px / max(ch, cw))
        crop = sorting_crop
        if abs(f - 1.0) > 0.02:
            crop = cv2.resize(
                sorting_crop, (max(32, round(cw * f)), max(32, round(ch * f))), interpolation=cv2.INTER_AREA
            )
        fx, fy = crop.shape[1] / cw, crop.shape[0] / ch
        t1 = time.perf_counter()
        crop = self._enhance(crop)
        t2 = time.perf_counter()
        k = self.onnx.top_k_sorting
        fs = self.models.extractor_for(k, masked=self.imssp.pad).extract(crop, top_k=k, pad=self.imssp.pad)
        timings["resample"] = (t1 - t0) * 1e3
        timings["enhance"] = (t2 - t1) * 1e3
        timings["features"] = (time.perf_counter() - t2) * 1e3
        all_dst = unscale_points(fs.keypoints, fx, fy)
        return fs, all_dst, min(fx, fy)

    def _matcher_inputs(
        self, turned: list[TurnedFeatures], fs: Features, all_dst: np.ndarray, f: float
    ) -> Iterator[tuple[int, Features, np.ndarray | None]]:
        """What the matcher is given, best turned copy first (up to ``rotation_candidates``): the copy's index,
        the sorting features (pre-selected) and their indices into ``fs`` (None: all of them)."""
        # Pre-select the turn from the descriptors alone (under a millisecond per turned copy instead of a
        # matcher run, 15-35 ms, per turn). 3 network pixels, in sorting pixels.
        order, sims, fit = _turn_order(turned, fs, all_dst, 3.0 / f)
        keep_n = self.imssp.sorting_preselect
        radius = self.imssp.preselect_radius_px / f
        placement = None  # recognition px -> sorting px, when the turn estimate's fit is strong enough
        if fit is not None and fit[0] >= self.imssp.preselect_min_evidence and radius > 0:
            placement = fit[1]
        for i in order[: self.imssp.rotation_candidates]:
            if not 0 < keep_n < len(fs):
                yield i, fs, None
                continue
            # Where the turn estimate's fit puts this copy's keypoints: only a sorting keypoint near one of them
            # can be a true match. By similarity alone true partners whose descriptors the rock's turn and
            # light have changed lose their place to clutter. The clutter still fills the budget: the matcher's
            # attention uses it as context.
            near = None
            if placement is not None:
                near = _near(_place(turned[i].keypoints_original, placement), all_dst, radius)
            sub, idx = _preselect(sims[i], fs, keep_n, near)
            yield i, sub, idx

    def _match(
        self, prepared: PreparedTarget, sorting_crop: np.ndarray, timings: dict[str, float], scale_hint: float | None
    ) -> MatchSet:
        turned: list[TurnedFeatures] = prepared.features
        net = turned[0].network_scale if turned else 1.0
        fs, all_dst, f = self._sorting_features(sorting_crop, timings, scale_hint, net)
        t3 = time.perf_counter()
        empty = np.zeros((0, 2), np.float64)
        all_src = turned[0].keypoints_original if turned else empty
        if not turned or len(fs) < 4 or all(len(t.features) < 4 for t in turned):
            timings["match"] = 0.0
            return MatchSet(empty, empty, np.zeros(0), len(all_src), len(fs), all_src, all_dst)
        best: tuple[int, np.ndarray, np.ndarray] | None = None
        best_support = -1
        geometry = self.settings.geometry
        plenty = 2 * geometry.min_inliers  # supported matches enough for a verified fit: no other matcher run
        for i, sub, idx in self._matcher_inputs(turned, fs, all_dst, f):
            for matcher in (self.models.matcher, self.models.fallback_matcher):
                if matcher is None:
                    break
                if matcher is self.models.fallback_matcher and best_support >= plenty:
                    break  # the first matcher's matches suffice: the deeper one only for weak support
                m = matcher.match_features(turned[i].features, sub)
                pairs = m.matches if idx is None else np.stack([m.matches[:, 0], idx[m.matches[:, 1]]], axis=1)
                # Judge a turn by how many of its matches one homography explains, not by how many matches
                # it has: a wrong turn can still give dozens of (inconsistent) matches. Only the matches the
                # fit will draw on count (at or above fit_min_confidence): the unconfident ones would make a
                # weak first matcher look supported, and the fallback would not run.
                voting = self._voting(m.confidences)
                support = _homography_support(
                    turned[i].keypoints_original[pairs[voting, 0]],
                    all_dst[pairs[voting, 1]],
                    m.confidences[voting],
                    geometry,
                )
                if support > best_support:
                    best, best_support = (i, pairs, m.confidences), support
            if best_support >= plenty:
                break
        timings["match"] = (time.perf_counter() - t3) * 1e3
        assert best is not None
        i, pairs, conf = best
        t = turned[i]
        if len(pairs) == 0:
            return MatchSet(empty, empty, np.zeros(0), len(t.features), len(fs), t.keypoints_original, all_dst)
        src = t.keypoints_original[pairs[:, 0]]
        dst = all_dst[pairs[:, 1]]
        return MatchSet(
            src,
            dst,
            conf.astype(np.float64),
            len(t.features),
            len(fs),
            t.keypoints_original,
            all_dst,
            src_index=pairs[:, 0],
            dst_index=pairs[:, 1],
            descriptors_src=t.features.descriptors,
            descriptors_dst=fs.descriptors,
        )


def _lowpass(image: np.ndarray, factor: float) -> np.ndarray:
    """``image`` reduced by ``factor`` (< 1) and enlarged back: the detail a camera that resolves it ``factor``
    times as finely would keep, at the image's own size and geometry."""
    h, w = image.shape[:2]
    small = cv2.resize(image, (max(8, round(w * factor)), max(8, round(h * factor))), interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def _homography_support(src: np.ndarray, dst: np.ndarray, conf: np.ndarray, geometry: GeometrySettings) -> int:
    """Matches one robust homography explains (the configured estimator, best-first, no refinement)."""
    if len(src) < 4:
        return 0
    order = np.argsort(-conf, kind="stable")
    # Fewer iterations than the final fit: a count to compare turns by, not the answer.
    _, mask = robust_homography(src[order], dst[order], geometry, max_iters=2000, confidence=0.995)
    return 0 if mask is None else int(mask.sum())


def _preselect(sim: np.ndarray, sort: Features, n: int, near: np.ndarray | None = None) -> tuple[Features, np.ndarray]:
    """The ``n`` sorting keypoints most similar to any recognition descriptor (``sim``: recognition x sorting
    similarities; the rest are mostly clutter around the target), in their original best-first order, and
    their indices. With ``near`` (a mask over the sorting keypoints) those it marks go first, the most similar
    of the rest fill the budget."""
    best = sim.max(axis=0) if len(sim) else np.zeros(len(sort), np.float32)
    if near is not None:
        best = best + 4.0 * near  # cosine similarities lie in [-1, 1]: every marked one outranks the rest
    idx = np.sort(np.argpartition(-best, n - 1)[:n]) if 0 < n < len(sort) else np.arange(len(sort))
    sub = Features(sort.keypoints[idx], sort.scores[idx], sort.descriptors[idx], sort.image_size)
    return sub, idx


def _context_box(mask: np.ndarray, context_px: int) -> tuple[int, int, int, int]:
    """Bounding box (x0, y0, x1, y1) of the mask grown by ``context_px`` (the network's view of the
    surroundings), at least 32 px a side; the whole image when ``context_px`` is 0 or the mask empty."""
    h, w = mask.shape[:2]
    ys, xs = np.nonzero(mask)
    if context_px <= 0 or len(xs) == 0:
        return 0, 0, w, h
    x0, x1 = max(0, int(xs.min()) - context_px), min(w, int(xs.max()) + 1 + context_px)
    y0, y1 = max(0, int(ys.min()) - context_px), min(h, int(ys.max()) + 1 + context_px)
    if x1 - x0 < 32:
        x0, x1 = max(0, min(x0, w - 32)), min(w, max(x1, 32))
    if y1 - y0 < 32:
        y0, y1 = max(0, min(y0, h - 32)), min(h, max(y1, 32))
    return x0, y0, x1, y1


def _mutual_pairs(sim: np.ndarray, min_sim: float = TURN_MIN_SIMILARITY) -> tuple[np.ndarray, np.ndarray]:
    """Indices (rows, columns of the similarities ``sim``) of the mutual nearest neighbours with a similarity
    above ``min_sim``."""
    if sim.shape[0] == 0 or sim.shape[1] == 0:
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    ab = sim.argmax(axis=1)
    best = sim[np.arange(sim.shape[0]), ab]  # each row's best similarity
    # Mutual: the row's best is also its column's best. Column maxima, not an argmax down the columns
    # (strided: 15x slower, and this runs once per turned copy on the sorting-time path).
    keep = np.flatnonzero((best >= sim.max(axis=0)[ab]) & (best > min_sim))
    return keep, ab[keep]


def _near(points: np.ndarray, candidates: np.ndarray, radius: float) -> np.ndarray:
    """Mask over ``candidates``: within ``radius`` of any of ``points``."""
    if not len(points) or not len(candidates):
        return np.zeros(len(candidates), bool)
    # |p - q|^2 = |p|^2 - 2 p.q + |q|^2, minimised over p before |q|^2 is added: one float32 N x M array instead
    # of three float64 ones. Centred first, so float32 keeps sub-pixel precision.
    o = candidates.mean(axis=0)
    p = (points - o).astype(np.float32)
    q = (candidates - o).astype(np.float32)
    g = p @ (-2.0 * q.T)
    g += (p * p).sum(axis=1)[:, None]
    return np.asarray(g.min(axis=0) + (q * q).sum(axis=1) <= radius * radius)


Fit = tuple[int, np.ndarray]  # pairs explained, 2x3 similarity transform (recognition px -> sorting px)


def _turn_evidence(
    src: np.ndarray, dst: np.ndarray, threshold_px: float
) -> tuple[int, float | None, np.ndarray | None]:
    """How many of the pairs one rotation + scale + shift explains (RANSAC), that rotation (degrees,
    clockwise on screen, in [0, 360)) and the 2x3 transform; (count, None, None) when there is no fit."""
    if len(src) < 3:
        return 0, None, None
    m, inliers = cv2.estimateAffinePartial2D(
        src.astype(np.float32),
        dst.astype(np.float32),
        method=cv2.RANSAC,
        ransacReprojThreshold=threshold_px,
        maxIters=500,
        refineIters=0,
    )
    if m is None or inliers is None:
        return 0, None, None
    return int(inliers.sum()), float(np.degrees(np.arctan2(m[1, 0], m[0, 0])) % 360.0), m


def _turn_order(
    turned: list[TurnedFeatures], fs: Features, dst: np.ndarray, threshold_px: float
) -> tuple[list[int], list[np.ndarray], Fit | None]:
    """Turned copies best first for the matcher. A copy's evidence is how many of its mutual nearest
    neighbours one similarity transform explains, not how many there are: a neighbouring turn (45 degrees
    off) often has more mutual neighbours, mostly wrong, and then the matcher finds fewer true matches.
    The best copy's fit also measures the rock's turn: the copies nearest to it go first (the nearest, and
    any within TURN_TIE_DEG of as near: half-way between two copies either may match better), the one
    with more evidence first. ``dst``: the sorting keypoints' positions. Also returns each copy's descriptor
    similarities to the sorting keypoints (recognition x sorting), for the pre-selection, and the best
    copy's fit (None without one)."""
    evidence = []
    sims = []
    for t in turned:
        # One product per copy, used while it is in the cache: faster than one product of all copies' rows.
        sim = t.features.descriptors @ fs.descriptors.T
        i0, i1 = _mutual_pairs(sim)
        evidence.append(_turn_evidence(t.keypoints_original[i0], dst[i1], threshold_px))
        sims.append(sim)
    order = sorted(range(len(turned)), key=lambda i: -evidence[i][0])
    count, angle, m = evidence[order[0]]
    if count < 3 or angle is None or m is None:
        return order, sims, None
    off = [abs((t.angle_deg - angle + 180.0) % 360.0 - 180.0) for t in turned]
    near = [i for i in order if off[i] <= min(off) + TURN_TIE_DEG]
    return near + [i for i in order if i not in near], sims, (count, m)


class SuperPointSuperGlueLocator(ImsspLocator):
    """The seed's networks in the same pipeline: improved MSRCR -> SuperPoint -> SuperGlue -> PROSAC. The
    pipeline settings (enhancement, turns, crop, refinement) are ``locator.imssp``'s; the models and their
    budgets are ``locator.superpoint_superglue.onnx`` (default: the weights trained in this project)."""

    backend_name = "superpoint+superglue"

    def _onnx_settings(self, settings: LocatorSettings) -> OnnxSettings:
        return settings.superpoint_superglue.onnx

    def _open_second_opinion(self, settings: LocatorSettings) -> Locator | None:
        return None  # this backend measures the seed's networks: nothing else decides for them
