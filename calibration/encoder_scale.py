"""Encoder scale: counts per mm of belt travel (``gangue calibrate encoder``).

Either a marker seen at two encoder counts a known distance apart (``scale_from_two_counts``), or
several (count, position) readings fitted by least squares (``scale_from_samples``), which also gives
the residual: how far the belt's motion is from a constant scale (slip, a wobbling encoder wheel).
Raw counts are unsigned ``bits``-wide and wrap; consecutive readings are unwrapped with the same
shortest-difference rule as the tracker, so they must be less than half the counter range apart.
The appliance expects counts that increase along travel; a counter that runs backwards is refused.
"""

from __future__ import annotations

import csv
import datetime as _dt
import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from appliance.base.counter import wrap_delta
from appliance.base.errors import CalibrationError

# Typical conveyor encoders give a few to ~30 counts/mm; far outside this, suspect the units.
PLAUSIBLE_COUNTS_PER_MM = (0.5, 500.0)


@dataclass(frozen=True)
class EncoderScale:
    counts_per_mm: float
    method: str  # "two counts" or "least squares"
    samples: int
    travelled_mm: float
    counts: int  # unwrapped counts between the first and the last reading
    rms_residual_mm: float | None = None  # None with two readings: nothing to check against
    max_residual_mm: float | None = None
    residuals_mm: tuple[float, ...] = ()
    bits: int = 32
    created: str = field(default_factory=lambda: _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))

    @property
    def mm_per_count(self) -> float:
        return 1.0 / self.counts_per_mm

    def warnings(self) -> list[str]:
        lo, hi = PLAUSIBLE_COUNTS_PER_MM
        if not (lo <= self.counts_per_mm <= hi):
            return [f"{self.counts_per_mm:.4g} counts/mm is unusual (typical {lo:g}-{hi:g}): is the distance in mm?"]
        return []

    def metadata(self) -> dict[str, Any]:
        meta: dict[str, Any] = {
            "created": self.created,
            "method": self.method,
            "counts_per_mm": float(self.counts_per_mm),
            "samples": self.samples,
            "travelled_mm": round(float(self.travelled_mm), 3),
            "counts": int(self.counts),
            "counter_bits": self.bits,
        }
        if self.rms_residual_mm is not None:
            meta["rms_residual_mm"] = round(float(self.rms_residual_mm), 4)
            meta["max_residual_mm"] = round(float(self.max_residual_mm or 0.0), 4)
        return meta


def _check_count(value: int, bits: int, what: str, source: str) -> None:
    if not (0 <= value < 1 << bits):
        raise CalibrationError(source, f"{what} {value} is not a raw {bits}-bit counter value (0..{(1 << bits) - 1})")


def scale_from_two_counts(count_a: int, count_b: int, distance_mm: float, *, bits: int = 32) -> EncoderScale:
    """Counts per mm from a marker seen at raw count A and, ``distance_mm`` further along travel, at B."""
    _check_count(count_a, bits, "--count-a", "")
    _check_count(count_b, bits, "--count-b", "")
    if not (np.isfinite(distance_mm) and distance_mm > 0):
        raise CalibrationError("", f"--distance-mm must be > 0, got {distance_mm}")
    delta = wrap_delta(count_b, count_a, bits)  # across the wrap: 4294967000 -> 500 is +796
    if delta == 0:
        raise CalibrationError("", "the counter did not change between A and B: is the encoder connected?")
    if delta < 0:
        raise CalibrationError(
            "",
            f"the counter went down by {-delta} from A to B: the belt ran backwards, A and B are swapped, "
            "or the encoder counts down (the appliance needs counts increasing along travel)",
        )
    return EncoderScale(delta / distance_mm, "two counts", 2, float(distance_mm), int(delta), bits=bits)


def scale_from_samples(
    counts: Sequence[int], positions_mm: Sequence[float], *, bits: int = 32, source: str = ""
) -> EncoderScale:
    """Least-squares counts per mm from readings in travel order: raw count and belt position (mm)."""
    if len(counts) != len(positions_mm):
        raise CalibrationError(source, f"{len(counts)} counts but {len(positions_mm)} positions")
    if len(counts) < 2:
        raise CalibrationError(source, f"need at least 2 samples, got {len(counts)}")
    for i, raw in enumerate(counts):
        _check_count(int(raw), bits, f"sample {i + 1}: count", source)
    unwrapped = [0]
    for prev, cur in itertools.pairwise(counts):
        unwrapped.append(unwrapped[-1] + wrap_delta(int(cur), int(prev), bits))
    c = np.asarray(unwrapped, np.float64)
    p = np.asarray(positions_mm, np.float64)
    if not np.all(np.isfinite(p)):
        raise CalibrationError(source, "positions contain non-finite values")
    if np.ptp(p) <= 0:
        raise CalibrationError(source, "all samples are at the same position: move the belt between readings")
    # counts = a * position + b; the residual is read back in mm, the unit a technician checks.
    a, b = np.polyfit(p, c, 1)
    if not a > 0:
        raise CalibrationError(
            source, "counts decrease as the position increases: the belt ran backwards or the encoder counts down"
        )
    res_mm = (c - (a * p + b)) / a
    rms = float(np.sqrt(np.mean(res_mm**2))) if len(c) > 2 else None
    mx = float(np.max(np.abs(res_mm))) if len(c) > 2 else None
    return EncoderScale(
        float(a),
        "least squares",
        len(c),
        float(np.ptp(p)),
        int(c[-1] - c[0]),
        rms,
        mx,
        tuple(float(r) for r in res_mm),
        bits,
    )


def read_samples_csv(path: str | Path) -> tuple[list[int], list[float]]:
    """CSV with a header holding ``count`` and ``position_mm``, rows in travel order."""
    where = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(where, f"cannot read samples: {getattr(exc, 'strerror', None) or exc}") from exc
    reader = csv.DictReader(text.splitlines())
    fields = [f.strip() for f in (reader.fieldnames or [])]
    missing = [c for c in ("count", "position_mm") if c not in fields]
    if missing:
        raise CalibrationError(where, f"missing column(s) {', '.join(missing)}; the header must name count,position_mm")
    counts: list[int] = []
    positions: list[float] = []
    for rec in reader:
        rec = {(k or "").strip(): (v or "").strip() for k, v in rec.items()}
        if not any(rec.values()):
            continue
        try:
            counts.append(int(rec["count"]))
            positions.append(float(rec["position_mm"]))
        except ValueError:
            raise CalibrationError(
                where,
                f"line {reader.line_num}: count must be an integer and position_mm a number, got "
                f"{rec['count']!r}, {rec['position_mm']!r}",
            ) from None
    return counts, positions
