"""The seed's matching metrics (Eqs. 10-11), its P-R curve (Fig. 16) and grasp localization, as pure functions.

Definitions (each pair has a true homography H, recognition px -> sorting px, exact for points on the target):

- A match (src, dst) is correct (a true positive) when ||H(src) - dst|| <= 3 px; otherwise a false positive.
- Precision (Eq. 10) = TP / (TP + FP) over the method's final matches: the inliers of its verified homography.
  A pair where the method outputs no target has no final matches and counts P = 0 (a failure is no correct
  output; it does not drop out of the mean). "P_put" is the same ratio over all putative matches (before the
  robust fit), over pairs that have any.
- Recall (Eq. 11) = TP / N_P. The seed's N_P, "the total number of matching points", is read as the number of
  ground-truth correspondences available to that method: the most one-to-one pairs of its recognition
  keypoints on the target (inside the outline) and its sorting keypoints (in the search box) in which the
  true projection of the one lies within 3 px of the other (a maximum bipartite matching). TP here counts
  correct final matches whose src is on the target; matchers' output is one-to-one, so R <= 1 up to
  sub-pixel refinement moving a match across the 3 px line.
- Table values are means over pairs (the seed "takes the average value").
- P-R curve: the confidence threshold swept over the putative matches, pooled over the pairs of a set:
  P(t) = sum TP(score >= t) / sum kept(t), R(t) = sum TP_on_target(score >= t) / sum N_P. AP is the area under
  that step curve (up to the highest recall reached).
- Localization: the result outline is mapped to the belt and its minimum-area rectangle compared with the
  truth: success when the centre is within 5 mm and the long-side angle within 2 deg (modulo 180 deg).
  Centre errors are reported over the pairs where the method output a target.
- Wrong: found, but not localized (the centre more than 5 mm or the angle more than 2 deg off): a grasp sent to
  the wrong place. found = localized + wrong, pair by pair.
- Absent-target pairs (the target is not in the sorting image): the only right answer is not found; a found
  one is a false find. Found, localized, wrong, P, R, P_put, the P-R curve and the errors are over the pairs
  that hold their target; false finds over the absent-target ones; times over every pair.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from appliance.base.homography import project_points as project
from appliance.locator import LocateResult
from calibration.belt_geometry import BeltGeometry, GraspPose

MATCH_THRESHOLD_PX = 3.0
CENTRE_THRESHOLD_MM = 5.0
ANGLE_THRESHOLD_DEG = 2.0

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def reprojection_errors(h: npt.ArrayLike, src: npt.ArrayLike, dst: npt.ArrayLike) -> FloatArray:
    """||H(src) - dst|| per match, px."""
    s = np.asarray(src, dtype=np.float64).reshape(-1, 2)
    d = np.asarray(dst, dtype=np.float64).reshape(-1, 2)
    if len(s) != len(d):
        raise ValueError(f"src and dst differ in length: {len(s)} vs {len(d)}")
    if not len(s):
        return np.zeros(0)
    return np.asarray(np.linalg.norm(project(h, s) - d, axis=1), dtype=np.float64)


def correct_matches(
    h: npt.ArrayLike, src: npt.ArrayLike, dst: npt.ArrayLike, threshold_px: float = MATCH_THRESHOLD_PX
) -> BoolArray:
    """True per match whose destination lies within threshold_px of the true projection of its source."""
    return np.asarray(reprojection_errors(h, src, dst) <= threshold_px, dtype=bool)


def inside_polygon(points: npt.ArrayLike, polygon: npt.ArrayLike) -> BoolArray:
    """Even-odd rule, vectorised; points on an edge may fall either way (sub-pixel, irrelevant here)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    poly = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    x, y = p[:, 0:1], p[:, 1:2]
    x0, y0 = poly[:, 0][None, :], poly[:, 1][None, :]
    x1, y1 = np.roll(poly[:, 0], -1)[None, :], np.roll(poly[:, 1], -1)[None, :]
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    hits = crosses & (x < x_at)
    return np.asarray(hits.sum(axis=1) % 2 == 1, dtype=bool)


def available_correspondences(
    h: npt.ArrayLike,
    keypoints_src: npt.ArrayLike,
    keypoints_dst: npt.ArrayLike,
    outline_src: npt.ArrayLike,
    threshold_px: float = MATCH_THRESHOLD_PX,
) -> int:
    """N_P: the most one-to-one correct matches the keypoints allow: a maximum matching between the
    recognition keypoints inside the outline and the sorting keypoints, pairing two only where the true
    projection of the one lies within threshold of the other.

    One-to-one because every matcher's output is (a sorting keypoint is matched at most once): counting
    each recognition keypoint with a partner would let two of them claim one sorting keypoint, so a
    perfect matcher would score below 100 % (by 11 % of N_P on GD-ST, where a scale change crowds the
    projected keypoints, and 0-1 % elsewhere)."""
    src = np.asarray(keypoints_src, dtype=np.float64).reshape(-1, 2)
    dst = np.asarray(keypoints_dst, dtype=np.float64).reshape(-1, 2)
    on = src[inside_polygon(src, outline_src)]
    if not len(on) or not len(dst):
        return 0
    return maximum_matching(_partners(project(h, on), dst, threshold_px))


def _partners(points: FloatArray, candidates: FloatArray, threshold_px: float, chunk: int = 2048) -> list[list[int]]:
    """For each point, the indices of the candidates within threshold_px, nearest first."""
    out: list[list[int]] = []
    for i in range(0, len(points), chunk):
        d = points[i : i + chunk, None, :] - candidates[None, :, :]
        dist = np.sqrt((d * d).sum(axis=2))
        for row in dist:
            near = np.flatnonzero(row <= threshold_px)
            out.append(near[np.argsort(row[near], kind="stable")].tolist())
    return out


def maximum_matching(partners: Sequence[Sequence[int]]) -> int:
    """Size of a maximum matching of a bipartite graph given as each left node's right neighbours (Kuhn's
    augmenting paths, iterative: keypoint graphs are sparse, a few partners each)."""
    owner: dict[int, int] = {}  # right node -> the left node it is matched to
    size = 0
    for root, first in enumerate(partners):
        if not first:
            continue
        seen: set[int] = set()
        stack, iters = [root], [iter(first)]
        via: list[int] = []  # via[k]: the right node that leads from stack[k] to stack[k + 1]
        while stack:
            for v in iters[-1]:
                if v in seen:
                    continue
                seen.add(v)
                w = owner.get(v)
                if w is None:  # a free right node: flip the path's pairs, one more in the matching
                    owner[v] = stack[-1]
                    for k in range(len(via) - 1, -1, -1):
                        owner[via[k]] = stack[k]
                    size += 1
                    stack = []
                else:  # taken: try to move its owner to another partner
                    stack.append(w)
                    iters.append(iter(partners[w]))
                    via.append(v)
                break
            else:  # no way on from this node
                stack.pop()
                iters.pop()
                if via:
                    via.pop()
    return size


def angle_difference_deg(a: float, b: float) -> float:
    """Difference of two rectangle directions, modulo 180 deg, in [0, 90]."""
    return abs((a - b + 90.0) % 180.0 - 90.0)


def localization_errors(estimate: GraspPose, truth: GraspPose) -> tuple[float, float]:
    """(centre error mm, angle error deg)."""
    return (
        math.hypot(estimate.x_mm - truth.x_mm, estimate.y_mm - truth.y_mm),
        angle_difference_deg(estimate.angle_deg, truth.angle_deg),
    )


def localized(
    centre_error_mm: float | None,
    angle_error_deg: float | None,
    centre_mm: float = CENTRE_THRESHOLD_MM,
    angle_deg: float = ANGLE_THRESHOLD_DEG,
) -> bool:
    if centre_error_mm is None or angle_error_deg is None:
        return False
    return centre_error_mm <= centre_mm and angle_error_deg <= angle_deg


def percentile(values: Sequence[float] | npt.ArrayLike, q: float) -> float | None:
    """The q-th percentile (linear interpolation between order statistics), None for no values."""
    arr = np.asarray(values, dtype=np.float64).ravel()
    if not arr.size:
        return None
    return float(np.percentile(arr, q))


# --------------------------------------------------------------------------------------------------
# One pair
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PairMetrics:
    found: bool
    reason: str | None
    matches: int  # putative
    final: int  # final matches (inliers of a found target; 0 otherwise)
    tp: int  # correct final matches
    tp_on_target: int  # ... whose source lies on the target (the recall numerator)
    tp_putative: int
    n_p: int | None  # available correspondences (None: the backend reports no keypoints)
    centre_error_mm: float | None
    angle_error_deg: float | None
    time_ms: float
    absent: bool = False  # the target is not in the sorting image: found is a false find

    @property
    def precision(self) -> float:
        return self.tp / self.final if self.final else 0.0

    @property
    def recall(self) -> float | None:
        if self.n_p is None or self.n_p == 0:
            return None
        return self.tp_on_target / self.n_p

    @property
    def precision_putative(self) -> float | None:
        return self.tp_putative / self.matches if self.matches else None

    @property
    def success(self) -> bool:
        return self.found and not self.absent and localized(self.centre_error_mm, self.angle_error_deg)

    @property
    def wrong(self) -> bool:
        """Found, with the target there, but off by more than the grasp tolerance."""
        return self.found and not self.absent and not localized(self.centre_error_mm, self.angle_error_deg)

    @property
    def false_find(self) -> bool:
        """Found where the target is absent."""
        return self.found and self.absent


@dataclass(frozen=True)
class ScoredMatches:
    """Putative matches of one pair for the P-R curve: confidence, correct, correct with source on target."""

    scores: npt.NDArray[np.float32]
    correct: BoolArray
    correct_on_target: BoolArray
    n_p: int


def score_pair(
    result: LocateResult,
    homography: npt.ArrayLike,
    outline_src: npt.ArrayLike,
    truth: GraspPose,
    geometry: BeltGeometry,
    threshold_px: float = MATCH_THRESHOLD_PX,
    absent: bool = False,
) -> tuple[PairMetrics, ScoredMatches]:
    """Metrics of one locator result against the pair's ground truth.

    absent: the target is not in the sorting image (homography, outline and truth say where it would have
    been): no match is correct and nothing is available (N_P = 0)."""
    empty = np.zeros((0, 2))
    src = empty if result.src is None else np.asarray(result.src, dtype=np.float64).reshape(-1, 2)
    dst = empty if result.dst is None else np.asarray(result.dst, dtype=np.float64).reshape(-1, 2)
    correct = correct_matches(homography, src, dst, threshold_px)
    if absent:
        correct[:] = False
    on_target = inside_polygon(src, outline_src) if len(src) else np.zeros(0, dtype=bool)
    # Guided matches (the last result.guided) are final matches, not putative ones: P_put and the P-R curve,
    # which sweep the matcher's confidence, leave them out.
    n_put = len(src) - max(0, min(result.guided, len(src)))
    final = np.zeros(len(src), dtype=bool)
    if result.found and result.inlier_mask is not None and len(result.inlier_mask) == len(src):
        final = np.asarray(result.inlier_mask, dtype=bool).ravel()
    n_p: int | None = None
    if absent:
        n_p = 0
    elif result.all_src is not None and result.all_dst is not None:
        n_p = available_correspondences(homography, result.all_src, result.all_dst, outline_src, threshold_px)
    centre_err: float | None = None
    angle_err: float | None = None
    if result.found and result.polygon is not None:
        centre_err, angle_err = localization_errors(geometry.grasp_from_polygon(result.polygon, result.axis), truth)
    metrics = PairMetrics(
        found=result.found,
        reason=result.reason,
        matches=n_put,
        final=int(final.sum()),
        tp=int((correct & final).sum()),
        tp_on_target=int((correct & final & on_target).sum()),
        tp_putative=int(correct[:n_put].sum()),
        n_p=n_p,
        centre_error_mm=centre_err,
        angle_error_deg=angle_err,
        time_ms=float(result.timings_ms.get("total", math.nan)),
        absent=absent,
    )
    scores = (
        np.zeros(len(src), dtype=np.float32)
        if result.scores is None or len(result.scores) != len(src)
        else np.asarray(result.scores, dtype=np.float32).ravel()
    )
    return metrics, ScoredMatches(scores[:n_put], correct[:n_put], (correct & on_target)[:n_put], n_p or 0)


# --------------------------------------------------------------------------------------------------
# Sets of pairs
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PRCurve:
    recall: tuple[float, ...]
    precision: tuple[float, ...]
    thresholds: tuple[float, ...]
    ap: float | None  # area under the step curve; None without any available correspondence


def pr_curve(pairs: Sequence[ScoredMatches], max_points: int | None = None) -> PRCurve:
    """Sweep the confidence threshold from the highest score down, pooling the pairs (one point per distinct score)."""
    n_p = sum(p.n_p for p in pairs)
    if not pairs or not any(len(p.scores) for p in pairs):
        return PRCurve((), (), (), 0.0 if n_p else None)
    scores = np.concatenate([p.scores for p in pairs]).astype(np.float64)
    correct = np.concatenate([p.correct for p in pairs])
    on_target = np.concatenate([p.correct_on_target for p in pairs])
    order = np.argsort(-scores, kind="stable")
    s, c, t = scores[order], correct[order], on_target[order]
    kept = np.arange(1, len(s) + 1)
    tp = np.cumsum(c)
    tpt = np.cumsum(t)
    last = np.r_[s[1:] != s[:-1], True]  # ties enter together: the last row of each run of equal scores
    precision = tp[last] / kept[last]
    recall = tpt[last] / n_p if n_p else np.zeros(int(last.sum()))
    thresholds = s[last]
    ap = float(np.sum(np.diff(np.r_[0.0, recall]) * precision)) if n_p else None
    if max_points is not None and len(recall) > max_points:
        keep = np.unique(np.round(np.linspace(0, len(recall) - 1, max_points)).astype(int))
        recall, precision, thresholds = recall[keep], precision[keep], thresholds[keep]
    return PRCurve(
        tuple(float(v) for v in recall), tuple(float(v) for v in precision), tuple(float(v) for v in thresholds), ap
    )


@dataclass(frozen=True)
class Summary:
    pairs: int
    precision: float | None  # mean over pairs (no output: 0)
    recall: float | None  # mean over pairs with N_P > 0
    precision_putative: float | None  # mean over pairs with putative matches
    found_rate: float | None
    success_rate: float | None
    centre_median_mm: float | None  # over pairs with an output
    centre_p95_mm: float | None
    angle_median_deg: float | None
    time_mean_ms: float | None
    time_p50_ms: float | None
    time_p95_ms: float | None
    time_p99_ms: float | None
    ap: float | None = None
    wrong_rate: float | None = None  # found but off, over the pairs that hold their target
    false_find_rate: float | None = None  # found, over the absent-target pairs (None: there are none)
    absent_pairs: int = 0


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if values else None


def summarise(metrics: Sequence[PairMetrics], curve: PRCurve | None = None) -> Summary:
    """Means and rates over a set of pairs; curve: its P-R curve (over the pairs that hold their target)."""
    present = [m for m in metrics if not m.absent]
    absent = [m for m in metrics if m.absent]
    recalls = [r for r in (m.recall for m in present) if r is not None]
    putative = [p for p in (m.precision_putative for m in present) if p is not None]
    centre = [m.centre_error_mm for m in present if m.centre_error_mm is not None]
    angle = [m.angle_error_deg for m in present if m.angle_error_deg is not None]
    times = [m.time_ms for m in metrics if not math.isnan(m.time_ms)]
    n = len(present)
    return Summary(
        pairs=len(metrics),
        precision=_mean([m.precision for m in present]),
        recall=_mean(recalls),
        precision_putative=_mean(putative),
        found_rate=sum(m.found for m in present) / n if n else None,
        success_rate=sum(m.success for m in present) / n if n else None,
        centre_median_mm=percentile(centre, 50),
        centre_p95_mm=percentile(centre, 95),
        angle_median_deg=percentile(angle, 50),
        time_mean_ms=_mean(times),
        time_p50_ms=percentile(times, 50),
        time_p95_ms=percentile(times, 95),
        time_p99_ms=percentile(times, 99),
        ap=None if curve is None else curve.ap,
        wrong_rate=sum(m.wrong for m in present) / n if n else None,
        false_find_rate=sum(m.false_find for m in absent) / len(absent) if absent else None,
        absent_pairs=len(absent),
    )
