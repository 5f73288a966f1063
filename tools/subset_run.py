"""Cut a saved benchmark run (``gangue bench --save-run``) down to some datasets, methods and the first
pairs of each level, optionally renaming its methods, so it can be re-rendered or merged with a newer run
of the same pairs by ``gangue bench --load-run``: a before/after table on identical pairs without
running the old code again.

    python tools/subset_run.py docs/bench-runs/full-200.pkl.gz /tmp/before.pkl.gz \\
        --datasets GD-RT --pairs 50 --methods imssp imssp-nomsrcr --suffix @before
    gangue bench --load-run /tmp/before.pkl.gz /tmp/after.pkl.gz --markdown out.md
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import pickle
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lab.bench.command import load_runs  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("source", type=Path)
    ap.add_argument("out", type=Path, help="the cut run (.gz: compressed)")
    ap.add_argument("--datasets", nargs="+", help="keep these datasets (default: all of the source)")
    ap.add_argument("--methods", nargs="+", help="keep these methods (default: all of the source)")
    ap.add_argument("--pairs", type=int, help="keep the first N pairs of every level (default: all)")
    ap.add_argument("--suffix", default="", help="append this to every method name (e.g. @before)")
    args = ap.parse_args(argv)

    run, meta = load_runs([args.source])
    run_pairs = len({(r.dataset, r.level, r.index) for r in run.records})
    datasets = args.datasets or run.datasets
    methods = args.methods or [m.name for m in run.methods]
    unknown = sorted(set(datasets) - set(run.datasets)) + sorted(set(methods) - {m.name for m in run.methods})
    if unknown:
        ap.error(f"not in {args.source}: {', '.join(unknown)}")
    pairs = args.pairs or run.pairs_per_level
    if not 1 <= pairs <= run.pairs_per_level:
        ap.error(f"--pairs must be in 1..{run.pairs_per_level}")
    records = [
        dataclasses.replace(r, method=r.method + args.suffix)
        for r in run.records
        if r.dataset in datasets and r.method in methods and r.index < pairs
    ]
    run.methods = [dataclasses.replace(m, name=m.name + args.suffix) for m in run.methods if m.name in methods]
    run.datasets = [d for d in run.datasets if d in datasets]
    run.pairs_per_level = pairs
    run.records = records
    meta = dict(meta)
    cut = f"python tools/subset_run.py {args.source} ... --pairs {pairs} --suffix {args.suffix!r}"
    meta["command"] = f"{meta['command']}  (cut by {cut})"
    meta["methods"] = [m.name for m in run.methods]
    meta["datasets"] = run.datasets
    meta["pairs_per_level"] = pairs
    meta["pairs"] = len({(r.dataset, r.level, r.index) for r in records})
    # Load and times stay those of the whole source run: per-pair samples cannot be cut out honestly.
    meta["cut_from"] = {"path": str(args.source), "pairs": run_pairs, "elapsed_s": meta.get("elapsed_s")}
    data = pickle.dumps({"run": run, "meta": meta, "partial": False})
    args.out.write_bytes(gzip.compress(data) if args.out.suffix == ".gz" else data)
    print(f"wrote {args.out}: {len(records)} records, {len(run.methods)} methods, {pairs} pairs per level")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
