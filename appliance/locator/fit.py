"""From a backend's matches to a verified target: the part of locating that every backend shares.

The robust homography and its checks (``geometry``), guided matching after a verified fit (``guided``), the
sub-pixel refinement and refit, the appearance check, and the outline and grasp rectangle in the sorting image.
"""

from __future__ import annotations

import time

import numpy as np

from appliance.locator.geometry import (
    Appearance,
    HomographyFit,
    appearance,
    fit_homography,
    project,
    refine_matches_ncc,
    refit_homography,
)
from appliance.locator.guided import WithGuided, add_guided, one_to_one
from appliance.locator.settings import GeometrySettings, GuidedMatchSettings, MatchRefineSettings
from appliance.locator.types import OCCLUDED, Box, LocateResult, MatchStage, PreparedTarget, to_grey32
from calibration.belt_geometry import direction_deg, rect_pose


def fit_matches(
    prepared: PreparedTarget,
    sorting: np.ndarray,
    stage: MatchStage,
    geometry: GeometrySettings,
    sample: np.ndarray | None = None,
    guided: GuidedMatchSettings | None = None,
    refine: MatchRefineSettings | None = None,
) -> LocateResult:
    """Robust fit of ``stage``'s matches, guided matches and refinement (None: not run), verification and the
    outline. ``sample``: the matches the robust fit draws from and counts (None: all)."""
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
    fit = fit_homography(src, dst, geometry, polygon, sample)
    timings["geometry"] = elapsed_ms(t1)
    with_guided: WithGuided | None = None
    if guided is not None and guided.enabled and fit.reason is None and fit.homography is not None:
        tg = time.perf_counter()
        with_guided = add_guided(ms, all_dst, dst, sample, fit, guided)
        if with_guided is not None:
            src, dst, scores, sample, fit = (
                with_guided.src,
                with_guided.dst,
                with_guided.scores,
                with_guided.sample,
                with_guided.fit,
            )
        timings["guided"] = elapsed_ms(tg)
    if refine is not None and refine.enabled and fit.reason is None and fit.homography is not None:
        t2 = time.perf_counter()
        # The result keeps the matcher's keypoint pairs (what the benchmark's P/R are defined on); only the
        # fit, hence the outline and the grasp pose, comes from the refined coordinates.
        _, _, fit = refine_fit(
            prepared, sorting, (x0, y0, x1, y1), src, dst, fit, refine, geometry, sample, putative=len(ms.src)
        )
        timings["refine"] = elapsed_ms(t2)
    if with_guided is not None:
        fit = one_to_one(fit, with_guided.pairs)
    looks: Appearance | None = None
    if fit.reason is None and fit.homography is not None and geometry.min_appearance > 0:
        t3 = time.perf_counter()
        looks = appearance(prepared.grey32, polygon, sorting, fit.homography, geometry.min_appearance)
        timings["appearance"] = elapsed_ms(t3)
    timings["total"] = stage.ms + elapsed_ms(t1)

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
            appearance=None if looks is None else looks.score,
            visible=None if looks is None else looks.visible,
        )

    if fit.reason is not None or fit.homography is None:
        return result(False, fit.reason, None)
    outline = project(fit.homography, polygon)
    centre = outline.mean(axis=0)
    if not (0 <= centre[0] < w and 0 <= centre[1] < h):
        return result(False, "outside_view", outline)
    refused = None if looks is None else appearance_verdict(looks, geometry)
    if refused is not None:
        return result(False, refused, outline)
    return result(True, None, outline)


# Fewer agreeing cells than this are no evidence that any part of the target is there: on another rock, up to 2 of
# 50 cells agree by chance.
VISIBLE_MIN_CELLS = 4
# This many cells that do not agree but find their texture a few pixels off show a transform right on one part of the
# target only (one such cell turns up by chance on an occluded rock now and then, two do not).
MISPLACED_MIN_CELLS = 2
# Below this visible fraction the agreeing cells are too few to tell a buried target from another rock (the least
# geometry.min_visible_fraction).
OCCLUDED_MIN_VISIBLE = 0.1


def appearance_verdict(looks: Appearance, geometry: GeometrySettings) -> str | None:
    """The appearance check's refusal (None: the fit passes it). The target passes when its outline as a whole
    looks like it; otherwise when the part of it that is visible does: at least ``min_visible_fraction`` of the
    outline's cells agree, each on its own (another rock lying on the rest), and the rest is not the target's own
    texture a few pixels off (a transform right on one part of it only). Less of it visible, but enough to show that
    it is there, is refused as ``occluded`` (a grasp carried from so small a part is not to be trusted); nothing
    visible, or a part misplaced, as ``appearance``."""
    if looks.score is None or looks.score >= geometry.min_appearance:
        return None
    visible = looks.visible or 0.0
    if looks.agreeing < VISIBLE_MIN_CELLS or visible < OCCLUDED_MIN_VISIBLE or looks.misplaced >= MISPLACED_MIN_CELLS:
        return "appearance"
    if visible >= geometry.min_visible_fraction:
        return None
    return OCCLUDED


def refine_fit(
    prepared: PreparedTarget,
    sorting: np.ndarray,
    box: Box,
    src: np.ndarray,
    dst: np.ndarray,
    fit: HomographyFit,
    refine: MatchRefineSettings,
    geometry: GeometrySettings,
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
    which = fit.inlier_mask
    if refine.max_matches and int(which.sum()) > refine.max_matches:
        which = np.zeros_like(which)
        which[np.flatnonzero(fit.inlier_mask)[: refine.max_matches]] = True
    got = refine_matches_ncc(
        prepared.grey32,
        to_grey32(region),
        shift @ fit.homography,
        src,
        dst - offset,
        which,
        refine.patch_px,
        refine.search_px,
        refine.min_ncc,
    )
    src2, dst2 = got.src, got.dst + offset
    again = refit_homography(
        src2,
        dst2,
        which,
        geometry,
        prepared.polygon,
        select=(src, dst),
        model=fit.model,
        sample=sample,
        putative=putative,
    )
    if again is None or again.reason is not None:
        return src, dst, fit
    return src2, dst2, again


def elapsed_ms(t0: float) -> float:
    """Milliseconds since ``t0`` (a ``time.perf_counter()`` reading)."""
    return (time.perf_counter() - t0) * 1000.0
