"""Compare two saved benchmark runs (``gangue bench --save-run``) of the same pairs level by level: precision,
recall, found and localized before -> after for one method, and with ``--changed`` the pairs whose found or
localized outcome differs. What the README's "against session N's run on the same pairs" sentences come from.

    python tools/compare_runs.py docs/bench-runs/imssp-s22-full-200.pkl.gz \\
        docs/bench-runs/imssp-s23-full-200.pkl.gz --method imssp --changed
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lab.bench.command import load_runs  # noqa: E402
from lab.bench.metrics import PairMetrics, summarise  # noqa: E402
from lab.bench.runner import BenchRun  # noqa: E402

Key = tuple[str, str, int]  # dataset, level, pair index


def _pairs(run: BenchRun, method: str) -> dict[Key, PairMetrics]:
    return {(r.dataset, r.level, r.index): r.metrics for r in run.records if r.method == method}


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--method", default="imssp", help="the method compared (default imssp)")
    ap.add_argument("--changed", action="store_true", help="also list the pairs whose found / localized differ")
    args = ap.parse_args(argv)

    (before, _), (after, _) = load_runs([args.before]), load_runs([args.after])
    a, b = _pairs(before, args.method), _pairs(after, args.method)
    for path, got in ((args.before, a), (args.after, b)):
        if not got:
            ap.error(f"{path}: no pairs of method {args.method!r}")
    common = [k for k in b if k in a]  # in the after run's order: the datasets and levels as run
    if not common:
        ap.error("the two runs share no pairs")
    levels = list(dict.fromkeys((ds, lv) for ds, lv, _ in common))
    print(f"{args.method}: {len(common)} pairs in both ({len(a)} / {len(b)} in each)")
    print("| dataset | level | pairs | P % | R % | found | localized |")
    print("|---|---|--:|--:|--:|--:|--:|")
    rows = [(f"{ds} | {lv}", [k for k in common if k[:2] == (ds, lv)]) for ds, lv in levels] + [("all |", common)]
    for name, keys in rows:
        sa, sb = summarise([a[k] for k in keys]), summarise([b[k] for k in keys])
        found = f"{sum(a[k].found for k in keys)} -> {sum(b[k].found for k in keys)}"
        loc = f"{sum(a[k].success for k in keys)} -> {sum(b[k].success for k in keys)}"
        print(
            f"| {name} | {len(keys)} | {_pct(sa.precision)} -> {_pct(sb.precision)} | "
            f"{_pct(sa.recall)} -> {_pct(sb.recall)} | {found} | {loc} |"
        )
    if args.changed:
        changed = [k for k in common if (a[k].found, a[k].success) != (b[k].found, b[k].success)]
        print(f"\n{len(changed)} of {len(common)} pairs changed found / localized")
        for ds, lv, i in changed:
            ma, mb = a[(ds, lv, i)], b[(ds, lv, i)]
            print(
                f"  {ds} {lv} pair {i}: found {ma.found} -> {mb.found} ({ma.reason} -> {mb.reason}), "
                f"localized {ma.success} -> {mb.success}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
