"""Classical locator: ORB or AKAZE (binary) or SIFT (float) features, Lowe's ratio test, matches sorted by ratio.

The baseline the learned IMSSP backend is measured against, and a fallback that needs no models.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from appliance.locator.base import Locator
from appliance.locator.geometry import unscale_points
from appliance.locator.settings import LocatorSettings
from appliance.locator.types import MatchSet, PreparedTarget


@dataclass(frozen=True)
class ClassicalFeatures:
    """The recognition target's keypoints and descriptors, detected once when the target arrives."""

    keypoints: list[cv2.KeyPoint]
    descriptors: np.ndarray | None


class ClassicalLocator(Locator):
    backend_name = "classical"

    def __init__(self, settings: LocatorSettings) -> None:
        super().__init__(settings)
        # One detector and matcher per thread: the service locates on several workers at once, and OpenCV does
        # not promise that one Feature2D object may be used from two threads together.
        self._local = threading.local()

    def _tools(self) -> tuple[cv2.Feature2D, cv2.DescriptorMatcher]:
        """This thread's detector and matcher (made on its first use)."""
        tools: tuple[cv2.Feature2D, cv2.DescriptorMatcher] | None = getattr(self._local, "tools", None)
        if tools is None:
            cs = self.settings.classical
            if cs.detector == "akaze":
                tools = cv2.xfeatures2d.AKAZE.create(threshold=cs.akaze_threshold), cv2.BFMatcher(cv2.NORM_HAMMING)
            elif cs.detector == "sift":
                tools = cv2.SIFT.create(nfeatures=cs.max_features), cv2.BFMatcher(cv2.NORM_L2)
            else:
                orb = cv2.ORB.create(nfeatures=cs.max_features, fastThreshold=cs.fast_threshold)
                tools = orb, cv2.BFMatcher(cv2.NORM_HAMMING)
            self._local.tools = tools
        return tools

    def _features(self, image: np.ndarray, mask: np.ndarray | None) -> tuple[list[cv2.KeyPoint], np.ndarray | None]:
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        kps, desc = self._tools()[0].detectAndCompute(gray, mask)
        budget = self.settings.classical.max_features
        if desc is not None and len(kps) > budget:
            order = np.argsort([-k.response for k in kps])[:budget]
            kps = [kps[i] for i in order]
            desc = desc[order]
        return list(kps), desc

    def _prepare_features(self, prepared: PreparedTarget, yield_to: Callable[[], None]) -> ClassicalFeatures:
        # The recognition image is known before the rock reaches the camera: detect there, not at sorting time.
        return ClassicalFeatures(*self._features(prepared.image, prepared.mask))

    def _match(
        self, prepared: PreparedTarget, sorting_crop: np.ndarray, timings: dict[str, float], scale_hint: float | None
    ) -> MatchSet:
        # Classical detectors are multi-scale themselves: the scale hint only saves pixels.
        t0 = time.perf_counter()
        rec: ClassicalFeatures = prepared.features
        kp1, d1 = rec.keypoints, rec.descriptors
        crop, f = sorting_crop, np.ones(2)
        if self.settings.classical.rescale and scale_hint is not None and scale_hint > 1.02:
            ch, cw = sorting_crop.shape[:2]
            size = (max(16, round(cw / scale_hint)), max(16, round(ch / scale_hint)))
            crop = cv2.resize(sorting_crop, size, interpolation=cv2.INTER_AREA)
            f = np.array([crop.shape[1] / cw, crop.shape[0] / ch])
        kp2, d2 = self._features(crop, None)
        t1 = time.perf_counter()
        timings["features"] = (t1 - t0) * 1000.0
        empty = np.zeros((0, 2), np.float64)
        if d1 is None or d2 is None or len(kp1) < 2 or len(kp2) < 2:
            timings["match"] = 0.0
            return MatchSet(empty, empty, np.zeros(0), len(kp1), len(kp2))
        pairs = self._tools()[1].knnMatch(d1, d2, k=2)
        ratio = self.settings.classical.ratio
        good = [(p[0].queryIdx, p[0].trainIdx, p[0].distance / max(p[1].distance, 1e-6)) for p in pairs if len(p) == 2]
        good = [g for g in good if g[2] < ratio]
        good.sort(key=lambda g: g[2])  # best first: PROSAC samples from the top
        timings["match"] = (time.perf_counter() - t1) * 1000.0
        all1 = np.array([k.pt for k in kp1], np.float64).reshape(-1, 2)
        all2 = unscale_points(np.array([k.pt for k in kp2], np.float64), f[0], f[1])  # back to crop pixels
        if not good:
            return MatchSet(empty, empty, np.zeros(0), len(kp1), len(kp2), all1, all2)
        src = np.array([kp1[q].pt for q, _, _ in good], np.float64)
        dst = all2[[t for _, t, _ in good]]
        scores = np.array([1.0 - r for _, _, r in good])
        return MatchSet(src, dst, scores, len(kp1), len(kp2), all1, all2)
