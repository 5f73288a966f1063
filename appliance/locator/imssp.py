"""IMSSP locator: improved MSRCR -> learned keypoints/descriptors (XFeat, ONNX) -> attention matcher
(LighterGlue, ONNX) -> matches sorted by confidence for PROSAC (the shared fit and verification in ``fit``).

Speed by design: the learned descriptors tolerate only about 25 degrees of turn, so the recognition image is
matched as one of its copies turned by ``rotations_deg`` (45-degree steps by default), each extracted on a
window around the turned outline. Extracting every copy would cost eight network runs per target. ``prepare``
(when the target arrives) enhances the recognition image and extracts the unturned copy only
(``expected_turn_ahead``): most rocks land about as they were recognised. At sorting time the crop around the
tracker's prediction is resampled to the recognition scale, enhanced and extracted; where the unturned copy's
similarity fit to it is trusted, that fit tells the turn. Otherwise the probes tell it: every copy and the
crop at low resolution (``turn_probe_scale``, a few ms each; see :func:`_turn_order`). The copies as near the
turn as either estimate allows are extracted at full resolution and the one with the most evidence is matched
first; the next (up to ``rotation_candidates``) only when one homography explains too few of its matches, and
when those all fail, every copy at full resolution (``turn_probe_fallback``). The best copy's similarity fit
also places it in the crop: the sorting keypoints near that placement go to the matcher first. With
``onnx.fallback_matcher`` set, a copy whose matches are too weakly supported is matched again by that (deeper)
matcher before the next copy is tried. When no copy gives a verified target, the classical ``second_opinion``
(SIFT by default) matches the same search region.
"""

from __future__ import annotations

import copy
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from appliance.enhance import improved_msrcr
from appliance.locator.base import Locator
from appliance.locator.classical import ClassicalLocator
from appliance.locator.geometry import robust_homography, unscale_points
from appliance.locator.settings import GeometrySettings, GuidedMatchSettings, LocatorSettings, MatchRefineSettings
from appliance.locator.types import Box, LocateResult, MatchSet, PreparedTarget
from appliance.models.runtime import MIN_IMAGE_SIDE, Features, OnnxSettings, load_models

# The small graph's top-K times the outline's share of the window must hold the budget this many times over.
SMALL_GRAPH_BUDGET_FACTOR = 1.5
# A turn estimate's scale within 25 % of the calibrations': rock height and lens tilt change it by a few percent.
TURN_FIT_SCALE_TOLERANCE = 0.25
# Copies this near the nearest one's turn rank by evidence, not angle: near half-way the farther one can match better.
TURN_TIE_DEG = 15.0
# Cosine similarity a mutual nearest neighbour needs as turn evidence: low enough for harsh light, blur and JPEG.
TURN_MIN_SIMILARITY = 0.7
# Pairs one similarity must explain for the coarse whole-image search to propose a place (the fine search there
# verifies it as any box): below this a fit among the clutter is chance.
PLACE_MIN_EVIDENCE = 6
# Places of the coarse search's vote whose pairs are fitted: the true place is among the strongest few even where
# look-alike clutter outvotes it, and each fit costs well under a millisecond.
PLACE_PEAKS = 5
# The global search's resolution (of the network scale, both images): half keeps the descriptors of a rock slipped
# a metre (zoomed out: a third of its recognised size) apart from the belt's; the turn probes' windows and budget
# are too small for the whole image's clutter.
COARSE_SCALE = 0.5
# Tile side (network px) of the whole sorting image in the coarse search: each tile gets the extractor's top-K.
COARSE_TILE_PX = 400


@dataclass(frozen=True)
class TurnedFeatures:
    """Features of the recognition image turned by ``angle_deg`` (clockwise in image terms), with the
    keypoints already mapped back to the unturned image."""

    angle_deg: float
    features: Features  # keypoints in pixels of the turned window the network saw (what the matcher needs)
    keypoints_original: np.ndarray  # the same keypoints in recognition-image pixels
    network_scale: float = 1.0  # network pixels per recognition pixel of the image they were extracted from


@dataclass
class TurnedCopies:
    """The recognition side, made once per target: the enhanced image the copies are cut from, the probes
    (every copy at the probes' resolution) and the full-resolution copies extracted so far (by index into
    ``angles``; with ``turn_probe_scale`` 0 the probes are the full copies and all of them are here)."""

    image: np.ndarray  # enhanced recognition image at network scale
    mask: np.ndarray  # the target's mask at the same scale
    hull: np.ndarray  # the mask's convex hull (px of ``image``): where each turned window is cut
    scale: tuple[float, float]  # (sx, sy): ``image`` px per recognition px
    angles: tuple[float, ...]
    probes: list[TurnedFeatures]
    probe_scale: float  # probe px per ``image`` px; 0: the probes are the full copies
    full: dict[int, TurnedFeatures] = field(default_factory=dict)
    coarse: list[TurnedFeatures] = field(default_factory=list)  # every copy for the global search, on first use

    @property
    def network_scale(self) -> float:
        return min(self.scale)


@dataclass
class SortingSide:
    """The sorting crop as the networks see it: full-resolution features (keypoints in crop px in
    ``keypoints``), ``scale`` network px per crop px, and the enhanced crop the probe is made from."""

    features: Features
    keypoints: np.ndarray
    scale: float
    enhanced: np.ndarray
    probe: tuple[Features, np.ndarray, float] | None = None  # (features, keypoints in crop px, scale), lazily
    expected_scale: float | None = None  # crop px per recognition px by the calibrations (the scale hint)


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
    min_search_side_px = MIN_IMAGE_SIDE  # the extractor's smallest image

    def __init__(self, settings: LocatorSettings) -> None:
        super().__init__(settings)
        self.imssp = settings.imssp
        bad = [a for a in self.imssp.rotations_deg if not 0 <= a < 360]
        if bad or not self.imssp.rotations_deg:
            raise ValueError(f"locator.imssp.rotations_deg: angles in [0, 360), at least one; got {bad}")
        self.onnx = self._onnx_settings(settings)
        self.models = load_models(settings=self.onnx)  # verifies sha256 of every model file
        self.second_opinion = self._open_second_opinion(settings)
        self._place_locator: ImsspLocator | None = None  # the places' locator (:meth:`_locate_place`)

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

    @property
    def cores_per_call(self) -> int:
        return self.onnx.threads or os.cpu_count() or 1  # 0: ONNX Runtime's default, every core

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

    def _prepare_features(self, prepared: PreparedTarget, yield_to: Callable[[], None]) -> TurnedCopies:
        # Where the sorting camera resolves the rock more coarsely than the recognition image (scale hint < 1),
        # its crop reaches the network enlarged, without the finer detail: the recognition image is low-passed
        # to the same detail first, so that both descriptors describe the same thing.
        source, s = prepared.image, self.imssp.network_scale
        hint = prepared.scale_hint
        if self.imssp.recognition_lowpass and hint is not None and 0 < hint < 1.0:
            source = _lowpass(source, hint)
        # The whole image is enhanced (the MSRCR normalisation is global); each copy is then cut around the target.
        image, mask = self._enhance(source), prepared.mask
        if abs(s - 1.0) > 1e-6:
            size = (max(32, round(image.shape[1] * s)), max(32, round(image.shape[0] * s)))
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
            mask = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
        scale = (image.shape[1] / prepared.image.shape[1], image.shape[0] / prepared.image.shape[0])
        copies = TurnedCopies(
            image, mask, _hull(mask), scale, self.imssp.rotations_deg, [], self.imssp.turn_probe_scale
        )
        if copies.probe_scale <= 0:  # no probes: every copy at full resolution now
            for i in range(len(copies.angles)):
                yield_to()  # one turned extraction at a time: sorting-time matching goes first
                copies.probes.append(self._copy(copies, i))
            return copies
        if self.imssp.expected_turn_ahead:
            yield_to()
            self._copy(copies, _nearest_turn(copies.angles, 0.0))
        if self.imssp.turn_probes_ahead:
            self._probes(copies, yield_to)
        return copies

    def _probes(self, copies: TurnedCopies, yield_to: Callable[[], None] = lambda: None) -> list[TurnedFeatures]:
        """Every turned copy at the probes' resolution, extracted on first use and kept with the target."""
        if copies.probes:
            return copies.probes
        p = copies.probe_scale
        image, mask, scale = copies.image, copies.mask, copies.scale
        small = cv2.resize(
            image,
            (max(32, round(image.shape[1] * p)), max(32, round(image.shape[0] * p))),
            interpolation=cv2.INTER_AREA,
        )
        small_mask = cv2.resize(mask, small.shape[1::-1], interpolation=cv2.INTER_NEAREST)
        small_hull = _hull(small_mask)
        small_scale = (scale[0] * small.shape[1] / image.shape[1], scale[1] * small.shape[0] / image.shape[0])
        probes = []
        for angle in copies.angles:
            yield_to()
            probes.append(
                self._extract_turned(
                    small,
                    small_mask,
                    small_hull,
                    small_scale,
                    angle,
                    self.imssp.turn_probe_top_k,
                    round(self.imssp.turn_probe_context_px * p),
                )
            )
        copies.probes = probes
        return probes

    def _copy(self, copies: TurnedCopies, i: int) -> TurnedFeatures:
        """The full-resolution copy ``i``, extracted on first use and kept with the target."""
        if i not in copies.full:
            copies.full[i] = self._extract_turned(
                copies.image,
                copies.mask,
                copies.hull,
                copies.scale,
                copies.angles[i],
                self.onnx.top_k_recognition,
                self.imssp.recognition_context_px,
            )
        return copies.full[i]

    def _extract_turned(
        self,
        image: np.ndarray,
        mask: np.ndarray,
        hull: np.ndarray,
        scale: tuple[float, float],
        angle: float,
        top_k: int,
        margin_px: int,
    ) -> TurnedFeatures:
        """Features of ``image`` turned by ``angle``, on the window around the turned outline (``hull``) grown by
        ``margin_px`` (0: the whole turned image), the keypoints mapped back to recognition pixels (``scale``:
        image px per recognition px)."""
        img, window_mask, m = _turned_window(image, mask, hull, angle, margin_px)
        # The graph's top-K is taken before the mask: the small graph (its descriptor sampling costs a quarter)
        # only where the outline fills enough of the window to keep the budget inside it, as a probe's tight
        # window does; a copy's window with room for context, or the whole image, needs the large one.
        small = self.models.sorting_extractor
        extractor = self.models.extractor
        if small is not None and margin_px > 0:
            inside = np.count_nonzero(window_mask) / window_mask.size
            if small.top_k_max * inside >= SMALL_GRAPH_BUDGET_FACTOR * top_k:
                extractor = small
        k = min(top_k, extractor.top_k_max)
        f = extractor.extract(img, top_k=k, mask=window_mask, pad=self.imssp.pad)
        back = _place(f.keypoints.astype(np.float64), cv2.invertAffineTransform(m))
        # The matcher sees the keypoints in the whole turned image, as in training: it normalises them by the
        # image size, and a window a third the size would look three times as large to its attention.
        canvas, size = turn_matrix(angle, image.shape[1], image.shape[0])
        f = replace(f, keypoints=_place(back, canvas).astype(np.float32), image_size=size)
        return TurnedFeatures(angle, f, unscale_points(back, scale[0], scale[1]), min(scale))

    def _sorting_features(
        self, sorting_crop: np.ndarray, timings: dict[str, float], scale_hint: float | None, network_scale: float
    ) -> SortingSide:
        """XFeat features of the crop resampled to the recognition features' scale (``network_scale`` network
        pixels per recognition pixel) and enhanced; their keypoints in crop pixels; and the resampling factor
        (network pixels per crop pixel, the smaller axis's)."""
        t0 = time.perf_counter()
        # Resample the crop to the recognition scale: the network then sees the rock at the size it was
        # recognised at, and a smaller crop is faster.
        ch, cw = sorting_crop.shape[:2]
        f = self._network_px_per_sorting_px(network_scale, scale_hint, max(ch, cw))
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
        return SortingSide(fs, all_dst, min(fx, fy), crop, expected_scale=_valid_hint(scale_hint))

    def _network_px_per_sorting_px(self, network_scale: float, scale_hint: float | None, side_px: int) -> float:
        """The resampling of a sorting image (longest side ``side_px``) for the networks: to the recognition
        features' scale (``network_scale`` network px per recognition px) through the scale hint with
        ``imssp.rescale``, and never beyond ``imssp.max_crop_side_px`` a side."""
        f = network_scale
        hint = _valid_hint(scale_hint)
        if self.imssp.rescale and hint is not None:
            f /= hint
        return min(f, self.imssp.max_crop_side_px / side_px)

    def _sorting_probe(self, side: SortingSide, probe_scale: float) -> tuple[Features, np.ndarray, float]:
        """The crop's features at the probes' resolution (made once per crop): keypoints in crop px, and the
        network px per crop px."""
        if side.probe is None:
            e = side.enhanced
            small = cv2.resize(
                e,
                (max(32, round(e.shape[1] * probe_scale)), max(32, round(e.shape[0] * probe_scale))),
                interpolation=cv2.INTER_AREA,
            )
            extractor = self.models.sorting_extractor or self.models.extractor
            k = min(self.onnx.top_k_sorting, extractor.top_k_max)
            # Padded, not shrunk to the network's multiple of 32: on a small image that is a large scale change.
            f = extractor.extract(small, top_k=k, pad=True)
            fx = side.scale * small.shape[1] / e.shape[1]
            fy = side.scale * small.shape[0] / e.shape[0]
            side.probe = (f, unscale_points(f.keypoints, fx, fy), min(fx, fy))
        return side.probe

    def _matcher_inputs(
        self,
        copies: TurnedCopies,
        side: SortingSide,
        timings: dict[str, float] | None = None,
        supported: Callable[[], bool] = lambda: False,
    ) -> Iterator[tuple[TurnedFeatures, Features, np.ndarray | None]]:
        """What the matcher is given, best turned copy first: the copy, the sorting features (pre-selected) and
        their indices into ``side.features`` (None: all of them). Up to ``rotation_candidates`` copies by the
        probes' evidence; then, with ``turn_probe_fallback``, as many again by every full copy's evidence.
        ``timings`` gains the ms spent on the sorting probe and the turn estimate ("turn") and on extracting
        full copies ("copies"). ``supported()``, asked before the fallback: the copies tried explain enough
        matches (``turn_fallback_support``), so the fallback is not needed."""
        timings = {} if timings is None else timings
        t0 = time.perf_counter()
        fs, all_dst, f = side.features, side.keypoints, side.scale
        probing = copies.probe_scale > 0
        n = self.imssp.rotation_candidates
        full_sims: dict[int, np.ndarray] = {}
        if not probing:
            order, sims, fit = _turn_order(copies.probes, fs, all_dst, 3.0 / f)
            full_sims = dict(enumerate(sims))
            _spent(timings, "turn", t0)
        else:
            evidence: dict[int, tuple[int, np.ndarray | None]] = {}

            def judge(i: int) -> tuple[int, np.ndarray | None]:
                """Copy ``i``'s full-resolution evidence (extracted if need be): pairs explained, its fit."""
                if i not in evidence:
                    t1 = time.perf_counter()
                    t = self._copy(copies, i)
                    _spent(timings, "copies", t1)
                    t1 = time.perf_counter()
                    full_sims[i] = t.features.descriptors @ fs.descriptors.T
                    i0, i1 = _mutual_pairs(full_sims[i])
                    count, _, m = _turn_evidence(t.keypoints_original[i0], all_dst[i1], 3.0 / f)
                    evidence[i] = (count, m)
                    _spent(timings, "turn", t1)
                return evidence[i]

            order = []
            ties: list[int] = []
            # Most rocks land about as they were recognised: where the copy of that turn (extracted ahead) has a
            # fit trusted enough, its fit tells the turn and the probes are not needed.
            expected = _nearest_turn(copies.angles, 0.0)
            if expected in copies.full:
                count, m = judge(expected)
                if m is not None and count >= self.imssp.preselect_min_evidence and _plausible(m, side.expected_scale):
                    angle = _fit_angle(m)
                    order = sorted(range(len(copies.angles)), key=lambda i: _turn_off(copies.angles[i], angle))
                    ties = _near_turns(copies.angles, angle, order)[:n]
            if not order:
                # The turn from the probes' descriptors (a millisecond per copy instead of a matcher run per
                # turn); 3 network pixels, in sorting pixels.
                t1 = time.perf_counter()
                probes = self._probes(copies)
                _spent(timings, "copies", t1)
                t1 = time.perf_counter()
                pfs, pdst, pf = self._sorting_probe(side, copies.probe_scale)
                order, _, probe_fit = _turn_order(probes, pfs, pdst, 3.0 / pf)
                _spent(timings, "turn", t1)
                ties = order[:1]
                if probe_fit is not None:
                    ties = _near_turns(copies.angles, _fit_angle(probe_fit[1]), order)[:n]
            # The copies neither estimate can tell apart (as near the turn, within TURN_TIE_DEG) are ordered by
            # their full-resolution evidence; the best one's fit places the target.
            ties = sorted(ties, key=lambda i: -judge(i)[0])
            order = ties + [i for i in order if i not in ties]
            best = evidence[ties[0]]
            fit = (best[0], best[1]) if best[1] is not None else None
        placement = None  # recognition px -> sorting px, when the fit is strong enough
        if fit is not None and fit[0] >= self.imssp.preselect_min_evidence:
            placement = fit[1]
        tried: list[int] = []
        for i in order[:n]:
            t0 = time.perf_counter()
            t = self._copy(copies, i)
            _spent(timings, "copies", t0)
            if i not in full_sims:
                full_sims[i] = t.features.descriptors @ fs.descriptors.T
            tried.append(i)
            yield t, *self._preselected(t, full_sims[i], fs, all_dst, f, placement)
        if not (probing and self.imssp.turn_probe_fallback) or supported():
            return
        # The probes misjudged the turn (or the rock is not there): judge every copy at full resolution.
        t0 = time.perf_counter()
        full = [self._copy(copies, i) for i in range(len(copies.angles))]
        _spent(timings, "copies", t0)
        order, sims, fit = _turn_order(full, fs, all_dst, 3.0 / f)
        placement = fit[1] if fit is not None and fit[0] >= self.imssp.preselect_min_evidence else None
        for i in [i for i in order if i not in tried][:n]:
            yield full[i], *self._preselected(full[i], sims[i], fs, all_dst, f, placement)

    def _preselected(
        self,
        t: TurnedFeatures,
        sim: np.ndarray,
        fs: Features,
        all_dst: np.ndarray,
        f: float,
        placement: np.ndarray | None,
    ) -> tuple[Features, np.ndarray | None]:
        keep_n = self.imssp.sorting_preselect
        if not 0 < keep_n < len(fs):
            return fs, None
        # Where the placement puts this copy's keypoints: only a sorting keypoint near one of them can be a
        # true match. By similarity alone true partners whose descriptors the rock's turn and light have
        # changed lose their place to clutter. The clutter still fills the budget: the matcher's attention
        # uses it as context.
        radius = self.imssp.preselect_radius_px / f
        near = None
        if placement is not None and radius > 0:
            near = _near(_place(t.keypoints_original, placement), all_dst, radius)
        return _preselect(sim, fs, keep_n, near)

    def _propose(
        self, prepared: PreparedTarget, sorting: np.ndarray, search_box: Box | None, scale_hint: float | None
    ) -> list[Box]:
        """Where the target may be when it is not in ``search_box``, best first: every turned copy at
        COARSE_SCALE (:meth:`_coarse`) against the whole sorting image resampled to match (:meth:`_coarse_sorting`).
        Each copy keypoint's most similar sorting keypoint votes for where the target's centre would be, by the
        copy's turn and the scale hint; at each of the PLACE_PEAKS strongest places the votes cast there are
        explained by one similarity transform (RANSAC, per copy). A place where it explains at least
        PLACE_MIN_EVIDENCE pairs proposes a box around the target's centre that transform gives, the size of
        the search box (twice the target's extent without one), the most explained first, one box per place."""
        copies: TurnedCopies = prepared.features
        hint = _valid_hint(scale_hint) or 1.0
        fs, dst, f = self._coarse_sorting(sorting, copies.network_scale, scale_hint)
        h, w = sorting.shape[:2]
        centre = prepared.polygon.astype(np.float64).mean(axis=0)
        extent = max(8.0, float(np.ptp(prepared.polygon, axis=0).max()) * hint)  # the target's side, sorting px
        cell = extent / 8
        votes = np.zeros((int(h / cell) + 1, int(w / cell) + 1), np.float32)
        cast = []
        for t in self._coarse(copies):
            sim = t.features.descriptors @ fs.descriptors.T
            if not sim.size:
                continue
            i1 = sim.argmax(axis=1)
            i0 = np.flatnonzero(sim[np.arange(len(i1)), i1] > TURN_MIN_SIMILARITY)
            i1 = i1[i0]
            m, _ = turn_matrix(t.angle_deg, 1, 1)
            at = dst[i1] + (centre - t.keypoints_original[i0]) @ (hint * m[:, :2]).T  # the centre each pair puts
            cast.append((t, i0, i1, at))
            g = np.floor(at / cell).astype(np.intp)
            inside = (g[:, 0] >= 0) & (g[:, 0] < votes.shape[1]) & (g[:, 1] >= 0) & (g[:, 1] < votes.shape[0])
            np.add.at(votes, (g[inside, 1], g[inside, 0]), 1.0)
        votes = np.asarray(cv2.GaussianBlur(votes, (0, 0), 1.0), np.float32)
        places: list[tuple[int, np.ndarray]] = []
        reach = int(np.ceil(extent / cell))
        for _ in range(PLACE_PEAKS):
            y, x = np.unravel_index(int(np.argmax(votes)), votes.shape)
            if votes[y, x] <= 0:
                break
            votes[max(0, y - reach) : y + reach + 1, max(0, x - reach) : x + reach + 1] = 0
            peak = np.array([(x + 0.5) * cell, (y + 0.5) * cell])
            best: tuple[int, np.ndarray | None] = (0, None)
            for t, i0, i1, at in cast:
                near = np.hypot(*(at - peak).T) < extent / 3
                if near.sum() >= 3:
                    count, _, fit = _turn_evidence(t.keypoints_original[i0[near]], dst[i1[near]], 3.0 / f)
                    if fit is not None and count > best[0]:
                        best = (count, fit)
            if best[1] is not None and best[0] >= PLACE_MIN_EVIDENCE:
                places.append((best[0], _place(centre[None], best[1])[0]))
        if search_box is not None:
            side = max(search_box[2] - search_box[0], search_box[3] - search_box[1])
        else:
            side = int(2 * extent)
        boxes: list[Box] = []
        for _, c in sorted(places, key=lambda p: -p[0]):
            box = (int(c[0] - side / 2), int(c[1] - side / 2), int(c[0] + side / 2), int(c[1] + side / 2))
            if all(abs(box[0] - b[0]) > side / 2 or abs(box[1] - b[1]) > side / 2 for b in boxes):
                boxes.append(box)
        return boxes

    def _locate_place(
        self, prepared: PreparedTarget, sorting: np.ndarray, box: Box, scale_hint: float | None
    ) -> LocateResult:
        """A place the coarse search proposed: the normal locate and verification with the copy nearest the turn
        estimate only and without the slow fallbacks (every copy at full resolution, the second opinion). The
        coarse search has found the rock's features there, so a place either gives a verified target at that
        copy or is a wrong place, which then costs one copy's matching instead of every fallback."""
        if self._place_locator is None:
            quick = copy.copy(self)
            quick.imssp = replace(self.imssp, turn_probe_fallback=False, rotation_candidates=1)
            quick.second_opinion = None
            self._place_locator = quick
        return self._place_locator._locate_in(prepared, sorting, box, scale_hint)

    def _coarse_sorting(
        self, sorting: np.ndarray, network_scale: float, scale_hint: float | None
    ) -> tuple[Features, np.ndarray, float]:
        """The whole sorting image as the coarse search sees it: resampled so the target appears as in the coarse
        copies (at most ``max_crop_side_px`` a side), enhanced, and extracted in tiles of about COARSE_TILE_PX,
        each with the large graph's whole top-K (one top-K over the whole image leaves a small rock among many
        only a few dozen keypoints). Returns the features, their keypoints in sorting px and the network px per
        sorting px."""
        h, w = sorting.shape[:2]
        f = self._network_px_per_sorting_px(network_scale * COARSE_SCALE, scale_hint, max(h, w))
        small = cv2.resize(sorting, (max(32, round(w * f)), max(32, round(h * f))), interpolation=cv2.INTER_AREA)
        image = self._enhance(small)
        sh, sw = image.shape[:2]
        extractor = self.models.extractor
        rows, cols = max(1, round(sh / COARSE_TILE_PX)), max(1, round(sw / COARSE_TILE_PX))
        points, descriptors = [], []
        for r in range(rows):
            for c in range(cols):
                # Tiles overlap by the network's stride, so no keypoint is lost to a tile's border.
                y0, y1 = max(0, r * sh // rows - 32), min(sh, (r + 1) * sh // rows + 32)
                x0, x1 = max(0, c * sw // cols - 32), min(sw, (c + 1) * sw // cols + 32)
                tile = extractor.extract(image[y0:y1, x0:x1], top_k=extractor.top_k_max, pad=True)
                points.append(tile.keypoints + np.array([x0, y0], np.float32))
                descriptors.append(tile.descriptors)
        kp = np.concatenate(points)
        fs = Features(kp, np.ones(len(kp), np.float32), np.concatenate(descriptors), (sw, sh))
        return fs, unscale_points(kp, sw / w, sh / h), min(sw / w, sh / h)

    def _coarse(self, copies: TurnedCopies) -> list[TurnedFeatures]:
        """Every turned copy at COARSE_SCALE, whole, extracted on first use and kept with the target."""
        if not copies.coarse:
            image, mask, scale = copies.image, copies.mask, copies.scale
            size = (max(32, round(image.shape[1] * COARSE_SCALE)), max(32, round(image.shape[0] * COARSE_SCALE)))
            small = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
            small_mask = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
            small_scale = (scale[0] * size[0] / image.shape[1], scale[1] * size[1] / image.shape[0])
            hull = _hull(small_mask)
            copies.coarse = [
                self._extract_turned(small, small_mask, hull, small_scale, a, self.onnx.top_k_recognition, 0)
                for a in copies.angles
            ]
        return copies.coarse

    def _match(
        self, prepared: PreparedTarget, sorting_crop: np.ndarray, timings: dict[str, float], scale_hint: float | None
    ) -> MatchSet:
        copies: TurnedCopies = prepared.features
        side = self._sorting_features(sorting_crop, timings, scale_hint, copies.network_scale)
        fs, all_dst = side.features, side.keypoints
        t3 = time.perf_counter()
        empty = np.zeros((0, 2), np.float64)
        if len(fs) < 4:
            timings["match"] = 0.0
            all_src = self._copy(copies, 0).keypoints_original
            return MatchSet(empty, empty, np.zeros(0), len(all_src), len(fs), all_src, all_dst)
        best: tuple[TurnedFeatures, np.ndarray, np.ndarray] | None = None
        best_support = -1
        geometry = self.settings.geometry
        plenty = 2 * geometry.min_inliers  # supported matches enough for a verified fit: no other matcher run
        fallback_support = self.imssp.turn_fallback_support * geometry.min_inliers
        inputs = self._matcher_inputs(copies, side, timings, lambda: best_support >= fallback_support)
        for t, sub, idx in inputs:
            for matcher in (self.models.matcher, self.models.fallback_matcher):
                if matcher is None:
                    break
                if matcher is self.models.fallback_matcher and best_support >= plenty:
                    break  # the first matcher's matches suffice: the deeper one only for weak support
                m = matcher.match_features(t.features, sub)
                pairs = m.matches if idx is None else np.stack([m.matches[:, 0], idx[m.matches[:, 1]]], axis=1)
                # Judge a turn by how many of its matches one homography explains, not by how many matches
                # it has: a wrong turn can still give dozens of (inconsistent) matches. Only the matches the
                # fit will draw on count (at or above fit_min_confidence): the unconfident ones would make a
                # weak first matcher look supported, and the fallback would not run.
                voting = self._voting(m.confidences)
                support = _homography_support(
                    t.keypoints_original[pairs[voting, 0]],
                    all_dst[pairs[voting, 1]],
                    m.confidences[voting],
                    geometry,
                )
                if support > best_support:
                    best, best_support = (t, pairs, m.confidences), support
            if best_support >= plenty:
                break
        # The matcher runs and what decides between them; the turn estimate and the copies are their own stages.
        timings["match"] = (time.perf_counter() - t3) * 1e3 - timings.get("turn", 0.0) - timings.get("copies", 0.0)
        assert best is not None
        t, pairs, conf = best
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


def _spent(timings: dict[str, float], stage: str, t0: float) -> None:
    timings[stage] = timings.get(stage, 0.0) + (time.perf_counter() - t0) * 1e3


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


def _hull(mask: np.ndarray) -> np.ndarray:
    """Convex hull (N x 2, px) of the mask's pixels; the whole image's corners when the mask is empty."""
    pts = cv2.findNonZero((mask > 0).astype(np.uint8))
    if pts is None:
        h, w = mask.shape[:2]
        return np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    return cv2.convexHull(pts).reshape(-1, 2).astype(np.float64)


def _turned_window(
    image: np.ndarray, mask: np.ndarray, hull: np.ndarray, angle: float, margin_px: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``image`` and ``mask`` turned by ``angle`` and cut to the turned ``hull``'s bounding box grown by
    ``margin_px`` and then to a multiple of 32 px a side (the network's stride: no resize in the graph), and the
    2x3 affine taking ``image`` px to window px. ``margin_px`` 0: the whole turned image."""
    h, w = image.shape[:2]
    m, size = turn_matrix(angle, w, h)
    if margin_px > 0:
        pts = _place(hull, m)
        lo = np.floor(pts.min(axis=0)) - margin_px
        side = np.ceil(pts.max(axis=0)) + 1 + margin_px - lo
        padded = np.maximum(32, np.ceil(side / 32) * 32)
        lo -= np.floor((padded - side) / 2)
        m = m.copy()
        m[:, 2] -= lo
        size = (int(padded[0]), int(padded[1]))
    elif angle % 360 == 0:
        return image, mask, m
    # Outside the original image the window is 0: the mask keeps keypoints off it.
    img = cv2.warpAffine(image, m, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    msk = cv2.warpAffine(mask, m, size, flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return img, msk, m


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
    near = _near_turns([t.angle_deg for t in turned], angle, order)
    return near + [i for i in order if i not in near], sims, (count, m)


def _near_turns(angles: Sequence[float], angle: float, order: Sequence[int]) -> list[int]:
    """The copies (indices into ``angles``, in the order of ``order``) nearest to the turn ``angle``: the
    nearest, and any within TURN_TIE_DEG of as near (half-way between two copies either may match better)."""
    off = [_turn_off(a, angle) for a in angles]
    return [i for i in order if off[i] <= min(off) + TURN_TIE_DEG]


def _turn_off(a: float, b: float) -> float:
    """How far apart two turns are (degrees, in [0, 180])."""
    return abs((a - b + 180.0) % 360.0 - 180.0)


def _nearest_turn(angles: Sequence[float], angle: float) -> int:
    """Index of the turn in ``angles`` nearest to ``angle``."""
    return min(range(len(angles)), key=lambda i: _turn_off(angles[i], angle))


def _valid_hint(scale_hint: float | None) -> float | None:
    """The scale hint where it is one (a positive scale), else None: a hint of 0 or below says nothing."""
    return scale_hint if scale_hint is not None and scale_hint > 0 else None


def _plausible(m: np.ndarray, expected_scale: float | None) -> bool:
    """Whether a similarity fit's scale agrees with the calibrations' (within TURN_FIT_SCALE_TOLERANCE; any
    scale without them). A handful of descriptor pairs can agree on a similarity by chance, at a scale the
    cameras cannot give."""
    if expected_scale is None:
        return True
    scale = float(np.sqrt(abs(np.linalg.det(m[:, :2]))))
    return abs(scale / expected_scale - 1.0) <= TURN_FIT_SCALE_TOLERANCE


def _fit_angle(m: np.ndarray) -> float:
    """The turn (degrees, clockwise on screen, in [0, 360)) of a 2x3 similarity transform."""
    return float(np.degrees(np.arctan2(m[1, 0], m[0, 0])) % 360.0)


class SuperPointSuperGlueLocator(ImsspLocator):
    """The seed's networks in the same pipeline: improved MSRCR -> SuperPoint -> SuperGlue -> PROSAC. The
    pipeline settings (enhancement, turns, crop, refinement) are ``locator.imssp``'s; the models and their
    budgets are ``locator.superpoint_superglue.onnx`` (default: the weights trained in this project)."""

    backend_name = "superpoint+superglue"

    def __init__(self, settings: LocatorSettings) -> None:
        super().__init__(settings)
        # Whole turned images, every copy when the target arrives, as the seed runs them: on windows around the
        # outline these networks find fewer unturned rocks (3 of 10 instead of 7 in tests/test_locator_spsg.py's
        # sweep), and their probes would cost what the copies cost.
        self.imssp = replace(self.imssp, recognition_context_px=0, turn_probe_scale=0.0)

    def _onnx_settings(self, settings: LocatorSettings) -> OnnxSettings:
        return settings.superpoint_superglue.onnx

    def _open_second_opinion(self, settings: LocatorSettings) -> Locator | None:
        return None  # this backend measures the seed's networks: nothing else decides for them
