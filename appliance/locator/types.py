"""What the locators take and give: matched points, the prepared target, the match stage and the result."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from calibration.belt_geometry import GraspPose, rect_pose

OCCLUDED = "occluded"  # the refusal of a target too little of which is visible to trust its grasp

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
    second_opinion: bool = False  # the result is the second opinion's (the primary found nothing, or it saw occluded)
    elsewhere: bool = False  # found outside the search box, at a place the global search proposed
    appearance: float | None = None  # geometry.appearance_agreement under the fit; None: not measured
    visible: float | None = None  # the fraction of its cells that agree where the whole does not (geometry.Appearance)
    # The recognition rectangle's long side carried by the homography (2 sorting px: centre, a point along it): the
    # direction the grasp rectangle follows where two rectangles are nearly as small (belt_geometry.RECT_AREA_TIE).
    axis: np.ndarray | None = None

    @property
    def detail(self) -> str:
        """What a refusal's text says beyond its reason (the service's failed/<id>.reason): how much of an
        occluded target's outline is visible."""
        if self.reason == OCCLUDED and self.visible is not None:
            return f"{100 * self.visible:.0f} % of its outline visible"
        return ""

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
            "elsewhere": self.elsewhere,
            "appearance": None if self.appearance is None else round(self.appearance, 3),
            "visible": None if self.visible is None else round(self.visible, 3),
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
        self.grey32 = to_grey32(self.image)


def recognition_axis(polygon: np.ndarray) -> np.ndarray:
    """The long side of the recognition outline's minimum-area rectangle: its centre and the middle of its
    short side (recognition px), the two points ``LocateResult.axis`` carries into the sorting image."""
    r = rect_pose(polygon)
    half = np.array([np.cos(np.radians(r.angle_deg)), np.sin(np.radians(r.angle_deg))]) * r.length_mm / 2.0
    c = np.array([r.x_mm, r.y_mm])
    return np.stack([c, c + half])


def to_grey32(image: np.ndarray) -> np.ndarray:
    """``image`` as one float32 grey channel (what the sub-pixel refinement and the appearance check compare)."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    return np.ascontiguousarray(grey, np.float32)
