"""``gangue calibrate check``: what a sorting calibration means on the belt, in numbers a technician can
compare with a tape measure: mm per pixel (centre and corners), the field of view, the camera offset."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from appliance.base.errors import CalibrationError
from calibration.belt_geometry import BeltGeometry
from calibration.model import SortingCalibration

# Scale of the undistorted image changing more than this between the centre and a corner: a strongly tilted camera.
SCALE_SPREAD_WARN = 0.25
CORNER_NAMES = ("top-left", "top-right", "bottom-right", "bottom-left")


@dataclass(frozen=True)
class CheckSummary:
    source: str
    image_size: tuple[int, int]
    mm_per_px: dict[str, float]  # centre and the four image corners
    fov_corners_mm: np.ndarray  # (4, 2) belt mm of the image corners, CORNER_NAMES order
    fov_along_mm: float  # travel extent of the field of view (bounding box)
    fov_across_mm: float
    counts_per_mm: float
    recognition_offset_mm: float
    recognition_mm_per_px: float | None
    belt_rms_mm: float | None
    intrinsics_rms_px: float | None
    has_intrinsics: bool
    metadata: dict[str, Any]
    warnings: tuple[str, ...]

    def as_dict(self) -> dict[str, Any]:
        return {
            "calibration": self.source,
            "image_size": list(self.image_size),
            "mm_per_px": {k: round(v, 5) for k, v in self.mm_per_px.items()},
            "fov_corners_mm": {
                n: [round(float(v), 2) for v in p] for n, p in zip(CORNER_NAMES, self.fov_corners_mm, strict=True)
            },
            "fov_mm": {"along": round(self.fov_along_mm, 2), "across": round(self.fov_across_mm, 2)},
            "counts_per_mm": self.counts_per_mm,
            "recognition_offset_mm": self.recognition_offset_mm,
            "recognition_offset_counts": round(self.recognition_offset_mm * self.counts_per_mm, 1),
            "recognition_mm_per_px": self.recognition_mm_per_px,
            "belt_rms_mm": self.belt_rms_mm,
            "intrinsics_rms_px": self.intrinsics_rms_px,
            "warnings": list(self.warnings),
        }


def check_calibration(cal: SortingCalibration) -> CheckSummary:
    """Summarise ``cal``; refuse (CalibrationError) a homography that cannot describe this image."""
    w, h = cal.image_size
    # Every image pixel must come from the belt plane in front of the camera: the homography's
    # denominator may not change sign over the image (that would put the horizon inside it).
    border = np.concatenate(
        [
            np.stack([np.linspace(0, w - 1, 50), np.zeros(50)], 1),
            np.stack([np.linspace(0, w - 1, 50), np.full(50, h - 1.0)], 1),
            np.stack([np.zeros(50), np.linspace(0, h - 1, 50)], 1),
            np.stack([np.full(50, w - 1.0), np.linspace(0, h - 1, 50)], 1),
        ]
    )
    denom = (np.concatenate([border, np.ones((len(border), 1))], axis=1) @ cal.homography.T)[:, 2]
    if not (np.all(denom > 0) or np.all(denom < 0)):
        raise CalibrationError(cal.source, "belt.homography puts the horizon inside the image: not a belt calibration")
    geo = BeltGeometry(cal)
    corners_px = np.array([[0.0, 0.0], [w - 1.0, 0.0], [w - 1.0, h - 1.0], [0.0, h - 1.0]])
    centre_px = np.array([[(w - 1) / 2.0, (h - 1) / 2.0]])
    corners_mm = geo.pixels_to_belt(corners_px)
    centre_mm = geo.pixels_to_belt(centre_px)[0]
    scale = {"centre": geo.mm_per_px_at((float(centre_mm[0]), float(centre_mm[1])))}
    for name, p in zip(CORNER_NAMES, corners_mm, strict=True):
        scale[name] = geo.mm_per_px_at((float(p[0]), float(p[1])))
    warnings = []
    # Tilt shows as a scale change across the *undistorted* image; the lens adds its own (expected) one to
    # the raw pixels reported above, so judge the tilt without it.
    ideal = BeltGeometry(replace(cal, intrinsics=None))
    ideal_scale = [ideal.mm_per_px_at((float(p[0]), float(p[1]))) for p in corners_mm]
    centre_ideal = ideal.mm_per_px_at((float(centre_mm[0]), float(centre_mm[1])))
    spread = max(abs(v / centre_ideal - 1.0) for v in ideal_scale)
    if spread > SCALE_SPREAD_WARN:
        warnings.append(
            f"the scale of the undistorted image changes by {100 * spread:.0f} % between the centre and a corner: "
            "the camera is strongly tilted (or the calibration is wrong)"
        )
    jac_pts = geo.pixels_to_belt(np.array([centre_px[0], centre_px[0] + (1, 0), centre_px[0] + (0, 1)]))
    jac = np.stack([jac_pts[1] - jac_pts[0], jac_pts[2] - jac_pts[0]], axis=1)
    if np.linalg.det(jac) < 0:
        warnings.append("the belt frame is mirrored against the image (y is not x turned clockwise seen from above)")
    if cal.intrinsics is None:
        warnings.append("no intrinsics: lens distortion is not corrected")
    if cal.belt_rms_mm is None:
        warnings.append("no belt RMS recorded: the belt fit was not checked")
    lo, hi = corners_mm.min(axis=0), corners_mm.max(axis=0)
    return CheckSummary(
        source=cal.source,
        image_size=(int(w), int(h)),
        mm_per_px=scale,
        fov_corners_mm=corners_mm,
        fov_along_mm=float(hi[0] - lo[0]),
        fov_across_mm=float(hi[1] - lo[1]),
        counts_per_mm=cal.counts_per_mm,
        recognition_offset_mm=cal.recognition_offset_mm,
        recognition_mm_per_px=cal.recognition_mm_per_px,
        belt_rms_mm=None if cal.belt_rms_mm is None else float(cal.belt_rms_mm),
        intrinsics_rms_px=None
        if cal.intrinsics is None or cal.intrinsics.rms_px is None
        else float(cal.intrinsics.rms_px),
        has_intrinsics=cal.intrinsics is not None,
        metadata=dict(cal.metadata),
        warnings=tuple(warnings),
    )


def format_check(s: CheckSummary) -> str:
    meta = s.metadata
    out = [
        f"calibration: {s.source}",
        f"  created {meta.get('created', '?')}, updated {meta.get('updated', meta.get('created', '?'))}, "
        f"camera serial {meta.get('camera_serial') or '?'}",
        f"image: {s.image_size[0]} x {s.image_size[1]} px; intrinsics: "
        + (
            f"yes (RMS {s.intrinsics_rms_px:.3f} px)"
            if s.intrinsics_rms_px is not None
            else "yes"
            if s.has_intrinsics
            else "none"
        ),
        "mm per pixel on the belt:",
    ]
    out += [f"  {name:<13} {v:.4f}" for name, v in s.mm_per_px.items()]
    out.append(f"field of view on the belt: {s.fov_along_mm:.1f} mm along travel x {s.fov_across_mm:.1f} mm across")
    out += [
        f"  {name:<13} x {p[0]:9.1f}  y {p[1]:9.1f} mm" for name, p in zip(CORNER_NAMES, s.fov_corners_mm, strict=True)
    ]
    out.append(f"belt fit: RMS {s.belt_rms_mm:.3f} mm" if s.belt_rms_mm is not None else "belt fit: RMS not recorded")
    out.append(f"encoder: {s.counts_per_mm:.5f} counts/mm ({1.0 / s.counts_per_mm:.5f} mm/count)")
    out.append(
        f"recognition -> sorting camera offset along the belt: {s.recognition_offset_mm:.1f} mm "
        f"({s.recognition_offset_mm * s.counts_per_mm:.0f} counts)"
    )
    if s.recognition_mm_per_px is not None:
        ratio = s.recognition_mm_per_px / s.mm_per_px["centre"]
        out.append(
            f"recognition image: {s.recognition_mm_per_px:.4f} mm/px ({ratio:.3f} sorting px per recognition px)"
        )
    out += [f"warning: {w}" for w in s.warnings]
    return "\n".join(out)
