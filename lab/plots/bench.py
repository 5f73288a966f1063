"""The bench's plots, drawn from a results JSON (``gangue bench --json``, docs/bench-results.json):

- ``pr_<dataset>.png`` (and ``pr_all.png``): precision against recall, one curve per method, AP in the legend
  (the seed's Fig. 16);
- ``latency.png``: each method's sorting-time latency (the locate call's wall time, ``t`` of the tables), a
  histogram per method over the per-pair times of ``pair_times_ms``; for a results file without per-pair
  times, the p50 / p95 / p99 and mean of its summary (and the CPU per target of ``--throughput``) instead.

A method keeps its style (lab/plots ``styles``) in every plot of a run: the order of the file's methods.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from appliance.base.errors import GangueError
from lab.plots import Style, ms_axis, new_figure, save_png, styles

if TYPE_CHECKING:
    from matplotlib.figure import Figure

HIST_BINS = 40


def method_styles(doc: Mapping[str, Any]) -> dict[str, Style]:
    names = list(doc.get("methods") or [row["method"] for row in doc.get("summary", [])])
    return dict(zip(names, styles(len(names)), strict=True))


def pr_figure(curves: Mapping[str, Mapping[str, Any]], title: str, style: Mapping[str, Style]) -> Figure:
    """Precision (y) against recall (x): one line per method of ``curves`` ({"ap", "recall", "precision"})."""
    fig = new_figure(11.0, 7.0)
    ax = fig.add_subplot()
    for i, (name, c) in enumerate(curves.items()):
        st = style[name]
        ap = c.get("ap")
        ax.plot(
            c.get("recall") or [],
            c.get("precision") or [],
            **st.line(),
            linewidth=1.6,
            markersize=5,
            markevery=(0.01 * (i % 10), 0.1),  # markers a tenth of the plot apart, each method's offset
            label=f"{name}  AP {ap:.3f}" if ap is not None else f"{name}  AP -",
        )
    ax.set_xlim(0.0, 1.0)
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel("Recall")
    ax.set_ylabel("Precision")
    ax.set_title(title)
    ax.grid(True, color="0.88")
    fig.legend(loc="outside right center", fontsize=8, frameon=False)
    return fig


def _percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, np.float64), q))


def latency_histograms(times: Mapping[str, Sequence[float]], title: str, style: Mapping[str, Style]) -> Figure:
    """One histogram per method of its per-pair times (ms, log bins shared by all), p50 and p99 marked."""
    names = [n for n in times if times[n]]
    if not names:
        raise GangueError("no per-pair times to draw a latency histogram from")
    every = np.concatenate([np.asarray(times[n], np.float64) for n in names])
    every = every[every > 0]
    lo, hi = (float(every.min()), float(every.max())) if every.size else (0.1, 1.0)
    bins = np.geomspace(max(lo * 0.9, 0.01), hi * 1.1, HIST_BINS + 1)
    cols = 3
    rows = math.ceil(len(names) / cols)
    fig = new_figure(12.0, 1.55 * rows + 0.8)
    axes = fig.subplots(rows, cols, sharex=True, squeeze=False)
    for k, ax in enumerate(axes.ravel()):
        if k >= len(names):
            ax.set_visible(False)
            continue
        name = names[k]
        st = style[name]
        values = [v for v in times[name] if v > 0]
        ax.hist(values, bins=bins, color=st.colour, edgecolor=st.colour, label=name)
        p50, p99 = _percentile(values, 50), _percentile(values, 99)
        ax.axvline(p50, color="0.15", linestyle="-", linewidth=1.0)
        ax.axvline(p99, color="0.15", linestyle="--", linewidth=1.0)
        ms_axis(ax)
        ax.set_title(f"{name}: p50 {p50:.0f}, p99 {p99:.0f} ms (n {len(values)})", fontsize=9)
        ax.tick_params(labelsize=8)
        ax.grid(True, axis="x", color="0.9", which="both")
        if k // cols == rows - 1 or k + cols >= len(names):
            ax.set_xlabel("ms", fontsize=8)
    fig.suptitle(title + "; solid line p50, dashed p99")
    return fig


def latency_percentiles(doc: Mapping[str, Any], title: str, style: Mapping[str, Style]) -> Figure:
    """Mean, p50, p95 and p99 of each method's sorting-time wall time (the summary), one row per method; with
    the throughput section, a second panel of CPU per target (prepare + locate, p50 and p99)."""
    summary = list(doc.get("summary", []))
    if not summary:
        raise GangueError("the results file has no summary to draw latencies from")
    cpu = {row["method"]: row for row in (doc.get("throughput") or {}).get("methods", [])}
    fig = new_figure(12.0, 0.32 * len(summary) + 1.6)
    axes = fig.subplots(1, 2 if cpu else 1, sharey=True, squeeze=False)[0]
    ys = np.arange(len(summary))[::-1]
    for y, row in zip(ys, summary, strict=True):
        st = style[row["method"]]
        points = [row.get(k) for k in ("time_p50_ms", "time_p95_ms", "time_p99_ms")]
        kept = [p for p in points if p is not None]
        axes[0].plot(kept, [y] * len(kept), **st.line(), markersize=6, linewidth=2.0, label=row["method"])
        if row.get("time_mean_ms") is not None:
            axes[0].plot([row["time_mean_ms"]], [y], linestyle="none", marker="x", color="0.1", markersize=5)
        if cpu and row["method"] in cpu:
            total = cpu[row["method"]]["total_cpu"]
            axes[1].plot([total["p50_ms"], total["p99_ms"]], [y, y], **st.line(), markersize=6, linewidth=2.0)
    axes[0].set_yticks(ys, [row["method"] for row in summary], fontsize=8)
    ms_axis(axes[0])
    axes[0].set_xlabel("sorting-time wall ms per pair: p50 - p95 - p99 (the method's marker at each); x mean")
    axes[0].grid(True, axis="x", color="0.9", which="both")
    if cpu:
        ms_axis(axes[1])
        axes[1].set_xlabel("CPU ms per target (prepare + locate): p50 - p99")
        axes[1].grid(True, axis="x", color="0.9", which="both")
    fig.suptitle(title)
    return fig


def write_bench_plots(doc: Mapping[str, Any], directory: Path) -> list[Path]:
    """``pr_all.png``, ``pr_<dataset>.png`` and ``latency.png`` of a results JSON in ``directory``."""
    style = method_styles(doc)
    per_level = doc.get("meta", {}).get("pairs_per_level")
    run = f"{per_level} pairs/level" if per_level else "the run"
    written = []
    for key, curves in (doc.get("pr_curves") or {}).items():
        where = "all datasets" if key == "all" else key
        fig = pr_figure(curves, f"P-R curves: {where} ({run})", style)
        written.append(save_png(fig, directory / f"pr_{key}.png"))
    pair_times = doc.get("pair_times_ms")
    if pair_times:
        locate = {name: t.get("locate", []) for name, t in pair_times.items()}
        fig = latency_histograms(locate, f"Sorting-time latency per pair, locate wall time ({run})", style)
    else:
        fig = latency_percentiles(doc, f"Sorting-time latency ({run}; the results file has no per-pair times)", style)
    written.append(save_png(fig, directory / "latency.png"))
    return written
