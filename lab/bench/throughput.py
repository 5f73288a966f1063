"""CPU per target (``gangue bench --throughput``): what each method's two stages cost the processor.

Per method over the pairs run: the process CPU time of ``prepare`` (the recognition side, done when the target
is claimed) and of the sorting-time path (match + fit; the second opinion where it ran), their sum per
target, p50 and p99, beside the wall times of the same calls. The CPU time counts every thread of the process
(ONNX Runtime's pool too) around each call, both calls made from the benchmark's own thread, one at a time:
nothing else of the benchmark runs meanwhile. ``cores / mean CPU`` is the rate the method's CPU alone allows
on this machine's cores, with nothing else running: an upper bound on line rate, not a measured one.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

from lab.bench.metrics import percentile
from lab.bench.runner import BenchRun

FIELDS = (
    ("prepare_cpu", "prep CPU"),
    ("locate_cpu", "locate CPU"),
    ("total_cpu", "total CPU"),
    ("prepare_wall", "prep wall"),
    ("locate_wall", "locate wall"),
)


def _stats(values: Sequence[float]) -> dict[str, float | None]:
    ok = [v for v in values if not math.isnan(v)]
    p50, p99 = percentile(ok, 50), percentile(ok, 99)
    return {
        "p50_ms": None if p50 is None else round(p50, 2),
        "p99_ms": None if p99 is None else round(p99, 2),
        "mean_ms": round(sum(ok) / len(ok), 2) if ok else None,
    }


def rows(run: BenchRun, cores: int | None = None) -> list[dict[str, Any]]:
    """One row per method: pairs, each stage's p50/p99/mean ms (CPU and wall) and the CPU-bound rate."""
    cores = cores or os.cpu_count() or 1
    out = []
    for m in run.methods:
        records = run.select(method=m.name)
        values = {
            "prepare_cpu": [r.prepare_cpu_ms for r in records],
            "locate_cpu": [r.locate_cpu_ms for r in records],
            "total_cpu": [r.prepare_cpu_ms + r.locate_cpu_ms for r in records],
            "prepare_wall": [r.prepare_ms for r in records],
            "locate_wall": [r.metrics.time_ms for r in records],
        }
        row: dict[str, Any] = {"method": m.name, "pairs": len(records), "cores": cores}
        row.update({k: _stats(v) for k, v in values.items()})
        mean = row["total_cpu"]["mean_ms"]
        row["cpu_bound_targets_per_s"] = round(cores * 1e3 / mean, 1) if mean else None
        out.append(row)
    return out


def _cell(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


def format_table(table: Sequence[dict[str, Any]]) -> str:
    """Markdown table of :func:`rows` (what the JSON keeps)."""
    head = ["method", "pairs"]
    for _, label in FIELDS:
        head += [f"{label} p50 ms", f"{label} p99 ms"]
    head.append("targets/s (CPU-bound)")
    lines = ["| " + " | ".join(head) + " |", "|---|" + "--:|" * (len(head) - 1)]
    for r in table:
        cells = [r["method"], str(r["pairs"])]
        for key, _ in FIELDS:
            cells += [_cell(r[key]["p50_ms"]), _cell(r[key]["p99_ms"])]
        cells.append(_cell(r["cpu_bound_targets_per_s"]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


NOTE = (
    "CPU: process CPU time (all threads, ONNX Runtime's pool included) around each call, ms per target; prep: "
    "Locator.prepare when the target is claimed; locate: the sorting-time path (match, fit, second opinion). "
    "Wall: the same calls' elapsed time. targets/s (CPU-bound): cores x 1000 / mean total CPU ms, the rate the "
    "CPU alone allows with nothing else running (an upper bound, not a measured line rate)."
)
