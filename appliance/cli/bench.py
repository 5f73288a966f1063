"""``gangue bench``: the matching benchmark of lab/bench on the simulated datasets."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_bench(args: argparse.Namespace) -> int:
    from lab.bench.command import BenchOptions, run

    options = BenchOptions(
        quick=args.quick,
        methods=args.methods,
        datasets=args.datasets,
        json_path=args.json,
        plots_dir=args.plots,
        markdown_path=args.markdown,
        pairs=args.pairs,
        seed=args.seed,
        progress=not args.quiet,
        save_run=args.save_run,
        load_run=args.load_run,
        resume=args.resume,
        stage_speed=not args.no_stage_speed,
        stages_only=args.stages_only,
        variants=args.variant,
        compare=args.compare,
        throughput=args.throughput,
    )
    return run(options)


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    bench = subparsers.add_parser(
        "bench", help="benchmark the matching methods on the simulated GD-OT/ST/RT/CX datasets (the seed's tables)"
    )
    bench.add_argument("--quick", action="store_true", help="a few pairs per level (CI) instead of the full 200")
    bench.add_argument("--methods", nargs="+", help="methods by name (default: every available one)")
    bench.add_argument(
        "--datasets",
        nargs="+",
        help="GD-OT, GD-ST, GD-RT, GD-CX (default: all four); GD-PH: held-out photo surfaces; GD-SL, GD-OC, GD-LA, "
        "GD-DU: the harder levels (NAME-HO: their held-out splits)",
    )
    bench.add_argument("--json", type=Path, help="write every table, the P-R curves and the run's metadata as JSON")
    bench.add_argument("--plots", type=Path, help="write P-R curves and match pictures (PNG) into this folder")
    bench.add_argument("--markdown", type=Path, help="write the results file (machine, date, command, tables)")
    bench.add_argument("--pairs", type=int, default=None, help="pairs per level (overrides --quick)")
    bench.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    bench.add_argument("--quiet", action="store_true", help="no progress bar")
    bench.add_argument(
        "--save-run", type=Path, help="keep the per-pair records (JSON, .gz: compressed; checkpointed every 25 pairs)"
    )
    bench.add_argument("--resume", action="store_true", help="continue the interrupted run checkpointed in --save-run")
    bench.add_argument(
        "--load-run", type=Path, nargs="+", help="re-render the tables/JSON/plots of saved runs, merged (no matching)"
    )
    bench.add_argument(
        "--stages-only",
        action="store_true",
        help="only time the single-stage targets (improved MSRCR on 455 x 360 and 640 x 480), no matching",
    )
    bench.add_argument("--no-stage-speed", action="store_true", help="skip the single-stage timings after the matching")
    bench.add_argument(
        "--variant",
        action="append",
        metavar="NAME=JSON",
        help="benchmark locator settings overrides as a method (imssp unless it names a backend); repeatable",
    )
    bench.add_argument(
        "--throughput",
        action="store_true",
        help="report CPU per target of prepare and locate (p50, p99) beside the wall times; no shared match stage",
    )
    bench.add_argument(
        "--compare", type=Path, nargs=2, metavar=("A", "B"), help="compare two saved runs level by level (no matching)"
    )
    bench.set_defaults(func=cmd_bench)
