"""Guided matching: after a verified fit, the keypoint pairs that the homography and the descriptors agree on.

The matcher leaves some true correspondences unmatched (its dustbin takes a keypoint whose descriptor the
light or the blur has changed) or pairs them wrongly. Once a homography is verified, each recognition keypoint
in no inlier has a predicted place in the sorting image; a sorting keypoint there, in no inlier, whose
descriptor is the mutual best among the candidates within the radius, is the same point of the rock (Hartley
& Zisserman's guided matching; COLMAP's ``guided_matching``). Run after the verification, never before: matches found
because the fit predicts them cannot be evidence for the fit.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from appliance.locator.geometry import HomographyFit, project, sample_mask
from appliance.locator.settings import GuidedMatchSettings
from appliance.locator.types import MatchSet


@dataclass(frozen=True)
class GuidedPairs:
    """Keypoint index pairs found by guided matching and their descriptor similarities, best first."""

    src_index: np.ndarray  # (K,) into the recognition keypoints
    dst_index: np.ndarray  # (K,) into the sorting keypoints
    similarity: np.ndarray  # (K,) cosine similarity of the two descriptors

    def __len__(self) -> int:
        return len(self.src_index)


def _empty() -> GuidedPairs:
    return GuidedPairs(np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0, np.float32))


def guided_pairs(
    homography: np.ndarray,
    src_points: np.ndarray,
    dst_points: np.ndarray,
    src_descriptors: np.ndarray,
    dst_descriptors: np.ndarray,
    src_used: np.ndarray,
    dst_used: np.ndarray,
    radius_px: float,
    min_similarity: float,
) -> GuidedPairs:
    """Pairs (i, j) of unused recognition keypoint i and unused sorting keypoint j where ``homography`` takes
    ``src_points[i]`` within ``radius_px`` of ``dst_points[j]`` and, among those candidates, j is i's most
    similar descriptor and i is j's (mutual), at least ``min_similarity``. Descriptors are L2-normalised rows;
    ``*_used`` are bool masks of the keypoints that may not be paired again (the locator's: the fit's inliers')."""
    if len(src_points) != len(src_descriptors) or len(dst_points) != len(dst_descriptors):
        raise ValueError(
            f"keypoints and descriptors differ in number: {len(src_points)}/{len(src_descriptors)} recognition, "
            f"{len(dst_points)}/{len(dst_descriptors)} sorting"
        )
    free_src = np.flatnonzero(~np.asarray(src_used, bool))
    free_dst = np.flatnonzero(~np.asarray(dst_used, bool))
    if radius_px <= 0 or not len(free_src) or not len(free_dst):
        return _empty()
    predicted = project(homography, src_points[free_src])
    ok = np.all(np.isfinite(predicted), axis=1)
    free_src, predicted = free_src[ok], predicted[ok]
    rows, cols = _within(predicted, np.asarray(dst_points, np.float64)[free_dst], radius_px)
    if not len(rows):
        return _empty()
    sim = np.einsum("ij,ij->i", src_descriptors[free_src[rows]], dst_descriptors[free_dst[cols]])
    # Mutual best among the candidate pairs: each pair's similarity against the best of its row and column.
    row_best = np.full(len(free_src), -np.inf)
    col_best = np.full(len(free_dst), -np.inf)
    np.maximum.at(row_best, rows, sim)
    np.maximum.at(col_best, cols, sim)
    keep = (sim >= row_best[rows]) & (sim >= col_best[cols]) & (sim >= min_similarity)
    rows, cols, sim = rows[keep], cols[keep], sim[keep]
    # Ties (equal similarities) would pair one keypoint twice: the first of each stays.
    _, first_row = np.unique(rows, return_index=True)
    rows, cols, sim = rows[first_row], cols[first_row], sim[first_row]
    _, first_col = np.unique(cols, return_index=True)
    rows, cols, sim = rows[first_col], cols[first_col], sim[first_col].astype(np.float32)
    order = np.argsort(-sim, kind="stable")
    return GuidedPairs(free_src[rows[order]], free_dst[cols[order]], sim[order])


def _within(points: np.ndarray, candidates: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (point, candidate) closer than ``radius``: the candidates hashed into cells of the radius's
    size, each point looked up in its own and the 8 neighbouring cells (a few candidates each, instead of
    every point against every candidate)."""
    cells = np.floor(candidates / radius).astype(np.int64)
    base = cells[:, 1].min() - 1
    span = int(cells[:, 1].max() - base) + 2
    key = cells[:, 0] * span + (cells[:, 1] - base)  # column-major cells: a column's 3 neighbours are adjacent
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    pc = np.floor(points / radius).astype(np.int64)
    y = np.clip(pc[:, 1] - base, 1, span - 2)  # outside the candidates' rows: the clip finds none farther
    index = np.arange(len(points))
    rows_out, cols_out = [], []
    for dx in (-1, 0, 1):
        column = (pc[:, 0] + dx) * span
        lo = np.searchsorted(sorted_key, column + y - 1, "left")
        hi = np.searchsorted(sorted_key, column + y + 1, "right")
        count = hi - lo
        total = int(count.sum())
        if not total:
            continue
        start = np.repeat(lo - (np.cumsum(count) - count), count) + np.arange(total)
        rows_out.append(np.repeat(index, count))
        cols_out.append(order[start])
    if not rows_out:
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    rows, cols = np.concatenate(rows_out), np.concatenate(cols_out)
    d = points[rows] - candidates[cols]
    near = (d * d).sum(axis=1) < radius * radius
    return rows[near], cols[near]


@dataclass(frozen=True)
class WithGuided:
    """The matches with a verified fit's guided matches appended, as the fit's later steps take them."""

    src: np.ndarray  # recognition px
    dst: np.ndarray  # sorting px
    scores: np.ndarray  # the matcher's confidences, then the guided matches' descriptor similarities
    sample: np.ndarray  # the fit's sample: the guided matches neither sample nor vote (weak_match_threshold_px)
    fit: HomographyFit  # with the guided matches as inliers
    pairs: np.ndarray  # (N + K, 2) each match's recognition and sorting keypoint index
    count: int  # K


def add_guided(
    ms: MatchSet,
    all_dst: np.ndarray | None,
    dst: np.ndarray,
    sample: np.ndarray | None,
    fit: HomographyFit,
    guided: GuidedMatchSettings,
) -> WithGuided | None:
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
    return WithGuided(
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


def one_to_one(fit: HomographyFit, pairs: np.ndarray) -> HomographyFit:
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
