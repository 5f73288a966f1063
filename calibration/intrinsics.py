"""Camera intrinsics from views of a calibration board (``gangue calibrate intrinsics``).

Result: camera matrix, distortion (k1, k2, p1, p2, k3), the overall RMS reprojection error and one
per view. Views where the board is not found are listed and skipped; too few usable views, or an RMS
above the limit, refuse (the CLI still draws the report first, so the technician sees why).

The output is a calibration *fragment*: ``kind: intrinsics`` with ``image_size``, ``intrinsics`` and
``metadata``. It is not a sorting calibration: ``gangue calibrate belt --intrinsics FILE`` consumes it.
"""

from __future__ import annotations

import datetime as _dt
import glob
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from appliance.base.errors import CalibrationError
from appliance.base.textfile import read_problem, yaml_problem
from calibration.boards import BoardSpec, Detection, check_image
from calibration.model import FORMAT_VERSION, Intrinsics

FRAGMENT_KIND = "intrinsics"
DEFAULT_MIN_VIEWS = 5
DEFAULT_MAX_RMS_PX = 1.0


@dataclass(frozen=True)
class View:
    """One image in which the board was found, with its fit."""

    path: str
    detection: Detection
    reprojected: np.ndarray  # (N, 2) pixels: the board corners through the fitted camera
    rms_px: float
    rvec: np.ndarray
    tvec: np.ndarray

    @property
    def residuals(self) -> np.ndarray:
        """Detected minus reprojected, (N, 2) pixels."""
        return self.detection.image_points - self.reprojected


@dataclass(frozen=True)
class IntrinsicsResult:
    intrinsics: Intrinsics
    image_size: tuple[int, int]
    board: BoardSpec
    views: tuple[View, ...]
    skipped: tuple[tuple[str, str], ...]  # (path, why)
    rms_px: float
    flags: tuple[str, ...] = ()
    camera_serial: str = ""
    created: str = field(default_factory=lambda: _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))

    def refusal(self, max_rms_px: float) -> str | None:
        """Why this calibration must not be used, or None."""
        if self.rms_px > max_rms_px:
            worst = sorted(self.views, key=lambda v: v.rms_px, reverse=True)[:3]
            names = ", ".join(f"{Path(v.path).name} {v.rms_px:.2f} px" for v in worst)
            return (
                f"RMS reprojection error {self.rms_px:.3f} px is above the limit {max_rms_px:g} px "
                f"(worst views: {names}); check --board/--square-mm, remove blurred views or reprint a flat board"
            )
        return None

    def metadata(self) -> dict[str, Any]:
        k = self.intrinsics.camera_matrix
        return {
            "created": self.created,
            "camera_serial": self.camera_serial,
            "board": self.board.describe(),
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "views": len(self.views),
            "rms_px": round(float(self.rms_px), 4),
            "fx_fy_cx_cy": [round(float(v), 3) for v in (k[0, 0], k[1, 1], k[0, 2], k[1, 2])],
            "flags": list(self.flags),
            "per_view_rms_px": {Path(v.path).name: round(float(v.rms_px), 4) for v in self.views},
            "skipped": {Path(p).name: why for p, why in self.skipped},
        }


def expand_images(patterns: Iterable[str]) -> list[str]:
    """Glob patterns (quoted or already expanded by the shell) -> sorted unique files."""
    out: set[str] = set()
    for pattern in patterns:
        if glob.has_magic(pattern):
            out.update(p for p in glob.glob(pattern) if Path(p).is_file())
        else:
            out.add(pattern)
    return sorted(out)


def _progress(items: Sequence[str], show: bool) -> Iterable[str]:
    if not show:
        return items
    from tqdm import tqdm

    # disable=None: a bar on a terminal, silence in logs and pipes.
    return tqdm(items, desc="finding the board", unit="view", disable=None)


def detect_views(
    paths: Sequence[str], board: BoardSpec, *, progress: bool = True
) -> tuple[list[tuple[str, Detection]], list[tuple[str, str]], tuple[int, int]]:
    """Find the board in each image: (found, skipped (path, why), image size)."""
    found: list[tuple[str, Detection]] = []
    skipped: list[tuple[str, str]] = []
    size: tuple[int, int] | None = None
    for path in _progress(paths, progress):
        gray = check_image(path)
        this = (int(gray.shape[1]), int(gray.shape[0]))
        if size is None:
            size = this
        elif this != size:
            raise CalibrationError(
                path, f"image size {this[0]}x{this[1]} differs from the first view's {size[0]}x{size[1]}"
            )
        det = board.detect(gray)
        if det is None:
            why = "board not found" if board.kind == "chessboard" else "too few ChArUco corners (or collinear)"
            skipped.append((path, why))
        else:
            found.append((path, det))
    if size is None:
        raise CalibrationError("", "no images given")
    return found, skipped, size


def calibrate_intrinsics(
    paths: Sequence[str],
    board: BoardSpec,
    *,
    min_views: int = DEFAULT_MIN_VIEWS,
    fix_aspect_ratio: bool = False,
    zero_tangent: bool = False,
    fix_k3: bool = False,
    camera_serial: str = "",
    progress: bool = True,
    source: str = "",
    log: Callable[[str], None] | None = None,
) -> IntrinsicsResult:
    """Calibrate from the views in ``paths``; refuses (CalibrationError) with fewer than ``min_views``."""
    if not paths:
        raise CalibrationError(source, "no images match")
    found, skipped, size = detect_views(paths, board, progress=progress)
    if log is not None:
        for path, why in skipped:
            log(f"skipped {path}: {why}")
    if len(found) < max(min_views, 3):  # OpenCV needs 3 views at the very least for a stable fit
        listed = "; ".join(f"{Path(p).name}: {w}" for p, w in skipped[:10])
        more = f" (and {len(skipped) - 10} more)" if len(skipped) > 10 else ""
        raise CalibrationError(
            source,
            f"only {len(found)} of {len(paths)} views show the board {board.spec} (need at least {min_views}); "
            f"skipped: {listed}{more}. Check --board (a chessboard counts inner corners, a ChArUco board squares)",
        )
    flags = 0
    names: list[str] = []
    k0 = np.eye(3)
    if fix_aspect_ratio:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO  # fx/fy held at k0's ratio, 1
        names.append("fix_aspect_ratio")
    if zero_tangent:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
        names.append("zero_tangent_dist")
    if fix_k3:
        flags |= cv2.CALIB_FIX_K3
        names.append("fix_k3")
    obj = [d.object_points.astype(np.float32) for _, d in found]
    img = [d.image_points.astype(np.float32) for _, d in found]
    try:
        rms, k, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, k0, None, flags=flags)
    except cv2.error as exc:
        raise CalibrationError(source, f"OpenCV could not calibrate from these views: {exc.err}") from exc
    views = []
    for (path, det), rvec, tvec in zip(found, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(det.object_points, rvec, tvec, k, dist)
        proj = proj.reshape(-1, 2)
        err = float(np.sqrt(np.mean(np.sum((det.image_points - proj) ** 2, axis=1))))
        views.append(View(path, det, proj, err, np.asarray(rvec).reshape(3), np.asarray(tvec).reshape(3)))
    intr = Intrinsics(np.asarray(k, np.float64), np.asarray(dist, np.float64).ravel(), float(rms))
    return IntrinsicsResult(intr, size, board, tuple(views), tuple(skipped), float(rms), tuple(names), camera_serial)


# --- the fragment file -----------------------------------------------------------------------------------


def fragment_dict(result: IntrinsicsResult) -> dict[str, Any]:
    intr = result.intrinsics
    return {
        "version": FORMAT_VERSION,
        "kind": FRAGMENT_KIND,
        "metadata": result.metadata(),
        "image_size": [int(result.image_size[0]), int(result.image_size[1])],
        "intrinsics": {
            "camera_matrix": intr.camera_matrix.tolist(),
            "dist_coeffs": intr.dist_coeffs.ravel().tolist(),
            "rms_px": intr.rms_px,
        },
    }


def save_fragment(result: IntrinsicsResult, path: str | Path) -> None:
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        tmp.write_text(yaml.safe_dump(fragment_dict(result), sort_keys=False), encoding="utf-8")
        tmp.replace(path)  # atomic, like the sorting calibration
    except OSError as exc:
        raise CalibrationError(str(path), f"cannot write: {exc.strerror or exc}") from exc


@dataclass(frozen=True)
class IntrinsicsFile:
    """Intrinsics as read back from a fragment or from a full sorting calibration."""

    intrinsics: Intrinsics
    image_size: tuple[int, int]
    metadata: dict[str, Any]
    source: str


def load_intrinsics(path: str | Path) -> IntrinsicsFile:
    """Read the intrinsics of an intrinsics fragment or of a sorting calibration; refuse naming the file."""
    where = str(path)
    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(where, f"cannot read intrinsics: {read_problem(exc)}") from exc
    except yaml.YAMLError as exc:
        raise CalibrationError(where, f"not valid YAML: {yaml_problem(exc)}") from exc
    if not isinstance(data, dict):
        raise CalibrationError(where, "top level must be a mapping")
    if data.get("version") != FORMAT_VERSION:
        raise CalibrationError(where, f"unsupported version {data.get('version')!r} (expected {FORMAT_VERSION})")
    node = data.get("intrinsics")
    if not isinstance(node, dict):
        raise CalibrationError(where, "no intrinsics in this file (run `gangue calibrate intrinsics` first)")
    try:
        k = np.asarray(node["camera_matrix"], np.float64)
        d = np.asarray(node["dist_coeffs"], np.float64).ravel()
        size = data["image_size"]
        wh = (int(size[0]), int(size[1]))
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise CalibrationError(where, f"intrinsics: missing or malformed value ({exc})") from exc
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise CalibrationError(where, "intrinsics.camera_matrix must be a finite 3x3 matrix with fx, fy > 0")
    if d.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(d)):
        raise CalibrationError(where, f"intrinsics.dist_coeffs: 4, 5, 8, 12 or 14 finite values, got {d.size}")
    if wh[0] <= 0 or wh[1] <= 0:
        raise CalibrationError(where, f"image_size must be positive, got {size!r}")
    rms = node.get("rms_px")
    return IntrinsicsFile(
        Intrinsics(k, d, None if rms is None else float(rms)), wh, dict(data.get("metadata") or {}), where
    )
