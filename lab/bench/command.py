"""``gangue bench``: run the benchmark, print the tables, optionally write JSON, Markdown and PNG plots."""

from __future__ import annotations

import datetime as _dt
import statistics
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from appliance.base.errors import GangueError
from appliance.base.machine import machine_info
from appliance.locator import LocateResult
from lab.bench import report, stages, throughput
from lab.bench.compare import compare_runs
from lab.bench.methods import Method, available_methods, parse_variant, resolve_methods
from lab.bench.metrics import PairMetrics
from lab.bench.runner import BenchRun, run_bench
from lab.bench.saved import read_run, write_run
from simulator.datasets import DATASETS, Pair, get_dataset, pairs_per_level
from simulator.photos import PhotosMissing, validation_photos


@dataclass(frozen=True)
class BenchOptions:
    quick: bool = False
    methods: Sequence[str] | None = None
    datasets: Sequence[str] | None = None
    json_path: Path | None = None
    plots_dir: Path | None = None
    markdown_path: Path | None = None
    pairs: int | None = None  # per level; default from --quick
    seed: int = 0
    progress: bool = True
    save_run: Path | None = None  # keep the per-pair records (JSON, lab/bench/saved.py) to re-render the reports
    # Re-render the reports of saved runs instead of running one; several runs of the same pairs (same
    # datasets, pairs per level and seed) merge into one table, e.g. methods run in parallel processes.
    load_run: Sequence[Path] | None = None
    resume: bool = False  # continue the partial run checkpointed in save_run (same command otherwise)
    pictures_per_dataset: int = 2  # match pictures per method and dataset (first and last level, pair 0)
    stage_speed: bool = True  # time the single-stage targets (improved MSRCR) after the matching
    stages_only: bool = False  # only those (no matching benchmark)
    # NAME=JSON locator settings overrides benchmarked as methods of their own, each matching alone so that
    # their stage timings compare (printed after the tables).
    variants: Sequence[str] | None = None
    compare: Sequence[Path] | None = None  # two saved runs of the same pairs compared level by level (no matching)
    # CPU seconds per target of both stages (lab/bench/throughput.py) in the tables, the JSON and the results
    # file; each method then prepares and matches on its own (no shared match stage), so its CPU is its own.
    throughput: bool = False


def _datasets(names: Sequence[str] | None) -> list[str]:
    if not names:
        return list(DATASETS)
    flat = [n.strip() for item in names for n in item.split(",") if n.strip()]
    out: list[str] = []
    for n in flat:
        try:
            ds = get_dataset(n)
        except KeyError as exc:
            raise GangueError(str(exc.args[0])) from None
        if any(lv.photo for lv in ds.levels):
            try:  # before the first pair, not as a traceback in the middle of a run
                validation_photos()
            except PhotosMissing as exc:
                raise GangueError(str(exc)) from None
        name = ds.name
        if name not in out:
            out.append(name)
    return out


def _methods(names: Sequence[str] | None) -> list[Method]:
    try:
        return resolve_methods(names)
    except KeyError as exc:
        raise GangueError(str(exc.args[0])) from None


def _with_variants(methods: list[Method], variants: Sequence[str]) -> list[Method]:
    out = list(methods)
    for text in variants:
        try:
            variant = parse_variant(text)
        except ValueError as exc:
            raise GangueError(str(exc)) from None
        if any(m.name == variant.name for m in out):
            raise GangueError(f"variant {variant.name}: a method of that name is benchmarked already")
        out.append(variant)
    return out


def load_runs(paths: Sequence[Path]) -> tuple[BenchRun, dict[str, Any]]:
    """Saved runs (``--save-run``) merged into one: they must cover the same pairs, and a method may appear
    in only one of them."""
    runs: list[tuple[BenchRun, dict[str, Any]]] = []
    for path in paths:
        saved = read_run(Path(path))
        runs.append((saved.run, saved.meta))
    first, meta = runs[0]
    merged = BenchRun(
        list(first.methods),
        list(first.datasets),
        first.pairs_per_level,
        first.seed,
        records=list(first.records),
        skipped=dict(first.skipped),
        errors=first.errors,
        elapsed_s=first.elapsed_s,
        generation_s=first.generation_s,
        load_samples=list(first.load_samples),
    )
    commands = [meta["command"]]
    for path, (other, other_meta) in zip(paths[1:], runs[1:], strict=True):
        if (other.datasets, other.pairs_per_level, other.seed) != (first.datasets, first.pairs_per_level, first.seed):
            raise GangueError(f"{path}: not the same pairs as {paths[0]} (datasets, pairs per level, seed differ)")
        clash = {m.name for m in other.methods} & {m.name for m in merged.methods}
        if clash:
            raise GangueError(f"{path}: methods already in an earlier run: {', '.join(sorted(clash))}")
        merged.methods.extend(other.methods)
        merged.records.extend(other.records)
        merged.skipped.update(other.skipped)
        merged.errors += other.errors
        merged.elapsed_s = max(merged.elapsed_s, other.elapsed_s)
        merged.load_samples.extend(other.load_samples)
        commands.append(other_meta["command"])
    if len(runs) > 1:
        meta["command"] = " ; ".join(commands) + "  (separate runs of the same pairs, merged by --load-run)"
        meta["methods"] = [m.name for m in merged.methods]
        meta["merged_runs"] = [m for _, m in runs]
    return merged, meta


def run(options: BenchOptions, argv: Sequence[str] | None = None) -> int:
    if options.stages_only:
        return _stages_only(options, argv)
    if options.compare:
        if len(options.compare) != 2:
            raise GangueError("--compare takes two saved runs: A B")
        print(compare_runs(options.compare[0], options.compare[1], options.methods), end="")
        return 0
    if options.load_run:
        saved_run, meta = load_runs(options.load_run)
        meta["rendered_by"] = report.command_line(argv)
        return _outputs(options, saved_run, meta)
    datasets = _datasets(options.datasets)
    variants = list(options.variants or [])
    named = bool(options.methods or variants)  # else every available method
    methods = _with_variants(_methods(options.methods) if options.methods or not variants else [], variants)
    pairs = options.pairs if options.pairs is not None else pairs_per_level(options.quick)
    started = _dt.datetime.now(_dt.UTC)
    load_start = report.load_average()

    # A few match pictures: pair 0 of the first and last level of each dataset, every method.
    picture_levels: set[tuple[str, str]] = set()
    for d in datasets:
        names = get_dataset(d).level_names
        picture_levels.update((d, n) for n in [names[0], names[-1]][: options.pictures_per_dataset])
    pictures: list[Path] = []

    stage_ms: dict[str, dict[str, list[float]]] = {}  # method -> stage -> ms per pair (printed for variants)

    def on_pair(pair: Pair, method: Method, result: LocateResult, metrics: PairMetrics) -> None:
        for key, ms in result.timings_ms.items():
            stage_ms.setdefault(method.name, {}).setdefault(key, []).append(ms)
        if options.plots_dir is None or pair.scene.index != 0:
            return
        if (pair.scene.dataset, pair.scene.level) not in picture_levels:
            return
        path = options.plots_dir / "matches" / f"{method.name}_{pair.scene.dataset}_{pair.scene.level}.png"
        report.write_png(path, report.match_picture(pair, method.name, result, metrics))
        pictures.append(path)

    command = report.command_line(argv)
    resume: BenchRun | None = None
    resumed_by: list[str] = []
    if options.resume:
        if options.save_run is None or not options.save_run.is_file():
            raise GangueError("--resume needs --save-run FILE naming the checkpoint of the interrupted run")
        saved = read_run(options.save_run)
        if not saved.partial:
            raise GangueError(f"{options.save_run}: that run is complete; re-render it with --load-run")
        resume, old = saved.run, saved.meta
        if not named:
            # The saved run's methods, not today's registry (a backend registered since would not resume);
            # a variant, which has no preset, by its saved settings.
            known = available_methods()
            methods = [known.get(m.name, m) for m in resume.methods]
        started = _dt.datetime.fromisoformat(old["date"])
        load_start = old["load_average_start"]
        resumed_by = [*old.get("resumed_by", []), command]
        command = old["command"]

    extra: dict[str, Any] = {}  # what is measured after the matching (the stage speeds)

    def save(run_so_far: BenchRun, partial: bool) -> None:
        if options.save_run is None:
            return
        meta = report.run_meta(run_so_far, command, started, load_start) | extra
        if resumed_by:
            meta["resumed_by"] = resumed_by
        write_run(options.save_run, run_so_far, meta, partial)

    # Explicitly named methods must run; of the default (every registered one) those that cannot start are
    # skipped with the reason printed.
    result = run_bench(
        methods,
        datasets,
        pairs,
        options.seed,
        strict=named or resume is not None,
        progress=options.progress,
        on_pair=on_pair,
        resume=resume,
        checkpoint=lambda r: save(r, partial=True),
        share_matching=not variants and not options.throughput,
    )
    if not result.methods:
        raise GangueError("no bench method could run: " + "; ".join(f"{k}: {v}" for k, v in result.skipped.items()))
    if options.stage_speed:
        extra["stage_speed"] = stages.to_json(stages.measure_enhance())
    meta = report.run_meta(result, command, started, load_start) | extra
    if resumed_by:
        meta["resumed_by"] = resumed_by
    save(result, partial=False)
    rc = _outputs(options, result, meta)
    if variants:
        print(stage_timings(result, stage_ms), end="")
    if options.plots_dir is not None:
        print(f"wrote {len(pictures)} match pictures under {options.plots_dir / 'matches'}")
    sys.stdout.flush()
    return rc


def _outputs(options: BenchOptions, result: BenchRun, meta: dict[str, Any]) -> int:
    """Print the tables; write the JSON, the results file and the P-R and latency plots where asked."""
    text = report.format_report(result)
    cpu_rows = throughput.rows(result, meta["machine"].get("nproc")) if options.throughput else None
    if cpu_rows is not None:
        text += f"\n### CPU per target\n\n{throughput.format_table(cpu_rows)}\n{throughput.NOTE}\n"
    if meta.get("stage_speed"):
        text += f"\n### Stage speed\n\n{stages.format_table(meta['stage_speed'])}\n{STAGE_NOTE}\n"
    print(text, end="")
    print(
        f"({len(result.datasets)} datasets, {result.pairs_per_level} pairs per level, {len(result.methods)} "
        f"methods; {meta['elapsed_s']:.0f} s, of which pair generation {meta['generation_s']:.0f} s)"
    )
    print(f"machine: {report.machine_line(meta['machine'])}")
    doc = report.to_json(result, meta)
    if cpu_rows is not None:
        doc["throughput"] = {"note": throughput.NOTE, "methods": cpu_rows}
    if options.json_path is not None:
        report.write_json(options.json_path, doc)
        print(f"wrote {options.json_path}")
    if options.markdown_path is not None:
        report.write_results(options.markdown_path, report.markdown_results(text, meta, report.summary_table(result)))
        print(f"wrote {options.markdown_path}")
    if options.plots_dir is not None:
        for path in report.write_plots(doc, options.plots_dir):
            print(f"wrote {path}")
    return 0


def stage_timings(result: BenchRun, stage_ms: dict[str, dict[str, list[float]]]) -> str:
    """Each method's prepare and locate stages, p50 ms over the pairs run in this process."""
    lines = []
    for m in result.methods:
        prepare = [r.prepare_ms for r in result.select(method=m.name)]
        parts = " ".join(f"{k} {statistics.median(v):.1f}" for k, v in stage_ms.get(m.name, {}).items())
        lines.append(f"{m.name}: prepare {statistics.median(prepare):.1f}, {parts} (p50 ms)")
    return "\n".join(lines) + "\n"


STAGE_NOTE = (
    "Single stages timed alone after the matching (lab/bench/stages.py): the improved MSRCR at the "
    "appliance's settings on the benchmark's own images; a target is met when the median is within it."
)


def _stages_only(options: BenchOptions, argv: Sequence[str] | None) -> int:
    """``--stages-only``: the stage speeds alone (a new sorter's CPU checked in seconds)."""
    started = _dt.datetime.now(_dt.UTC)
    rows = stages.to_json(stages.measure_enhance())
    print(stages.format_table(rows), end="")
    print(STAGE_NOTE)
    machine = machine_info()
    print(f"machine: {report.machine_line(machine)}")
    if options.json_path is not None:
        meta = {
            "command": report.command_line(argv),
            "date": started.isoformat(timespec="seconds"),
            "machine": machine,
            "load_average_end": report.load_average(),
        }
        report.write_json(options.json_path, {"meta": meta, "stage_speed": rows})
        print(f"wrote {options.json_path}")
    return 0
