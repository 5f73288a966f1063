"""False finds on absent targets: each bench method given a recognition target and a sorting image in which
that rock is not, and how often it "finds" it anyway (a grasp on the wrong rock).

    python tools/absent_targets.py --pairs 25 --datasets GD-OT GD-ST GD-RT GD-CX --methods imssp \
        --variant 'unchecked={"geometry": {"min_appearance": 0}}'

(--variant NAME=JSON: the imssp backend with those settings overrides, parsed by tools/bench_variants.py.)

An absent pair is the recognition image and outline of bench pair (dataset, level, index) at seed 0 against the
sorting image, search box and scale hint of the same (dataset, level, index) at seed 1: the same conditions, another
scene with other rocks (the seeds' rock pools differ). Every "found" is false. Caveat, measured: GD-PH's rocks
wear patches of 21 photographs, and two rocks of different scenes can wear the same part of one (pair 12 at
three levels); a find there matches real, identical texture, so GD-PH's count is an upper bound.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools"))

from bench_variants import parse_variant  # noqa: E402

from lab.bench.methods import resolve_methods  # noqa: E402
from lab.bench.runner import open_methods  # noqa: E402
from simulator.datasets import get_dataset, make_pair  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=25, help="absent pairs per level (default 25)")
    ap.add_argument("--datasets", nargs="+", default=["GD-OT", "GD-ST", "GD-RT", "GD-CX"])
    ap.add_argument("--methods", nargs="+", default=["imssp"])
    ap.add_argument("--variant", action="append", default=[], help="NAME=JSON: imssp with these overrides")
    ap.add_argument("--seed", type=int, default=1, help="seed of the sorting images (the targets are seed 0's)")
    args = ap.parse_args(argv)
    if args.seed == 0:
        ap.error("--seed 0 is the targets' own scenes: the target would be there")
    methods = resolve_methods(args.methods)
    methods += [parse_variant(item) for item in args.variant]
    opened, _ = open_methods(methods, strict=True)
    found: Counter[tuple[str, str, str]] = Counter()
    totals: Counter[tuple[str, str]] = Counter()
    times: dict[str, list[float]] = {m.name: [] for m, _ in opened}
    t0 = time.perf_counter()
    for name in args.datasets:
        ds = get_dataset(name)
        for level in ds.level_names:
            for i in range(args.pairs):
                target, elsewhere = make_pair(name, level, i, 0), make_pair(name, level, i, args.seed)
                totals[name, level] += 1
                for method, loc in opened:
                    r = loc.locate(
                        target.recognition,
                        target.recognition_outline,
                        elsewhere.sorting,
                        elsewhere.search_box,
                        elsewhere.scale_hint,
                    )
                    times[method.name].append(r.timings_ms.get("total", 0.0))
                    if r.found:
                        found[method.name, name, level] += 1
                        by = "second opinion" if r.second_opinion else r.model
                        print(
                            f"  false find: {method.name} {name} {level} #{i} ({by}, {r.inliers} inliers, "
                            f"appearance {r.appearance})",
                            flush=True,
                        )
    print(
        f"\n{sum(totals.values())} absent pairs ({args.pairs} a level), sorting seed {args.seed}, "
        f"{time.perf_counter() - t0:.0f} s\n"
    )
    header = "| dataset | level | " + " | ".join(m.name for m, _ in opened) + " |"
    print(header)
    print("|---|---|" + "--:|" * len(opened))
    for (name, level), n in totals.items():
        cells = " | ".join(f"{found[m.name, name, level]} / {n}" for m, _ in opened)
        print(f"| {name} | {level} | {cells} |")
    n_all = sum(totals.values())
    cells = " | ".join(f"{sum(v for k, v in found.items() if k[0] == m.name)} / {n_all}" for m, _ in opened)
    print(f"| all | | {cells} |")
    cells = " | ".join(
        f"{np.percentile(times[m.name], 50):.1f} / {np.percentile(times[m.name], 99):.1f}" for m, _ in opened
    )
    print(f"| t p50 / p99 ms | | {cells} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
