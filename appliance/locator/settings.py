"""Settings of the locator backends and of the verification they share (geometry, refinement, guided matching)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from appliance.base.settings import setting
from appliance.enhance import MsrcrSettings
from appliance.models.runtime import OnnxSettings, SpsgOnnxSettings


@dataclass(frozen=True)
class ClassicalLocatorSettings:
    # OpenCV 5 moved AKAZE to contrib's xfeatures2d (hence the contrib build in the dependencies).
    detector: Literal["orb", "akaze", "sift"] = setting("orb", doc="Keypoint detector/descriptor: orb, akaze or sift")
    max_features: int = setting(3000, doc="Keypoint budget per image", min=16)
    rescale: bool = setting(
        True,
        doc="Shrink the sorting crop to the recognition image's scale when the calibrations say it is finer "
        "(never enlarged): the detectors are multi-scale, and a crop of a quarter the pixels is detected about "
        "three times faster",
    )
    ratio: float = setting(0.85, doc="Lowe ratio test threshold", min=0.1, max=1.0)
    fast_threshold: int = setting(10, doc="ORB: FAST corner threshold (lower finds more corners)", min=1, max=100)
    akaze_threshold: float = setting(0.0008, doc="AKAZE: detector response threshold", min=0)


@dataclass(frozen=True)
class GeometrySettings:
    method: Literal["prosac", "ransac", "magsac"] = setting(
        "prosac", doc="Robust homography estimator; PROSAC needs matches sorted best-first"
    )
    reproj_threshold_px: float = setting(3.0, doc="Inlier threshold in sorting pixels", min=0.1)
    # PROSAC draws the best-ranked matches first, where confident near-misses can support a wrong model: it draws on.
    confidence: float = setting(
        0.9999999,
        doc="Stopping confidence of the robust fit (higher: more samples before it stops; OpenCV refuses 1)",
        min=0.5,
        max=0.999999999,
    )
    max_iters: int = setting(5000, doc="Most samples the robust fit draws", min=10)
    # With keypoints from inside the outline only, weak matches as close to the fit as the confident ones are right.
    weak_match_threshold_px: float = setting(
        3.0,
        doc="Inlier threshold in sorting pixels for the matches outside the robust fit's sample (below "
        "locator.imssp.fit_min_confidence): they join a fit only this close to it (0: reproj_threshold_px)",
        min=0,
    )
    refine: bool = setting(True, doc="Least-squares refit on the robust inliers, then re-select the inliers")
    min_inliers: int = setting(12, doc="Fewer inliers: not found (reason 'few_inliers')", min=4)
    min_inlier_ratio: float = setting(0.2, doc="Lower inlier ratio: not found", min=0, max=1)
    scale_range: tuple[float, float] = setting(
        (0.25, 6.0), doc="Allowed linear scale recognition -> sorting pixels, sqrt(det)"
    )
    # Both cameras look down on a flat belt (true ratio near 1): a tilted fit has its inliers on one part of the rock.
    max_perspective_ratio: float = setting(
        1.1, doc="Largest ratio of the homogeneous scale w across the target outline (1 = affine)", min=1
    )
    max_anisotropy: float = setting(
        1.6, doc="Largest ratio of the singular values of the linear part (shear/stretch)", min=1
    )
    # A keypoint outside the outline lies on the belt or a neighbour, which do not move with the rock.
    mask_dilate_px: int = setting(0, doc="Target outline grown by this much before keypoints are taken", min=0)
    # The target itself agrees well above 0.5, another rock that clustered matches happen to fit far below it.
    min_appearance: float = setting(
        0.5,
        doc="Lowest band-passed texture correlation between the target in the recognition image and the found "
        "place in the sorting image (reason 'appearance'); 0: not checked",
        min=0,
        max=1,
    )
    # Rocks lying on the target hide part of it: the part still visible must look like it, cell by cell.
    min_visible_fraction: float = setting(
        0.25,
        doc="Where the outline as a whole agrees less than min_appearance, the fraction of it (by cells, each "
        "agreeing at min_appearance) that must look like the target: a rock partly under others is found from the "
        "part that is visible; less visible: not found (reason 'occluded'); 1: the whole outline must agree",
        min=0.1,
        max=1,
    )
    similarity_fallback: bool = setting(
        True,
        doc="A homography refused for its shape (perspective, anisotropic) is replaced by a robust similarity "
        "(rotation, scale, shift) when that passes every check: clustered inliers can tilt a full homography",
    )


@dataclass(frozen=True)
class MatchRefineSettings:
    # The network's keypoints are whole pixels of the resampled crop: refining at full resolution restores precision.
    enabled: bool = setting(True, doc="Sub-pixel refinement of the inliers by normalised cross-correlation")
    patch_px: int = setting(15, doc="Side of the patch searched for, in sorting pixels (odd)", min=5, max=63)
    search_px: int = setting(4, doc="Search radius around the fitted position, in sorting pixels", min=1, max=16)
    min_ncc: float = setting(0.6, doc="Weaker correlation peaks keep the match unrefined", min=-1, max=1)
    max_matches: int = setting(
        48,
        doc="Refine and refit on at most this many inliers, the matcher's best first (refinement costs per match; "
        "0: all of them)",
        min=0,
    )


@dataclass(frozen=True)
class GuidedMatchSettings:
    enabled: bool = setting(True, doc="Add the keypoint pairs the verified homography and the descriptors agree on")
    # Tighter than the refit's 3 px: these matches exist only because the fit predicts them (appliance.locator.guided).
    radius_px: float = setting(
        2.5, doc="How near the homography's prediction a sorting keypoint must lie, in sorting pixels", min=0.5, max=8
    )
    min_similarity: float = setting(
        0.5, doc="Lowest cosine similarity of the two descriptors (L2-normalised, 1 = the same)", min=-1, max=1
    )


@dataclass(frozen=True)
class ImsspSettings:
    # Defaults chosen with `gangue bench` (see docs/bench-results.md).
    enhance: bool = setting(True, doc="Improved MSRCR on both images before feature extraction (the seed's step 1)")
    rotations_deg: tuple[float, ...] = setting(
        (0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0),
        doc="Recognition features are also computed turned by these angles (degrees, clockwise): a rock can "
        "land any way up and the learned descriptors tolerate only about +-25 degrees",
    )
    rotation_candidates: int = setting(
        2,
        doc="Turned copies tried with the matcher, the one nearest the turn estimated from the descriptors "
        "first; the next only while one homography explains fewer than 2 x geometry.min_inliers of the "
        "matches so far",
        min=1,
        max=4,
    )
    sorting_preselect: int = setting(
        256,
        doc="Give the matcher only this many sorting keypoints, those most similar to a recognition "
        "descriptor (0: all of them)",
        min=0,
    )
    preselect_radius_px: float = setting(
        12.0,
        doc="When the turn estimate's similarity fit explains at least preselect_min_evidence pairs, the "
        "sorting keypoints within this many network pixels of a recognition keypoint placed by that fit are "
        "pre-selected first, the most similar of the rest fill sorting_preselect; 0: by similarity alone",
        min=0.0,
    )
    preselect_min_evidence: int = setting(
        10,
        doc="Pairs a turn estimate's similarity fit needs to be trusted: to place the pre-selection, and (for the "
        "unturned copy's fit) to tell the turn without the probes",
        min=3,
    )
    rescale: bool = setting(True, doc="Resample the sorting crop to the recognition image's scale before matching")
    network_scale: float = setting(
        1.0,
        doc="Both images reach the networks at this fraction of the recognition scale: fewer pixels, faster "
        "extraction, coarser keypoints (the refinement still works at the sorting camera's full resolution)",
        min=0.25,
        max=2.0,
    )
    recognition_lowpass: bool = setting(
        True,
        doc="Where the sorting camera resolves the target more coarsely than the recognition image (scale hint "
        "< 1), the recognition image is reduced to that resolution and enlarged back before its features are "
        "extracted, so that both images carry the same detail",
    )
    # The least confident matches, voting, carry wrong models under harsh light: they only join a fit that agrees.
    fit_min_confidence: float = setting(
        0.05,
        doc="Matches below this matcher confidence take no part in the robust fit (samples or votes); the "
        "fitted homography's refit then takes in every match it agrees with. 0: all matches fit",
        min=0,
        max=1,
    )
    max_crop_side_px: int = setting(
        960, doc="Longest side of the (rescaled) sorting crop given to the network", min=64, max=4096
    )
    pad: bool = setting(
        False,
        doc="Mirror-pad images to the network's multiple of 32 px instead of letting it shrink them "
        "(a scale change of up to 31 px per side)",
    )
    # 64 px: the descriptors near the outline still see belt around the rock, as in the sorting crop; a tighter
    # window leaves the network's input normalisation mostly rock (held-out photographed surfaces, GD-PH, suffer).
    recognition_context_px: int = setting(
        64,
        doc="Each full-resolution turned copy is extracted on the turned outline's bounding box grown by this "
        "much (px, then to a multiple of 32); 0 = the whole turned image",
        min=0,
    )
    # A probe only has to tell the turn: its window costs a quarter of the whole image, at no cost in accuracy.
    turn_probe_context_px: int = setting(
        16,
        doc="The probes are extracted on the turned outline's bounding box grown by this much (px at full "
        "resolution, then to a multiple of 32 at the probes'); 0 = the whole turned image",
        min=0,
    )
    # Half resolution tells the turn as well as full resolution on all but the harshest pairs, at a quarter the pixels.
    turn_probe_scale: float = setting(
        0.5,
        doc="The probes (every turned copy, extracted when the target arrives to tell the rock's turn at sorting "
        "time) are made at this fraction of the network scale; only the copies the probes choose are extracted at "
        "full resolution. 0: every copy at full resolution when the target arrives, no probes",
        min=0.0,
        max=1.0,
    )
    # Rocks mostly land about as they were recognised: that copy is usually the one needed, and its fit tells the turn.
    expected_turn_ahead: bool = setting(
        True,
        doc="Extract the unturned copy at full resolution when the target arrives; at sorting time, where its "
        "similarity fit explains at least preselect_min_evidence pairs, that fit tells the turn and the probes are "
        "not used",
    )
    # Ahead they cost every target their CPU; on demand only the turned rocks pay, in sorting-time latency.
    turn_probes_ahead: bool = setting(
        False,
        doc="Extract the probes when the target arrives (true) or only when the unturned copy cannot tell the "
        "turn, at sorting time (false)",
    )
    turn_probe_top_k: int = setting(
        128, doc="Keypoint budget of each probe (a turn estimate needs a few dozen agreeing pairs)", min=8
    )
    turn_probe_fallback: bool = setting(
        True,
        doc="When the copies the probes chose give too weakly supported matches, judge every copy at full "
        "resolution and try the best of the rest (costs up to all the full extractions, on those targets only)",
    )
    turn_fallback_support: float = setting(
        1.0,
        doc="The fallback (every copy in full) runs while the chosen copies' best homography explains fewer "
        "matches than this many times geometry.min_inliers",
        min=0,
    )
    second_opinion: Literal["", "sift", "akaze", "orb"] = setting(
        "sift",
        doc="When the networks' matches give no verified target, match the same search region again with this "
        "classical detector (locator.classical's budget and ratio test; the same geometry checks) and take its "
        "result if it passes them; its recognition features are detected when the target arrives. Empty: none",
    )
    second_opinion_ahead: bool = setting(
        False,
        doc="Detect the second opinion's recognition features when the target arrives (true) or only when the "
        "networks have found nothing, on the sorting-time path (false: its CPU is spent on the few targets that "
        "need it, at the cost of that detection's time on theirs)",
    )
    onnx: OnnxSettings = field(default_factory=OnnxSettings)
    msrcr: MsrcrSettings = field(default_factory=MsrcrSettings)
    refine: MatchRefineSettings = field(default_factory=MatchRefineSettings)
    guided: GuidedMatchSettings = field(default_factory=GuidedMatchSettings)


@dataclass(frozen=True)
class SuperPointSuperGlueSettings:
    # The superpoint+superglue backend runs the imssp pipeline (locator.imssp) with these models instead.
    onnx: SpsgOnnxSettings = field(default_factory=SpsgOnnxSettings)


@dataclass(frozen=True)
class DelayedLocatorSettings:
    # The 'delayed' backend: another backend plus a fixed extra time per target (soak tests, a hung matcher).
    inner: str = setting("classical", doc="Backend that does the matching behind the delay: classical or imssp")
    delay_s: float = setting(0.0, doc="Extra time spent on each delayed target before matching", min=0)
    every: int = setting(1, doc="Delay every Nth target only (1: every target)", min=1)


@dataclass(frozen=True)
class GlobalSearchSettings:
    # A large slip or drift carries the rock out of the predicted box; the whole sorting image is searched then.
    enabled: bool = setting(
        True,
        doc="When the target is not in the search box, a coarse search of the whole sorting image proposes "
        "places, each searched like the box (gangue match, gangue bench; the service searches only the predicted "
        "box)",
    )
    max_places: int = setting(
        4,
        doc="Places of the coarse search searched, best first, each with the normal locate and verification on "
        "the copy nearest the turn estimate, without its slow fallbacks (a wrong place costs one copy's matching)",
        min=1,
    )


@dataclass(frozen=True)
class LocatorSettings:
    backend: str = setting(
        "imssp",
        doc="Matching backend: imssp (learned, default), superpoint+superglue (the seed's networks, weights "
        "trained here), classical, or delayed (tests: slow matching)",
    )
    opencv_threads: int = setting(
        1,
        doc="OpenCV's worker threads, process-wide (0: OpenCV's default, every core). The service prepares on "
        "one core while it locates on the other: a second OpenCV thread per call only spins against the other "
        "stage, costing CPU for no shorter wall time",
        min=0,
        max=256,
    )
    classical: ClassicalLocatorSettings = field(default_factory=ClassicalLocatorSettings)
    imssp: ImsspSettings = field(default_factory=ImsspSettings)
    superpoint_superglue: SuperPointSuperGlueSettings = field(default_factory=SuperPointSuperGlueSettings)
    delayed: DelayedLocatorSettings = field(default_factory=DelayedLocatorSettings)
    geometry: GeometrySettings = field(default_factory=GeometrySettings)
    global_search: GlobalSearchSettings = field(default_factory=GlobalSearchSettings)
