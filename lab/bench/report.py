"""Benchmark output: the seed's tables as Markdown text, JSON, match pictures as PNG (cv2); the P-R and latency
plots of the JSON are lab/plots/bench.py (matplotlib)."""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from appliance.base.errors import GangueError
from appliance.base.machine import machine_info
from appliance.locator import LocateResult
from lab.bench.metrics import (
    ANGLE_THRESHOLD_DEG,
    CENTRE_THRESHOLD_MM,
    MATCH_THRESHOLD_PX,
    PairMetrics,
    PRCurve,
    Summary,
    correct_matches,
    pr_curve,
    summarise,
)
from lab.bench.runner import BenchRun, PairRecord
from simulator.datasets import Pair, get_dataset

SUMMARY_BEGIN = "<!-- bench-summary:begin -->"
SUMMARY_END = "<!-- bench-summary:end -->"
PR_POINTS = 60  # points kept per P-R curve in the JSON


# --------------------------------------------------------------------------------------------------
# Aggregation
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Row:
    dataset: str
    level: str
    method: str
    summary: Summary


def _present(records: Sequence[PairRecord]) -> list[PairRecord]:
    """The pairs that hold their target: the P-R curve is over these (absent-target pairs count false finds)."""
    return [r for r in records if not r.metrics.absent]


def _summary(records: Sequence[PairRecord]) -> Summary:
    return summarise([r.metrics for r in records], pr_curve([r.scored for r in _present(records)]))


def level_rows(run: BenchRun) -> list[Row]:
    rows = []
    for ds_name in run.datasets:
        for level in get_dataset(ds_name).level_names:
            for m in run.methods:
                recs = run.select(m.name, ds_name, level)
                if recs:
                    rows.append(Row(ds_name, level, m.name, _summary(recs)))
    return rows


def method_rows(run: BenchRun) -> list[Row]:
    return [Row("all", "all", m.name, _summary(run.select(m.name))) for m in run.methods]


def curves(run: BenchRun, dataset: str | None = None) -> dict[str, PRCurve]:
    return {m.name: pr_curve([r.scored for r in _present(run.select(m.name, dataset))]) for m in run.methods}


def prepare_p50(run: BenchRun, method: str) -> float | None:
    values = [r.prepare_ms for r in run.select(method)]
    return float(np.percentile(values, 50)) if values else None


# --------------------------------------------------------------------------------------------------
# Text tables
# --------------------------------------------------------------------------------------------------


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100.0 * v:.1f}"


def _num(v: float | None, digits: int = 1) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _false_finds(s: Summary) -> str:
    """k/N found of the N absent-target pairs, "-" where there are none."""
    if not s.absent_pairs or s.false_find_rate is None:
        return "-"
    return f"{round(s.false_find_rate * s.absent_pairs)}/{s.absent_pairs}"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    right = [i > 0 and not h.startswith(("level", "method")) for i, h in enumerate(header)]

    def line(cells: Sequence[str]) -> str:
        return (
            "| "
            + " | ".join(c.rjust(w) if r else c.ljust(w) for c, w, r in zip(cells, widths, right, strict=True))
            + " |"
        )

    sep = (
        "|"
        + "|".join(("-" * (w + 1) + ":") if r else ("-" * (w + 2)) for w, r in zip(widths, right, strict=True))
        + "|"
    )
    return "\n".join([line(header), sep, *(line(r) for r in rows)])


LEVEL_HEADER = (
    "level", "method", "pairs", "P %", "R %", "P_put %", "found %", "success %", "wrong %", "false finds",
    "err p50 mm", "err p95 mm", "t p50 ms", "t p95 ms", "t p99 ms",
)  # fmt: skip
SUMMARY_HEADER = (
    "method", "pairs", "P %", "R %", "AP", "found %", "success %", "wrong %", "false finds", "err p50 mm",
    "err p95 mm",
    "t mean ms", "t p50 ms", "t p95 ms", "t p99 ms", "prep p50 ms",
)  # fmt: skip


def level_table(rows: Sequence[Row]) -> str:
    cells = []
    for r in rows:
        s = r.summary
        cells.append(
            [
                r.level, r.method, str(s.pairs), _pct(s.precision), _pct(s.recall), _pct(s.precision_putative),
                _pct(s.found_rate), _pct(s.success_rate), _pct(s.wrong_rate), _false_finds(s),
                _num(s.centre_median_mm, 2), _num(s.centre_p95_mm, 2), _num(s.time_p50_ms), _num(s.time_p95_ms),
                _num(s.time_p99_ms),
            ]
        )  # fmt: skip
    return _table(LEVEL_HEADER, cells)


def summary_table(run: BenchRun) -> str:
    cells = []
    for r in method_rows(run):
        s = r.summary
        cells.append(
            [
                r.method, str(s.pairs), _pct(s.precision), _pct(s.recall), _num(s.ap, 3), _pct(s.found_rate),
                _pct(s.success_rate), _pct(s.wrong_rate), _false_finds(s), _num(s.centre_median_mm, 2),
                _num(s.centre_p95_mm, 2), _num(s.time_mean_ms), _num(s.time_p50_ms), _num(s.time_p95_ms),
                _num(s.time_p99_ms), _num(prepare_p50(run, r.method)),
            ]
        )  # fmt: skip
    return _table(SUMMARY_HEADER, cells)


DEFINITIONS = (
    f"A match is correct when the true homography puts it within {MATCH_THRESHOLD_PX:g} px. "
    "P (Eq. 10) = TP / (TP + FP) over the method's final matches (the inliers it outputs; a pair with no "
    "output counts 0); R (Eq. 11) = TP / N_P, N_P = the most one-to-one pairs of recognition keypoints on the "
    f"target and sorting keypoints with the true projection of the one within {MATCH_THRESHOLD_PX:g} px of the "
    "other (a maximum matching); both are means over pairs. P_put: precision of "
    "all putative matches (before the robust fit). AP: area under the pooled P-R curve (threshold swept over putative "
    f"matches). success: centre within {CENTRE_THRESHOLD_MM:g} mm on the belt and angle within "
    f"{ANGLE_THRESHOLD_DEG:g} deg (modulo 180). wrong: found but not localized (a grasp sent to the wrong "
    "place; found = success + wrong). false finds: found / pairs of an absent-target level (the target is "
    "not in the sorting image; the right answer is not found); those pairs are left out of P, R, P_put, AP, "
    "found, success, wrong and err, and kept in the times. err: centre error on the belt over pairs with an output. "
    "t: matching time on the sorting-time path (timings_ms total); prep: preparing the recognition target, "
    "done when it arrives, as in the service."
)


def format_report(run: BenchRun) -> str:
    """Per-dataset tables (the seed's Tables 3-5 and the complex belt), then the summary (its Table 6)."""
    parts = [
        f"Thresholds: match correct within {MATCH_THRESHOLD_PX:g} px; localized when the centre is within "
        f"{CENTRE_THRESHOLD_MM:g} mm and the angle within {ANGLE_THRESHOLD_DEG:g} deg.",
        "",
    ]
    rows = level_rows(run)
    for ds_name in run.datasets:
        ds = get_dataset(ds_name)
        parts.append(f"### {ds.name}: {ds.title} ({run.pairs_per_level} pairs per level)")
        parts.append("")
        for lv in ds.levels:
            parts.append(f"- {lv.name}: {lv.describe()}")
        parts.append("")
        parts.append(level_table([r for r in rows if r.dataset == ds_name]))
        parts.append("")
    parts.append(f"### Summary: all datasets ({', '.join(run.datasets)}), like the seed's Table 6")
    parts.append("")
    parts.append(summary_table(run))
    parts.append("")
    parts.append(DEFINITIONS)
    if run.skipped:
        parts.append("")
        parts.extend(f"Skipped method {name}: {why}" for name, why in run.skipped.items())
    if run.errors:
        parts.append(f"{run.errors} locator calls raised and count as not found (see the log).")
    return "\n".join(parts) + "\n"


# --------------------------------------------------------------------------------------------------
# Machine, JSON, Markdown results file
# --------------------------------------------------------------------------------------------------


def load_average() -> list[float]:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return []


def to_json(run: BenchRun, meta: dict[str, Any]) -> dict[str, Any]:
    def summ(s: Summary) -> dict[str, Any]:
        return {
            k: (None if v is None else round(v, 6) if isinstance(v, float) else v)
            for k, v in dataclasses.asdict(s).items()
        }

    def curve(c: PRCurve) -> dict[str, Any]:
        thin = pr_curve_thinned(c)
        return {"ap": None if c.ap is None else round(c.ap, 6), "recall": thin[0], "precision": thin[1]}

    return {
        "meta": meta,
        "thresholds": {
            "match_px": MATCH_THRESHOLD_PX,
            "centre_mm": CENTRE_THRESHOLD_MM,
            "angle_deg": ANGLE_THRESHOLD_DEG,
        },
        "definitions": DEFINITIONS,
        "methods": {
            m.name: {"backend": m.backend, "description": m.description, "overrides": m.overrides} for m in run.methods
        },
        "skipped": run.skipped,
        "datasets": {d: {lv.name: lv.describe() for lv in get_dataset(d).levels} for d in run.datasets},
        "levels": [
            {"dataset": r.dataset, "level": r.level, "method": r.method, **summ(r.summary)} for r in level_rows(run)
        ],
        "summary": [
            {"method": r.method, **summ(r.summary), "prepare_p50_ms": prepare_p50(run, r.method)}
            for r in method_rows(run)
        ],
        "pr_curves": {
            "all": {k: curve(c) for k, c in curves(run).items()},
            **{d: {k: curve(c) for k, c in curves(run, d).items()} for d in run.datasets},
        },
        "pair_times_ms": pair_times(run),
    }


def pair_times(run: BenchRun) -> dict[str, dict[str, list[float]]]:
    """Each method's per-pair wall times in run order: ``locate`` (the sorting-time path, ``t``) and
    ``prepare`` (``prep``), ms; the latency histograms are drawn from them."""
    return {
        m.name: {
            "locate": [round(r.metrics.time_ms, 2) for r in run.select(m.name)],
            "prepare": [round(r.prepare_ms, 2) for r in run.select(m.name)],
        }
        for m in run.methods
    }


def pr_curve_thinned(c: PRCurve, points: int = PR_POINTS) -> tuple[list[float], list[float]]:
    n = len(c.recall)
    keep = range(n) if n <= points else sorted(set(np.round(np.linspace(0, n - 1, points)).astype(int).tolist()))
    return [round(c.recall[i], 5) for i in keep], [round(c.precision[i], 5) for i in keep]


def load_summary(samples: Sequence[float], how: str) -> dict[str, Any] | None:
    if not samples:
        return None
    return {
        "mean": round(float(np.mean(samples)), 2),
        "min": round(float(np.min(samples)), 2),
        "max": round(float(np.max(samples)), 2),
        "samples": len(samples),
        "how": how,
    }


def run_meta(run: BenchRun, command: str, started: _dt.datetime, load_start: list[float]) -> dict[str, Any]:
    return {
        "command": command,
        "date": started.isoformat(timespec="seconds"),
        "machine": machine_info(),
        "load_average_start": load_start,
        "load_average_end": load_average(),
        "seed": run.seed,
        "pairs_per_level": run.pairs_per_level,
        "pairs": sum(len(get_dataset(d).levels) for d in run.datasets) * run.pairs_per_level,
        "datasets": run.datasets,
        "methods": [m.name for m in run.methods],
        "load_during_run": load_summary(run.load_samples, "1-min load average, sampled once per pair"),
        "elapsed_s": round(run.elapsed_s, 1),
        "generation_s": round(run.generation_s, 1),
        "errors": run.errors,
    }


def machine_line(m: dict[str, Any]) -> str:
    """Cores, CPU model and (where recorded) its vector extensions, which decide the speed."""
    line = f"{m['nproc']} cores (nproc), {m['cpu']}"
    if "vector_extensions" in m:
        line += f", vector extensions: {', '.join(m['vector_extensions']) or 'none listed'}"
    return line


def markdown_results(report_text: str, meta: dict[str, Any], summary: str) -> str:
    """The committed results file: machine, date, command, then the tables; the summary between markers."""
    m = meta["machine"]
    head = [
        "# Benchmark results",
        "",
        "Written by `gangue bench --markdown`; numbers as measured on this machine, nothing edited."
        + (f" Tables re-rendered from the saved run by `{meta['rendered_by']}`." if meta.get("rendered_by") else ""),
        "",
        f"- command: `{meta['command']}`"
        + "".join(f"; interrupted and resumed with `{c}`" for c in meta.get("resumed_by", [])),
        f"- date: {meta['date']}",
        f"- machine: {machine_line(m)}; {m['platform']}",
        f"- software: Python {m['python']}, OpenCV {m['opencv']}, NumPy {m['numpy']}"
        + (f", ONNX Runtime {m['onnxruntime']}" if "onnxruntime" in m else ""),
        f"- load average (1/5/15 min) at start {meta['load_average_start']}, at end {meta['load_average_end']}"
        + _load_line(meta.get("load_during_run"))
        + " (the CPU was shared with other work; times are wall-clock per call)",
        f"- pairs: {meta['pairs']} ({meta['pairs_per_level']} per level), seed {meta['seed']}; "
        f"run time {meta['elapsed_s']:.0f} s, of which pair generation {meta['generation_s']:.0f} s",
        "",
        "## Summary",
        "",
        SUMMARY_BEGIN,
        summary,
        SUMMARY_END,
        "",
        "## Per dataset",
        "",
    ]
    return "\n".join(head) + "\n" + report_text


def _load_line(load: dict[str, Any] | None) -> str:
    if not load:
        return ""
    return (
        f"; during the run mean {load['mean']}, min {load['min']}, max {load['max']} "
        f"({load['how']}, {load['samples']} samples)"
    )


def summary_block(text: str) -> str:
    """The text between the summary markers (docs/benchmark.md and the results file must agree on it)."""
    try:
        start = text.index(SUMMARY_BEGIN) + len(SUMMARY_BEGIN)
        end = text.index(SUMMARY_END, start)
    except ValueError as exc:
        raise GangueError("no benchmark summary markers in the text") from exc
    return text[start:end].strip()


# --------------------------------------------------------------------------------------------------
# Match pictures (cv2); the plots are lab/plots (matplotlib)
# --------------------------------------------------------------------------------------------------

_FONT = cv2.FONT_HERSHEY_SIMPLEX


def write_png(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        raise GangueError(f"{path}: cannot write PNG")


def write_plots(doc: dict[str, Any], directory: Path) -> list[Path]:
    """The P-R curves and the latency plot of a results JSON (``to_json``), with matplotlib (lab/plots)."""
    from lab.plots import require_matplotlib

    require_matplotlib("--plots")
    from lab.plots.bench import write_bench_plots

    return write_bench_plots(doc, directory)


def match_picture(pair: Pair, method: str, result: LocateResult, metrics: PairMetrics, height: int = 600) -> np.ndarray:
    """Recognition image and the sorting search box side by side: final matches as lines (green correct, red
    wrong), the true outline in yellow, the located outline and its rectangle in blue (the seed's Figs. 8, 15)."""
    x0, y0, x1, y1 = pair.search_box
    rs = height / pair.recognition.shape[0]
    ss = height / (y1 - y0)
    rec = cv2.resize(pair.recognition, None, fx=rs, fy=rs, interpolation=cv2.INTER_LINEAR)
    crop = cv2.resize(pair.sorting[y0:y1, x0:x1], None, fx=ss, fy=ss, interpolation=cv2.INTER_AREA)
    gap = 12
    bar = 56
    canvas = np.full((height + bar, rec.shape[1] + gap + crop.shape[1], 3), 255, np.uint8)
    canvas[bar:, : rec.shape[1]] = rec
    ox = rec.shape[1] + gap
    canvas[bar:, ox:] = crop[:height]

    def rec_pt(p: np.ndarray) -> np.ndarray:
        return np.asarray(p, np.float64) * rs + (0, bar)

    def sort_pt(p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, np.float64) - (x0, y0)) * ss + (ox, bar)

    def poly(img: np.ndarray, pts: np.ndarray, colour: tuple[int, int, int], thick: int) -> None:
        cv2.polylines(img, [np.round(pts * 16).astype(np.int32).reshape(-1, 1, 2)], True, colour, thick, cv2.LINE_AA, 4)

    yellow, blue = (0, 220, 255), (255, 80, 0)
    poly(canvas, rec_pt(pair.recognition_outline), yellow, 1)
    poly(canvas, sort_pt(pair.sorting_outline), yellow, 1)
    if result.src is not None and result.dst is not None and result.inlier_mask is not None and len(result.src):
        final = np.asarray(result.inlier_mask, bool).ravel()
        if len(final) == len(result.src):
            ok = correct_matches(pair.homography, result.src, result.dst, MATCH_THRESHOLD_PX)
            idx = np.flatnonzero(final)
            if len(idx) > 120:  # enough lines to see the pattern, few enough to see the rocks
                idx = idx[np.round(np.linspace(0, len(idx) - 1, 120)).astype(int)]
            for i in idx:
                a = tuple(np.round(rec_pt(result.src[i])).astype(int))
                b = tuple(np.round(sort_pt(result.dst[i])).astype(int))
                colour = (0, 200, 0) if ok[i] else (0, 0, 255)
                cv2.line(canvas, a, b, colour, 1, cv2.LINE_AA)
                cv2.circle(canvas, a, 2, colour, -1, cv2.LINE_AA)
                cv2.circle(canvas, b, 2, colour, -1, cv2.LINE_AA)
    if result.found and result.polygon is not None:
        outline = sort_pt(result.polygon)
        poly(canvas, outline, blue, 2)
        box = cv2.boxPoints(cv2.minAreaRect(outline.astype(np.float32)))
        poly(canvas, np.asarray(box, np.float64), blue, 2)
    c = pair.scene.conditions
    line1 = (
        f"{method}  {pair.key}  {c.distance_cm:g} cm, {c.alpha:g} alpha, {c.rotation_deg:+.0f} deg, "
        f"{c.mm_per_px:.3f} mm/px"
    )
    rec_s = "-" if metrics.recall is None else f"{100 * metrics.recall:.1f}"
    err = (
        "-"
        if metrics.centre_error_mm is None
        else f"{metrics.centre_error_mm:.2f} mm / {metrics.angle_error_deg:.2f} deg"
    )
    status = "found" if result.found else f"not found ({result.reason})"
    line2 = (
        f"{status}; final {metrics.final}, correct {metrics.tp}; P {100 * metrics.precision:.1f} R {rec_s}; "
        f"err {err}; {metrics.time_ms:.1f} ms"
    )
    cv2.putText(canvas, line1, (8, 22), _FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, line2, (8, 46), _FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def write_results(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")


def write_json(path: Path, data: dict[str, Any]) -> None:
    write_results(path, json.dumps(data, indent=1) + "\n")


def command_line(argv: Sequence[str] | None = None) -> str:
    args = list(sys.argv[1:] if argv is None else argv)
    return " ".join(["gangue", *args])
