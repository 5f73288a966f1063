"""The sorting calibration: how sorting-image pixels and encoder counts map to belt millimetres.

One versioned YAML file holds
- ``belt.homography``: 3x3, undistorted sorting-image pixels -> belt-plane mm (x along travel,
  y across; the origin is where the board origin lay, documented in the file's metadata),
- optional ``intrinsics`` (camera matrix and distortion) of the sorting camera,
- ``encoder.counts_per_mm``: encoder counts per mm of belt travel,
- ``recognition.offset_mm``: belt travel from the recognition frame's origin to the sorting frame's,
- ``metadata``: date, camera serial, RMS, board, free text.
The appliance refuses to start on a missing or invalid file and names the file and the problem.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from appliance.base.errors import CalibrationError
from appliance.base.textfile import read_problem, yaml_problem

FORMAT_VERSION = 1


@dataclass(frozen=True)
class Intrinsics:
    camera_matrix: np.ndarray  # 3x3
    dist_coeffs: np.ndarray  # (k1, k2, p1, p2[, k3...])
    rms_px: float | None = None


@dataclass(frozen=True)
class SortingCalibration:
    image_size: tuple[int, int]  # (width, height) of the sorting image
    homography: np.ndarray  # undistorted pixels -> belt mm
    counts_per_mm: float
    recognition_offset_mm: float
    intrinsics: Intrinsics | None = None
    # Belt mm per recognition-image pixel (from the recognition system's own calibration), when known:
    # lets the locator resample the sorting crop to the recognition scale.
    recognition_mm_per_px: float | None = None
    belt_rms_mm: float | None = None
    metadata: dict[str, Any] = field(default_factory=dict)
    source: str = ""

    def __post_init__(self) -> None:
        where = self.source
        h = np.asarray(self.homography, dtype=np.float64)
        if h.shape != (3, 3) or not np.all(np.isfinite(h)):
            raise CalibrationError(where, "belt.homography must be a finite 3x3 matrix")
        if abs(np.linalg.det(h)) < 1e-12:
            raise CalibrationError(where, "belt.homography is singular")
        object.__setattr__(self, "homography", h)
        if not (np.isfinite(self.counts_per_mm) and self.counts_per_mm > 0):
            raise CalibrationError(where, f"encoder.counts_per_mm must be > 0, got {self.counts_per_mm}")
        if not np.isfinite(self.recognition_offset_mm):
            raise CalibrationError(where, "recognition.offset_mm must be finite")
        r = self.recognition_mm_per_px
        if r is not None and not (np.isfinite(r) and r > 0):
            raise CalibrationError(where, f"recognition.mm_per_px must be > 0, got {r}")
        w, hgt = self.image_size
        if w <= 0 or hgt <= 0:
            raise CalibrationError(where, f"image_size must be positive, got {self.image_size}")

    @property
    def inverse_homography(self) -> np.ndarray:
        return np.linalg.inv(self.homography)


def _matrix(data: Any, shape: tuple[int, ...], where: str, key: str) -> np.ndarray:
    try:
        arr = np.asarray(data, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(where, f"{key}: not a numeric matrix ({exc})") from exc
    if shape and arr.shape != shape:
        raise CalibrationError(where, f"{key}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(where, f"{key}: contains non-finite values")
    return arr


def _get(data: dict[str, Any], key: str, where: str) -> Any:
    node: Any = data
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            raise CalibrationError(where, f"missing key {key}")
        node = node[part]
    return node


def calibration_from_dict(data: Any, source: str = "") -> SortingCalibration:
    if not isinstance(data, dict):
        raise CalibrationError(source, "top level must be a mapping")
    version = data.get("version")
    if version != FORMAT_VERSION:
        raise CalibrationError(source, f"unsupported calibration version {version!r} (expected {FORMAT_VERSION})")
    if data.get("kind") == "intrinsics":  # a fragment from `gangue calibrate intrinsics`, easy to mix up
        raise CalibrationError(
            source,
            "this is an intrinsics file, not a sorting calibration: build one with "
            "`gangue calibrate belt --intrinsics THIS_FILE ... --out sorting.yaml`",
        )
    size = _get(data, "image_size", source)
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) for v in size)):
        raise CalibrationError(source, f"image_size must be [width, height], got {size!r}")
    intr = None
    if data.get("intrinsics") is not None:
        k = _matrix(_get(data, "intrinsics.camera_matrix", source), (3, 3), source, "intrinsics.camera_matrix")
        d = _matrix(_get(data, "intrinsics.dist_coeffs", source), (), source, "intrinsics.dist_coeffs").ravel()
        if d.size not in (4, 5, 8, 12, 14):
            raise CalibrationError(source, f"intrinsics.dist_coeffs: 4, 5, 8, 12 or 14 values, got {d.size}")
        intr = Intrinsics(k, d, data["intrinsics"].get("rms_px"))
    try:
        cpm = float(_get(data, "encoder.counts_per_mm", source))
        offset = float(_get(data, "recognition.offset_mm", source))
        rec = data["recognition"]
        rec_mm_px = None if rec.get("mm_per_px") is None else float(rec["mm_per_px"])
    except (TypeError, ValueError) as exc:
        raise CalibrationError(source, f"not a number: {exc}") from exc
    belt = _get(data, "belt", source)
    return SortingCalibration(
        image_size=(size[0], size[1]),
        homography=_matrix(_get(data, "belt.homography", source), (3, 3), source, "belt.homography"),
        counts_per_mm=cpm,
        recognition_offset_mm=offset,
        recognition_mm_per_px=rec_mm_px,
        intrinsics=intr,
        belt_rms_mm=belt.get("rms_mm") if isinstance(belt, dict) else None,
        metadata=dict(data.get("metadata") or {}),
        source=source,
    )


def load_calibration(path: str | Path) -> SortingCalibration:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:  # a binary/corrupt file is unreadable too
        raise CalibrationError(str(path), f"cannot read calibration: {read_problem(exc)}") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CalibrationError(str(path), f"not valid YAML: {yaml_problem(exc)}") from exc
    return calibration_from_dict(data, source=str(path))


def calibration_to_dict(cal: SortingCalibration) -> dict[str, Any]:
    meta = {"created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"), **cal.metadata}
    out: dict[str, Any] = {
        "version": FORMAT_VERSION,
        "metadata": meta,
        "image_size": [int(cal.image_size[0]), int(cal.image_size[1])],
        "belt": {"homography": cal.homography.tolist(), "rms_mm": cal.belt_rms_mm},
        "encoder": {"counts_per_mm": float(cal.counts_per_mm)},
        "recognition": {"offset_mm": float(cal.recognition_offset_mm), "mm_per_px": cal.recognition_mm_per_px},
        "intrinsics": None,
    }
    if cal.intrinsics is not None:
        out["intrinsics"] = {
            "camera_matrix": cal.intrinsics.camera_matrix.tolist(),
            "dist_coeffs": cal.intrinsics.dist_coeffs.ravel().tolist(),
            "rms_px": cal.intrinsics.rms_px,
        }
    return out


def save_calibration(cal: SortingCalibration, path: str | Path) -> None:
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(yaml.safe_dump(calibration_to_dict(cal), sort_keys=False), encoding="utf-8")
    tmp.replace(path)  # atomic: a reader never sees half a calibration
