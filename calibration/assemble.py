"""Assemble or update the sorting calibration the appliance loads, from the parts the CLI computes.

- ``calibrate belt --out FILE`` writes a complete file: the new belt homography (and the intrinsics
  it was computed with), plus the encoder scale and camera offset from the flags or, when FILE
  already is a valid calibration, kept from it.
- ``calibrate encoder --out FILE`` and ``calibrate set`` update parts of an existing file.
Every write re-reads the result with the appliance's own loader, so a file written here loads.
Metadata keeps one section per part (intrinsics, belt, encoder, recognition) with its date.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import replace
from pathlib import Path
from typing import Any

from appliance.base.errors import CalibrationError
from calibration.belt_plane import BeltResult
from calibration.encoder_scale import EncoderScale
from calibration.intrinsics import IntrinsicsFile
from calibration.model import SortingCalibration, load_calibration, save_calibration


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def existing(path: Path, *, replace_file: bool = False) -> SortingCalibration | None:
    """The calibration at ``path`` to merge into; None when there is none (or --replace)."""
    if replace_file or not path.exists():
        return None
    try:
        return load_calibration(path)
    except CalibrationError as exc:
        raise CalibrationError(
            str(path), f"exists but is not a valid calibration ({exc.message}); fix it, or pass --replace to overwrite"
        ) from exc


def _save(cal: SortingCalibration, path: Path) -> SortingCalibration:
    try:
        save_calibration(cal, path)
    except OSError as exc:
        raise CalibrationError(str(path), f"cannot write: {exc.strerror or exc}") from exc
    return load_calibration(path)  # what the appliance will see


def missing_values(out: Path, counts_per_mm: float | None, recognition_offset_mm: float | None) -> None:
    """A new file needs the encoder scale and the camera offset: refuse naming the flags that give them."""
    missing = []
    if counts_per_mm is None:
        missing.append("--counts-per-mm (from `gangue calibrate encoder`)")
    if recognition_offset_mm is None:
        missing.append("--recognition-offset-mm (belt travel from the recognition to the sorting frame origin)")
    if missing:
        raise CalibrationError(str(out), f"no existing calibration to take them from: pass {' and '.join(missing)}")


def write_belt_calibration(
    out: Path,
    belt: BeltResult,
    *,
    intrinsics: IntrinsicsFile | None,
    counts_per_mm: float | None,
    recognition_offset_mm: float | None,
    recognition_mm_per_px: float | None,
    camera_serial: str | None,
    base: SortingCalibration | None,
) -> SortingCalibration:
    """Write the complete calibration with ``belt``; the rest from the flags, else from ``base``."""
    cpm = counts_per_mm if counts_per_mm is not None else (base.counts_per_mm if base else None)
    offset = (
        recognition_offset_mm if recognition_offset_mm is not None else (base.recognition_offset_mm if base else None)
    )
    missing_values(out, cpm, offset)
    assert cpm is not None and offset is not None
    rec_px = (
        recognition_mm_per_px if recognition_mm_per_px is not None else (base.recognition_mm_per_px if base else None)
    )
    meta: dict[str, Any] = dict(base.metadata) if base else {}
    now = _now()
    if base is not None:
        meta["updated"] = now
    if camera_serial:
        meta["camera_serial"] = camera_serial
    elif intrinsics is not None and intrinsics.metadata.get("camera_serial"):
        meta.setdefault("camera_serial", intrinsics.metadata["camera_serial"])
    if intrinsics is not None:
        meta["intrinsics"] = {**intrinsics.metadata, "file": intrinsics.source}
    elif belt.intrinsics is None:
        meta.pop("intrinsics", None)
    meta["belt"] = belt.metadata()
    if counts_per_mm is not None:
        meta["encoder"] = {"counts_per_mm": float(counts_per_mm), "method": "--counts-per-mm", "created": now}
    if recognition_offset_mm is not None or recognition_mm_per_px is not None:
        meta["recognition"] = {"offset_mm": float(offset), "mm_per_px": rec_px, "created": now}
    cal = SortingCalibration(
        image_size=belt.image_size,
        homography=belt.homography,
        counts_per_mm=float(cpm),
        recognition_offset_mm=float(offset),
        intrinsics=belt.intrinsics,
        recognition_mm_per_px=rec_px,
        belt_rms_mm=round(belt.rms_mm, 4),
        metadata=meta,
        source=str(out),
    )
    return _save(cal, out)


def _require(path: Path) -> SortingCalibration:
    if not path.exists():
        raise CalibrationError(
            str(path), "no such calibration to update: write it first with `gangue calibrate belt ... --out FILE`"
        )
    return load_calibration(path)


def update_encoder(path: Path, scale: EncoderScale) -> SortingCalibration:
    cal = _require(path)
    meta = {**cal.metadata, "updated": _now(), "encoder": scale.metadata()}
    return _save(replace(cal, counts_per_mm=float(scale.counts_per_mm), metadata=meta), path)


def update_values(
    path: Path,
    *,
    counts_per_mm: float | None = None,
    recognition_offset_mm: float | None = None,
    recognition_mm_per_px: float | None = None,
    camera_serial: str | None = None,
) -> SortingCalibration:
    """``calibrate set``: change single values of an existing calibration (validated on construction)."""
    cal = _require(path)
    if counts_per_mm is None and recognition_offset_mm is None and recognition_mm_per_px is None and not camera_serial:
        raise CalibrationError(str(path), "nothing to set (give --counts-per-mm, --recognition-offset-mm, ...)")
    now = _now()
    meta: dict[str, Any] = {**cal.metadata, "updated": now}
    if camera_serial:
        meta["camera_serial"] = camera_serial
    if counts_per_mm is not None:
        meta["encoder"] = {"counts_per_mm": float(counts_per_mm), "method": "calibrate set", "created": now}
    if recognition_offset_mm is not None or recognition_mm_per_px is not None:
        meta["recognition"] = {
            "offset_mm": recognition_offset_mm if recognition_offset_mm is not None else cal.recognition_offset_mm,
            "mm_per_px": recognition_mm_per_px if recognition_mm_per_px is not None else cal.recognition_mm_per_px,
            "created": now,
        }
    new = replace(
        cal,
        counts_per_mm=float(counts_per_mm) if counts_per_mm is not None else cal.counts_per_mm,
        recognition_offset_mm=float(recognition_offset_mm)
        if recognition_offset_mm is not None
        else cal.recognition_offset_mm,
        recognition_mm_per_px=float(recognition_mm_per_px)
        if recognition_mm_per_px is not None
        else cal.recognition_mm_per_px,
        metadata=meta,
    )
    return _save(new, path)
