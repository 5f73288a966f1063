"""Speed targets of single stages, timed on this machine: the improved MSRCR (seed Eqs. 1-4) on the
recognition image (455 x 360, target <= 10 ms) and on a 640 x 480 region of the sorting image (<= 25 ms).

The inputs are the benchmark's own rendered images (GD-CX mixed, pair 0: harsh light, the case the
enhancement is for), at the enhancement settings the appliance runs with. A target is met when the median
of the timed runs is within it; p99 is reported beside it. Run by every ``gangue bench`` after the matching
(so the two do not share the CPU) and alone by ``gangue bench --stages-only``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from appliance.enhance import DEFAULT_SETTINGS, MsrcrSettings, improved_msrcr
from simulator.datasets import make_pair

DEFAULT_RUNS = 50
WARM_UP_RUNS = 3
SOURCE = ("GD-CX", "mixed", 0)
SORTING_REGION = (640, 480)  # width, height
ENHANCE_TARGETS_MS = {"recognition": 10.0, "sorting_region": 25.0}  # issue #4, item 1


@dataclass(frozen=True)
class StageSpeed:
    stage: str
    input: str
    width: int
    height: int
    runs: int
    p50_ms: float
    p99_ms: float
    target_ms: float  # the median must be within it

    @property
    def met(self) -> bool:
        return self.p50_ms <= self.target_ms


def _region(image: np.ndarray, centre: tuple[float, float], size: tuple[int, int]) -> np.ndarray:
    """A ``size`` (w, h) window of ``image`` around ``centre``, shifted to lie inside it."""
    h, w = image.shape[:2]
    rw, rh = size
    if rw > w or rh > h:
        raise ValueError(f"a {rw} x {rh} region does not fit a {w} x {h} image")
    x0 = int(np.clip(round(centre[0] - rw / 2), 0, w - rw))
    y0 = int(np.clip(round(centre[1] - rh / 2), 0, h - rh))
    return image[y0 : y0 + rh, x0 : x0 + rw]


def _time(image: np.ndarray, runs: int, settings: MsrcrSettings) -> tuple[float, float]:
    for _ in range(WARM_UP_RUNS):
        improved_msrcr(image, settings)
    ms = []
    for _ in range(runs):
        t0 = time.perf_counter()
        improved_msrcr(image, settings)
        ms.append((time.perf_counter() - t0) * 1e3)
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))


def measure_enhance(runs: int = DEFAULT_RUNS, settings: MsrcrSettings = DEFAULT_SETTINGS) -> list[StageSpeed]:
    """Time the improved MSRCR on the recognition image and on a sorting region around the rock."""
    if runs < 1:
        raise ValueError(f"runs must be at least 1, got {runs}")
    pair = make_pair(*SOURCE)
    x0, y0, x1, y1 = pair.search_box
    inputs = {
        "recognition": pair.recognition,
        "sorting_region": _region(pair.sorting, ((x0 + x1) / 2, (y0 + y1) / 2), SORTING_REGION),
    }
    out = []
    for name, image in inputs.items():
        p50, p99 = _time(image, runs, settings)
        h, w = image.shape[:2]
        label = f"{SOURCE[0]} {SOURCE[1]} #{SOURCE[2]} {name.replace('_', ' ')}"
        out.append(StageSpeed("improved MSRCR", label, w, h, runs, p50, p99, ENHANCE_TARGETS_MS[name]))
    return out


def to_json(speeds: list[StageSpeed]) -> list[dict[str, Any]]:
    return [{**asdict(s), "p50_ms": round(s.p50_ms, 3), "p99_ms": round(s.p99_ms, 3), "met": s.met} for s in speeds]


def format_table(rows: list[dict[str, Any]]) -> str:
    """Markdown table of :func:`to_json` rows (what a saved run keeps)."""
    lines = [
        "| stage | input | size | runs | p50 ms | p99 ms | target (p50) ms | met |",
        "|---|---|---|--:|--:|--:|--:|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['stage']} | {r['input']} | {r['width']} x {r['height']} | {r['runs']} | {r['p50_ms']:.2f} | "
            f"{r['p99_ms']:.2f} | {r['target_ms']:g} | {'yes' if r['met'] else 'NO'} |"
        )
    return "\n".join(lines) + "\n"
