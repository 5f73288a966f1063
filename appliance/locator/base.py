"""The locator interface: (recognition image, target outline, sorting image, search box) -> result.

A backend only produces matched point pairs sorted best-first (``_match``); cropping, masking,
the robust homography, its verification and the outline in the sorting image are shared here.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from appliance.base.registry import BackendRegistry
from appliance.locator.geometry import (
    HomographyFit,
    appearance_agreement,
    fit_homography,
    project,
    refine_matches_ncc,
    refit_homography,
    sample_mask,
)
from appliance.locator.guided import guided_pairs
from appliance.locator.settings import GuidedMatchSettings, LocatorSettings, MatchRefineSettings
from calibration.belt_geometry import GraspPose, direction_deg, rect_pose

Box = tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive) in sorting pixels


@dataclass(frozen=True)
class MatchSet:
    """Matched points, best first. ``src`` in recognition pixels, ``dst`` in the sorting crop."""

    src: np.ndarray
    dst: np.ndarray
    scores: np.ndarray  # higher is better
    keypoints_src: int
    keypoints_dst: int
    # Every detected keypoint (not only the matched ones): the benchmark's recall needs them.
    all_src: np.ndarray | None = None
    all_dst: np.ndarray | None = None
    # For guided matching (None when the backend has no descriptors): each match's keypoints as indices into
    # all_src/all_dst, and every keypoint's L2-normalised descriptor.
    src_index: np.ndarray | None = None
    dst_index: np.ndarray | None = None
    descriptors_src: np.ndarray | None = None
    descriptors_dst: np.ndarray | None = None

    def guidable(self) -> bool:
        """Whether the set carries what guided matching needs."""
        return (
            self.all_src is not None
            and self.all_dst is not None
            and self.src_index is not None
            and self.dst_index is not None
            and self.descriptors_src is not None
            and self.descriptors_dst is not None
        )


@dataclass(frozen=True)
class LocateResult:
    found: bool
    reason: str | None  # why not found; None when found
    homography: np.ndarray | None  # recognition pixels -> sorting pixels
    polygon: np.ndarray | None  # target outline in sorting pixels
    rect: GraspPose | None  # minimum-area rectangle in sorting pixels
    matches: int
    inliers: int
    keypoints: tuple[int, int]
    timings_ms: dict[str, float] = field(default_factory=dict)
    src: np.ndarray | None = None  # matched points (recognition px), for the benchmark
    dst: np.ndarray | None = None  # matched points (sorting px)
    inlier_mask: np.ndarray | None = None
    scores: np.ndarray | None = None  # match confidences, best first, aligned with src/dst
    # The last ``guided`` of src/dst are guided matches (appliance.locator.guided), not the matcher's: they
    # are inliers, not putative matches (``matches`` does not count them; their score is their similarity).
    guided: int = 0
    all_src: np.ndarray | None = None  # every recognition keypoint (px)
    all_dst: np.ndarray | None = None  # every sorting keypoint (px, full image)
    model: str = "homography"  # "similarity" when a homography refused for its shape was replaced
    second_opinion: bool = False  # the result is the second opinion's (the primary matching found nothing)
    appearance: float | None = None  # geometry.appearance_agreement under the fit; None: not measured
    # The recognition rectangle's long side carried by the homography (2 sorting px: centre, a point along it):
    # the direction the grasp rectangle follows where two rectangles are nearly as small (belt.RECT_AREA_TIE).
    axis: np.ndarray | None = None

    def summary(self) -> dict[str, object]:
        """The JSON of ``gangue match --json``: sorting-image pixels, milliseconds."""
        out: dict[str, object] = {
            "found": self.found,
            "reason": self.reason,
            "homography": None if self.homography is None else np.round(self.homography, 8).tolist(),
            "polygon": None if self.polygon is None else np.round(self.polygon, 2).tolist(),
            "rect": None,
            "matches": self.matches,
            "inliers": self.inliers,
            "guided": self.guided,
            "model": self.model,
            "second_opinion": self.second_opinion,
            "appearance": None if self.appearance is None else round(self.appearance, 3),
            "keypoints": list(self.keypoints),
            "ms": round(self.timings_ms.get("total", 0.0), 2),
            "timings_ms": {k: round(v, 2) for k, v in self.timings_ms.items()},
        }
        if self.rect is not None:
            r = self.rect
            out["rect"] = {
                "center": [round(r.x_mm, 2), round(r.y_mm, 2)],
                "size": [round(r.length_mm, 2), round(r.width_mm, 2)],
                "angle": round(r.angle_deg, 2),
            }
        return out


@dataclass(frozen=True)
class MatchStage:
    """What :meth:`Locator.match_stage` found: the search box used, the matches (``dst`` in crop pixels),
    the stage timings (ms) and the time the stage took."""

    box: Box
    matches: MatchSet
    timings: dict[str, float]
    ms: float
    scale_hint: float | None = None  # what the stage was given (the second opinion is given it too)


@dataclass
class PreparedTarget:
    """A recognition target made ready for matching once, when it arrives (not on the sorting-time path).

    ``features`` is backend-specific (for example learned features of the image turned by 0/90/180/270
    degrees); ``prepare_ms`` is what preparing cost.
    """

    image: np.ndarray
    polygon: np.ndarray
    mask: np.ndarray
    features: Any = None
    prepare_ms: float = 0.0
    second: PreparedTarget | None = None  # the second opinion's own preparation (Locator.second_opinion)
    scale_hint: float | None = None  # expected sorting px per recognition px it was prepared for (None: unknown)
    axis: np.ndarray = field(init=False)  # recognition_axis(polygon): what LocateResult.axis carries
    grey32: np.ndarray = field(init=False, repr=False)  # float32 grey: the sub-pixel refinement's templates

    def __post_init__(self) -> None:
        self.axis = recognition_axis(self.polygon)
        self.grey32 = _grey32(self.image)


class Locator(ABC):
    backend_name = "abstract"

    def __init__(self, settings: LocatorSettings) -> None:
        self.settings = settings
        # Another locator asked when this one finds no verified target (set by a backend from its settings).
        self.second_opinion: Locator | None = None

    def warm_up(self) -> None:
        """Run once on a synthetic pair so the first real target pays no start-up cost."""
        rng = np.random.default_rng(0)
        img = cv2.GaussianBlur(rng.integers(0, 255, (240, 320, 3), dtype=np.uint8), (0, 0), 2)
        poly = np.array([[40, 40], [280, 40], [280, 200], [40, 200]], np.float32)
        self.locate(img, poly, img, None)

    def prepare(
        self,
        recognition: np.ndarray,
        polygon: np.ndarray,
        yield_to: Callable[[], None] | None = None,
        scale_hint: float | None = None,
    ) -> PreparedTarget:
        """Target mask (outline grown by ``mask_dilate_px``) and whatever the backend can compute ahead.
        ``yield_to``: called between the backend's units of work (the service's prepare thread waits there
        while sorting-time matching runs, so that a capture never shares the CPU with a preparation).
        ``scale_hint``: the sorting pixels per recognition pixel expected where the target will be captured
        (as for ``locate_prepared``; None when unknown)."""
        t0 = time.perf_counter()
        mask: np.ndarray = np.zeros(recognition.shape[:2], np.uint8)
        cv2.fillPoly(mask, [np.round(polygon).astype(np.int32).reshape(-1, 1, 2)], 255)
        grow = self.settings.geometry.mask_dilate_px
        if grow > 0:
            mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1)))
        prepared = PreparedTarget(recognition, np.asarray(polygon, np.float32), mask, scale_hint=scale_hint)
        prepared.features = self._prepare_features(prepared, yield_to or _no_wait)
        if self.second_opinion is not None:
            (yield_to or _no_wait)()
            prepared.second = self.second_opinion.prepare(recognition, polygon, yield_to, scale_hint)
        prepared.prepare_ms = _ms(t0)
        return prepared

    def locate(
        self,
        recognition: np.ndarray,
        polygon: np.ndarray,
        sorting: np.ndarray,
        search_box: Box | None = None,
        scale_hint: float | None = None,
    ) -> LocateResult:
        """Prepare and locate in one call (``gangue match``, the benchmark's cold path)."""
        prepared = self.prepare(recognition, polygon, scale_hint=scale_hint)
        return self.locate_prepared(prepared, sorting, search_box, scale_hint)

    def locate_prepared(
        self,
        prepared: PreparedTarget,
        sorting: np.ndarray,
        search_box: Box | None = None,
        scale_hint: float | None = None,
    ) -> LocateResult:
        """Find a prepared target in ``sorting`` within ``search_box``. ``scale_hint``: expected sorting
        pixels per recognition pixel (from the calibrations), None when unknown."""
        stage = self.match_stage(prepared, sorting, search_box, scale_hint)
        if isinstance(stage, LocateResult):
            return stage
        return self.fit_stage(prepared, sorting, stage)

    def match_stage(
        self,
        prepared: PreparedTarget,
        sorting: np.ndarray,
        search_box: Box | None = None,
        scale_hint: float | None = None,
    ) -> MatchStage | LocateResult:
        """The backend's part: crop the search box and match (a LocateResult when there is nothing to match).
        Split from :meth:`fit_stage` so that the benchmark can give one match set to methods that differ only
        in their geometry settings (RANSAC vs PROSAC) instead of matching twice."""
        t0 = time.perf_counter()
        h, w = sorting.shape[:2]
        x0, y0, x1, y1 = search_box if search_box is not None else (0, 0, w, h)
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(w, x1), min(h, y1)
        if x1 - x0 < 16 or y1 - y0 < 16:
            return self._miss("empty_search_region", 0, 0, (0, 0), {"total": _ms(t0)})
        crop = sorting[y0:y1, x0:x1]
        timings: dict[str, float] = {}
        ms = self._match(prepared, crop, timings, scale_hint)
        return MatchStage((x0, y0, x1, y1), ms, timings, _ms(t0), scale_hint)

    def fit_stage(self, prepared: PreparedTarget, sorting: np.ndarray, stage: MatchStage) -> LocateResult:
        """Robust fit, refinement, verification and the outline, with this locator's geometry settings; when
        that finds no verified target, the second opinion's result on the same search region if it finds one."""
        result = self._fit(prepared, sorting, stage)
        if result.found or self.second_opinion is None or prepared.second is None:
            return result
        other = self.second_opinion.locate_prepared(prepared.second, sorting, stage.box, stage.scale_hint)
        spent = other.timings_ms.get("total", 0.0)
        # The time is the sum: the second opinion runs only after the primary matching has failed.
        timings = {**result.timings_ms, "second_opinion": spent, "total": result.timings_ms.get("total", 0.0) + spent}
        if other.found:
            return replace(other, timings_ms=timings, second_opinion=True)
        return replace(result, timings_ms=timings)

    def _fit(self, prepared: PreparedTarget, sorting: np.ndarray, stage: MatchStage) -> LocateResult:
        t1 = time.perf_counter()
        polygon = prepared.polygon
        h, w = sorting.shape[:2]
        x0, y0, x1, y1 = stage.box
        ms = stage.matches
        timings = dict(stage.timings)
        offset = np.array([x0, y0], dtype=np.float64)
        dst = ms.dst + offset if len(ms.dst) else ms.dst.reshape(-1, 2)
        all_dst = ms.all_dst + offset if ms.all_dst is not None and len(ms.all_dst) else ms.all_dst
        src, scores = ms.src, ms.scores
        sample = self._fit_sample(ms)
        fit = fit_homography(src, dst, self.settings.geometry, polygon, sample)
        timings["geometry"] = _ms(t1)
        with_guided: _WithGuided | None = None
        guided = self._guided_settings()
        if guided is not None and guided.enabled and fit.reason is None and fit.homography is not None:
            tg = time.perf_counter()
            with_guided = _add_guided(ms, all_dst, dst, sample, fit, guided)
            if with_guided is not None:
                src, dst, scores, sample, fit = (
                    with_guided.src,
                    with_guided.dst,
                    with_guided.scores,
                    with_guided.sample,
                    with_guided.fit,
                )
            timings["guided"] = _ms(tg)
        refine = self._refine_settings()
        if refine is not None and refine.enabled and fit.reason is None and fit.homography is not None:
            t2 = time.perf_counter()
            # The result keeps the matcher's keypoint pairs (what the benchmark's P/R are defined on); only the
            # fit, hence the outline and the grasp pose, comes from the refined coordinates.
            _, _, fit = self._refine_fit(
                prepared, sorting, (x0, y0, x1, y1), src, dst, fit, refine, sample, putative=len(ms.src)
            )
            timings["refine"] = _ms(t2)
        if with_guided is not None:
            fit = _one_to_one(fit, with_guided.pairs)
        appearance = None
        if fit.reason is None and fit.homography is not None and self.settings.geometry.min_appearance > 0:
            t3 = time.perf_counter()
            appearance = appearance_agreement(prepared.grey32, polygon, sorting, fit.homography)
            timings["appearance"] = _ms(t3)
        timings["total"] = stage.ms + _ms(t1)

        axis = None if fit.homography is None else project(fit.homography, prepared.axis)

        def result(found: bool, reason: str | None, outline: np.ndarray | None) -> LocateResult:
            rect = None
            if found and outline is not None and axis is not None:
                rect = rect_pose(outline, direction_deg(axis[0], axis[1]))
            return LocateResult(
                found=found,
                reason=reason,
                homography=fit.homography,
                polygon=outline,
                rect=rect,
                matches=len(ms.src),
                inliers=fit.inliers,
                keypoints=(ms.keypoints_src, ms.keypoints_dst),
                timings_ms=timings,
                src=src,
                dst=dst,
                inlier_mask=fit.inlier_mask,
                scores=scores,
                guided=0 if with_guided is None else with_guided.count,
                all_src=ms.all_src,
                all_dst=all_dst,
                model=fit.model,
                axis=axis,
                appearance=appearance,
            )

        if fit.reason is not None or fit.homography is None:
            return result(False, fit.reason, None)
        outline = project(fit.homography, polygon)
        centre = outline.mean(axis=0)
        if not (0 <= centre[0] < w and 0 <= centre[1] < h):
            return result(False, "outside_view", outline)
        if appearance is not None and appearance < self.settings.geometry.min_appearance:
            # Matches that agree on a transform, on a rock that does not look like the target: another rock.
            return result(False, "appearance", outline)
        return result(True, None, outline)

    def _refine_fit(
        self,
        prepared: PreparedTarget,
        sorting: np.ndarray,
        box: Box,
        src: np.ndarray,
        dst: np.ndarray,
        fit: HomographyFit,
        refine: MatchRefineSettings,
        sample: np.ndarray | None = None,
        putative: int | None = None,
    ) -> tuple[np.ndarray, np.ndarray, HomographyFit]:
        """Sub-pixel refinement of the inliers at full sorting resolution, then a least-squares refit on the
        refined points; the inliers are the matched keypoint pairs that the refit homography agrees with.
        The refit replaces the fit only when it passes every check (``putative``: the leading matches the
        inlier ratio is taken over, see :func:`refit_homography`)."""
        assert fit.homography is not None
        x0, y0, x1, y1 = box
        pad = refine.patch_px // 2 + refine.search_px + 2
        # Only the search region (plus what the patches reach) is converted: the full frame is 1.5 Mpx.
        bx0, by0 = max(0, x0 - pad), max(0, y0 - pad)
        region = sorting[by0 : min(sorting.shape[0], y1 + pad), bx0 : min(sorting.shape[1], x1 + pad)]
        offset = np.array([bx0, by0], np.float64)
        shift = np.array([[1, 0, -bx0], [0, 1, -by0], [0, 0, 1]], np.float64)
        got = refine_matches_ncc(
            prepared.grey32,
            _grey32(region),
            shift @ fit.homography,
            src,
            dst - offset,
            fit.inlier_mask,
            refine.patch_px,
            refine.search_px,
            refine.min_ncc,
        )
        src2, dst2 = got.src, got.dst + offset
        again = refit_homography(
            src2,
            dst2,
            fit.inlier_mask,
            self.settings.geometry,
            prepared.polygon,
            select=(src, dst),
            model=fit.model,
            sample=sample,
            putative=putative,
        )
        if again is None or again.reason is not None:
            return src, dst, fit
        return src2, dst2, again

    def _refine_settings(self) -> MatchRefineSettings | None:
        """Backend hook: sub-pixel match refinement settings (default: none)."""
        return None

    def _guided_settings(self) -> GuidedMatchSettings | None:
        """Backend hook: guided matching settings (default: none; it also needs descriptors in the MatchSet)."""
        return None

    def _fit_sample(self, matches: MatchSet) -> np.ndarray | None:
        """Backend hook: the matches the robust fit draws from and counts (default: all)."""
        return None

    @staticmethod
    def _miss(reason: str, matches: int, inliers: int, kp: tuple[int, int], t: dict[str, float]) -> LocateResult:
        return LocateResult(False, reason, None, None, None, matches, inliers, kp, t)

    def _prepare_features(self, prepared: PreparedTarget, yield_to: Callable[[], None]) -> Any:
        """Backend hook: what can be computed from the recognition target alone (default: nothing)."""
        return None

    @abstractmethod
    def _match(
        self, prepared: PreparedTarget, sorting_crop: np.ndarray, timings: dict[str, float], scale_hint: float | None
    ) -> MatchSet:
        """Matched points best-first (``dst`` in crop pixels); record stage timings (ms) in ``timings``."""


def recognition_axis(polygon: np.ndarray) -> np.ndarray:
    """The long side of the recognition outline's minimum-area rectangle: its centre and the middle of its
    short side (recognition px), the two points ``LocateResult.axis`` carries into the sorting image."""
    r = rect_pose(polygon)
    half = np.array([np.cos(np.radians(r.angle_deg)), np.sin(np.radians(r.angle_deg))]) * r.length_mm / 2.0
    c = np.array([r.x_mm, r.y_mm])
    return np.stack([c, c + half])


def _no_wait() -> None:
    return None


def _grey32(image: np.ndarray) -> np.ndarray:
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    return np.ascontiguousarray(grey, np.float32)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0


registry: BackendRegistry[Locator] = BackendRegistry(
    "locator",
    {
        "classical": "appliance.locator.classical:ClassicalLocator",
        "imssp": "appliance.locator.imssp:ImsspLocator",
        "superpoint+superglue": "appliance.locator.imssp:SuperPointSuperGlueLocator",
    },
)


def open_locator(settings: LocatorSettings) -> Locator:
    return registry.load(settings.backend)(settings)


def _one_to_one(fit: HomographyFit, pairs: np.ndarray) -> HomographyFit:
    """``fit`` without the final inliers that share a keypoint (``pairs``: each match's recognition and sorting
    keypoint index) with an earlier one, the matcher's first: the refit may take back a match the fit had
    rejected whose keypoint a guided match has taken since."""
    keep = fit.inlier_mask.copy()
    seen_src: set[int] = set()
    seen_dst: set[int] = set()
    for i in np.flatnonzero(keep):
        a, b = int(pairs[i, 0]), int(pairs[i, 1])
        if a in seen_src or b in seen_dst:
            keep[i] = False
        else:
            seen_src.add(a)
            seen_dst.add(b)
    return fit if keep.sum() == fit.inliers else replace(fit, inlier_mask=keep)


@dataclass(frozen=True)
class _WithGuided:
    """The matches with a verified fit's guided matches appended, as the fit's later steps take them."""

    src: np.ndarray  # recognition px
    dst: np.ndarray  # sorting px
    scores: np.ndarray  # the matcher's confidences, then the guided matches' descriptor similarities
    sample: np.ndarray  # the fit's sample: the guided matches neither sample nor vote (weak_match_threshold_px)
    fit: HomographyFit  # with the guided matches as inliers
    pairs: np.ndarray  # (N + K, 2) each match's recognition and sorting keypoint index
    count: int  # K


def _add_guided(
    ms: MatchSet,
    all_dst: np.ndarray | None,
    dst: np.ndarray,
    sample: np.ndarray | None,
    fit: HomographyFit,
    guided: GuidedMatchSettings,
) -> _WithGuided | None:
    """``fit``'s guided matches appended to ``ms`` (``dst``, ``all_dst``: its matched and all sorting keypoints
    in sorting pixels); None when the backend gave no descriptors or there are none. Keypoints in an inlier are
    no candidates; those only in a rejected match are (its matcher paired them wrongly)."""
    if not ms.guidable() or all_dst is None or fit.homography is None:
        return None
    assert ms.all_src is not None and ms.src_index is not None and ms.dst_index is not None
    assert ms.descriptors_src is not None and ms.descriptors_dst is not None
    src_used = np.zeros(len(ms.all_src), bool)
    dst_used = np.zeros(len(all_dst), bool)
    src_used[ms.src_index[fit.inlier_mask]] = True
    dst_used[ms.dst_index[fit.inlier_mask]] = True
    found = guided_pairs(
        fit.homography,
        ms.all_src,
        all_dst,
        ms.descriptors_src,
        ms.descriptors_dst,
        src_used,
        dst_used,
        guided.radius_px,
        guided.min_similarity,
    )
    k = len(found)
    if not k:
        return None
    return _WithGuided(
        src=np.vstack([ms.src, ms.all_src[found.src_index]]),
        dst=np.vstack([dst, all_dst[found.dst_index]]),
        scores=np.concatenate([ms.scores, found.similarity.astype(np.float64)]),
        sample=np.concatenate([sample_mask(sample, len(ms.src)), np.zeros(k, bool)]),
        fit=replace(fit, inlier_mask=np.concatenate([fit.inlier_mask, np.ones(k, bool)])),
        pairs=np.vstack(
            [np.stack([ms.src_index, ms.dst_index], axis=1), np.stack([found.src_index, found.dst_index], axis=1)]
        ),
        count=k,
    )
