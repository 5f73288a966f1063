"""The locator interface: (recognition image, target outline, sorting image, search box) -> result.

A backend only produces matched point pairs sorted best-first (``_match``); cropping, masking and the search
region are shared here, the robust homography, its verification and the outline in ``appliance.locator.fit``.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import cv2
import numpy as np

from appliance.locator.fit import elapsed_ms, fit_matches
from appliance.locator.settings import GuidedMatchSettings, LocatorSettings, MatchRefineSettings
from appliance.locator.types import OCCLUDED, Box, LocateResult, MatchSet, MatchStage, PreparedTarget


class Locator(ABC):
    backend_name = "abstract"
    # A search region narrower or lower than this (a target at the edge of the view) has nothing to match.
    min_search_side_px = 16

    def __init__(self, settings: LocatorSettings) -> None:
        self.settings = settings
        if settings.opencv_threads > 0:
            cv2.setNumThreads(settings.opencv_threads)
        # Another locator asked when this one finds no verified target (set by a backend from its settings).
        self.second_opinion: Locator | None = None

    @property
    def cores_per_call(self) -> int:
        """Cores one ``prepare`` or ``locate`` call keeps busy. With one, the service prepares the next targets
        on one core while it matches a capture on the other; with more, preparation waits for the matching."""
        return 1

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
        if self.second_opinion is not None and self._second_opinion_ahead():
            (yield_to or _no_wait)()
            prepared.second = self.second_opinion.prepare(recognition, polygon, yield_to, scale_hint)
        prepared.prepare_ms = elapsed_ms(t0)
        return prepared

    def locate(
        self,
        recognition: np.ndarray,
        polygon: np.ndarray,
        sorting: np.ndarray,
        search_box: Box | None = None,
        scale_hint: float | None = None,
        global_search: bool = True,
    ) -> LocateResult:
        """Prepare and locate in one call (``gangue match``, the benchmark's cold path)."""
        prepared = self.prepare(recognition, polygon, scale_hint=scale_hint)
        return self.locate_prepared(prepared, sorting, search_box, scale_hint, global_search)

    def locate_prepared(
        self,
        prepared: PreparedTarget,
        sorting: np.ndarray,
        search_box: Box | None = None,
        scale_hint: float | None = None,
        global_search: bool = False,
    ) -> LocateResult:
        """Find a prepared target in ``sorting`` within ``search_box``. ``scale_hint``: expected sorting
        pixels per recognition pixel (from the calibrations), None when unknown. ``global_search``: when it
        is not there, look for it elsewhere in the image (:meth:`search_elsewhere`). The service does not:
        it refuses a rock found far from its prediction as likely a neighbour (far_from_prediction)."""
        result = self._locate_in(prepared, sorting, search_box, scale_hint)
        if result.found or not global_search:
            return result
        return self.search_elsewhere(prepared, sorting, search_box, scale_hint, result)

    def _locate_in(
        self, prepared: PreparedTarget, sorting: np.ndarray, box: Box | None, scale_hint: float | None
    ) -> LocateResult:
        stage = self.match_stage(prepared, sorting, box, scale_hint)
        if isinstance(stage, LocateResult):
            return stage
        return self.fit_stage(prepared, sorting, stage)

    def search_elsewhere(
        self,
        prepared: PreparedTarget,
        sorting: np.ndarray,
        search_box: Box | None,
        scale_hint: float | None,
        missed: LocateResult,
    ) -> LocateResult:
        """The target was not found in ``search_box`` (``missed``): search the places a coarse search of the
        whole image proposes (``locator.global_search``), each like the box, best first. The result found
        there (``elsewhere``), else ``missed``; either way with the time spent added ("global")."""
        gs = self.settings.global_search
        if not gs.enabled:
            return missed
        t0 = time.perf_counter()
        found: LocateResult | None = None
        for box in self._propose(prepared, sorting, search_box, scale_hint)[: gs.max_places]:
            got = self._locate_place(prepared, sorting, box, scale_hint)
            if got.found:
                found = got
                break
        spent = elapsed_ms(t0)
        total = missed.timings_ms.get("total", 0.0) + spent
        if found is not None:
            return replace(found, timings_ms={**found.timings_ms, "global": spent, "total": total}, elsewhere=True)
        return replace(missed, timings_ms={**missed.timings_ms, "global": spent, "total": total})

    def _propose(
        self, prepared: PreparedTarget, sorting: np.ndarray, search_box: Box | None, scale_hint: float | None
    ) -> list[Box]:
        """Backend hook: places to search when the target is not in ``search_box``, best first (default: the
        whole image, unless that was the box)."""
        h, w = sorting.shape[:2]
        if search_box is None or tuple(search_box) == (0, 0, w, h):
            return []
        return [(0, 0, w, h)]

    def _locate_place(
        self, prepared: PreparedTarget, sorting: np.ndarray, box: Box, scale_hint: float | None
    ) -> LocateResult:
        """Backend hook: locate in a place the coarse search proposed (default: as in the search box)."""
        return self._locate_in(prepared, sorting, box, scale_hint)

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
        if x1 - x0 < self.min_search_side_px or y1 - y0 < self.min_search_side_px:
            return self._miss("empty_search_region", 0, 0, (0, 0), {"total": elapsed_ms(t0)})
        crop = sorting[y0:y1, x0:x1]
        timings: dict[str, float] = {}
        ms = self._match(prepared, crop, timings, scale_hint)
        return MatchStage((x0, y0, x1, y1), ms, timings, elapsed_ms(t0), scale_hint)

    def fit_stage(self, prepared: PreparedTarget, sorting: np.ndarray, stage: MatchStage) -> LocateResult:
        """Robust fit, refinement, verification and the outline, with this locator's geometry settings; when
        that finds no verified target, the second opinion's result on the same search region if it finds one."""
        result = fit_matches(
            prepared,
            sorting,
            stage,
            self.settings.geometry,
            sample=self._fit_sample(stage.matches),
            guided=self._guided_settings(),
            refine=self._refine_settings(),
        )
        if result.found or self.second_opinion is None:
            return result
        t0 = time.perf_counter()
        if prepared.second is None:  # not prepared ahead: now, for this target only
            prepared.second = self.second_opinion.prepare(
                prepared.image, prepared.polygon, scale_hint=prepared.scale_hint
            )
        # In this region only: the search elsewhere is the primary's, and asks the second opinion in each place.
        other = self.second_opinion.locate_prepared(prepared.second, sorting, stage.box, stage.scale_hint)
        spent = elapsed_ms(t0)
        # The time is the sum: the second opinion runs only after the primary matching has failed.
        timings = {**result.timings_ms, "second_opinion": spent, "total": result.timings_ms.get("total", 0.0) + spent}
        # A target it sees partly hidden (occluded) says more than the primary's lack of evidence: its reason stands.
        if other.found or (other.reason == OCCLUDED and result.reason != OCCLUDED):
            return replace(other, timings_ms=timings, second_opinion=True)
        return replace(result, timings_ms=timings)

    def _second_opinion_ahead(self) -> bool:
        """Backend hook: prepare the second opinion with the target (default) or only when it is asked."""
        return True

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


def _no_wait() -> None:
    return None
