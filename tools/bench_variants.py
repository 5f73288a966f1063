"""Benchmark locator settings variants side by side on the benchmark's pairs: each variant is a name and
the locator settings it overrides (JSON, the sections of ``locator`` in the configuration), run the way
``gangue bench`` runs a method. Prints the summary table and each variant's stage timings (p50 ms).

    python tools/bench_variants.py base='{}' pre0='{"imssp": {"sorting_preselect": 0}}' \\
        spin='{"imssp": {"onnx": {"allow_spinning": true, "blas_threads": 0}}}' --pairs 2

The backend is imssp unless a variant names another ("backend": "classical").

Variants in one process share the CPU one after another, never at once: timings compare. Run on an idle
machine for timings; accuracy does not depend on the load.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from appliance.locator import LocateResult  # noqa: E402
from lab.bench import report  # noqa: E402
from lab.bench.methods import Method  # noqa: E402
from lab.bench.metrics import PairMetrics  # noqa: E402
from lab.bench.runner import run_bench  # noqa: E402
from simulator.datasets import DATASETS, Pair  # noqa: E402


def parse_variant(text: str) -> Method:
    name, sep, overrides = text.partition("=")
    if not sep or not name:
        raise SystemExit(f"variant {text!r}: expected NAME=JSON")
    try:
        sections = json.loads(overrides)
    except json.JSONDecodeError as exc:
        raise SystemExit(f"variant {name}: bad JSON: {exc}") from None
    if not isinstance(sections, dict):
        raise SystemExit(f"variant {name}: the overrides must be a JSON object")
    backend = sections.pop("backend", "imssp")
    return Method(name, backend, f"variant {name}", sections)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("variants", nargs="+", help='NAME=JSON, e.g. pre256=\'{"imssp": {"sorting_preselect": 256}}\'')
    ap.add_argument("--pairs", type=int, default=2, help="pairs per level (default 2)")
    ap.add_argument("--datasets", nargs="+", default=list(DATASETS), help="default: all")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--levels", action="store_true", help="also each level's P, R, found and localized per variant")
    args = ap.parse_args(argv)
    methods = [parse_variant(v) for v in args.variants]
    stages: dict[str, dict[str, list[float]]] = {m.name: {} for m in methods}

    def keep_timings(pair: Pair, method: Method, result: LocateResult, metrics: PairMetrics) -> None:
        for key, ms in result.timings_ms.items():
            stages[method.name].setdefault(key, []).append(ms)

    run = run_bench(
        methods, args.datasets, args.pairs, args.seed, strict=True, on_pair=keep_timings, share_matching=False
    )
    print(report.summary_table(run))
    for m in methods:
        prepare = [r.prepare_ms for r in run.select(method=m.name)]
        parts = " ".join(f"{k} {statistics.median(v):.1f}" for k, v in stages[m.name].items())
        print(f"{m.name}: prepare {statistics.median(prepare):.1f}, {parts} (p50 ms)")
    if args.levels:
        for row in report.level_rows(run):  # the summaries `gangue bench` prints per level, to two decimals
            v = row.summary
            pct = " ".join(
                f"{k} {'-' if x is None else f'{100 * x:.2f}'}" for k, x in (("P", v.precision), ("R", v.recall))
            )
            found, localized = (round((x or 0.0) * v.pairs) for x in (v.found_rate, v.success_rate))
            print(f"{row.dataset} {row.level} {row.method}: {pct} found {found} localized {localized} of {v.pairs}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
