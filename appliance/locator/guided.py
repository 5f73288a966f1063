"""Guided matching: after a verified fit, the keypoint pairs that the homography and the descriptors agree on.

The matcher leaves some true correspondences unmatched (its dustbin takes a keypoint whose descriptor the
light or the blur has changed) or pairs them wrongly. Once a homography is verified, each recognition keypoint
in no inlier has a predicted place in the sorting image; a sorting keypoint there, in no inlier, whose
descriptor is the mutual best among the candidates within the radius, is the same point of the rock (Hartley
& Zisserman's guided matching; COLMAP's ``guided_matching``). Run after the verification, never before: matches found
because the fit predicts them cannot be evidence for the fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from appliance.locator.geometry import project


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
