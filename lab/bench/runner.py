"""Runs every method on the same pairs, the way the service calls the locator, and keeps per-pair metrics.

Each pair is generated once and handed to every method. Per method and pair, as in the service: the target is
prepared (``Locator.prepare``: what needs only the recognition image, done when the target arrives), then
located in the sorting image within the tracker's search box with the calibrations' scale hint
(``locate_prepared``). The matching time is the result's ``timings_ms["total"]``: the sorting-time path.
Methods that differ only in the robust estimator (orb-ransac / orb-prosac, imssp / imssp-ransac) share one
prepare and match stage per pair and each fit on their own (``share_key``): the same numbers as separate
runs, in less time. The order of the method groups rotates from pair to pair so that none always runs
first on a fresh pair.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

from tqdm import tqdm

from appliance.base.errors import GangueError
from appliance.locator import LocateResult, Locator, open_locator
from lab.bench.methods import Method
from lab.bench.metrics import PairMetrics, ScoredMatches, score_pair
from simulator.datasets import Pair, get_dataset, make_pair

log = logging.getLogger("lab.bench")

PairHook = Callable[[Pair, Method, LocateResult, PairMetrics], None]
Checkpoint = Callable[["BenchRun"], None]


@dataclass(frozen=True)
class PairRecord:
    method: str
    dataset: str
    level: str
    index: int
    metrics: PairMetrics
    scored: ScoredMatches
    prepare_ms: float
    # Process CPU time (every thread: ONNX Runtime's pool too) of the two stages, the sorting-time one as the
    # wall time's match stage plus this method's fit; NaN in a run saved before they were recorded.
    prepare_cpu_ms: float = math.nan
    locate_cpu_ms: float = math.nan


@dataclass
class BenchRun:
    methods: list[Method]  # those that ran
    datasets: list[str]
    pairs_per_level: int
    seed: int
    records: list[PairRecord] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)  # method -> why it could not run
    errors: int = 0  # locator calls that raised (recorded as not found)
    elapsed_s: float = 0.0
    generation_s: float = 0.0
    load_samples: list[float] = field(default_factory=list)  # 1-min load average, once per pair (shared CPU)

    def select(
        self, method: str | None = None, dataset: str | None = None, level: str | None = None
    ) -> list[PairRecord]:
        return [
            r
            for r in self.records
            if (method is None or r.method == method)
            and (dataset is None or r.dataset == dataset)
            and (level is None or r.level == level)
        ]


def open_methods(methods: Sequence[Method], strict: bool) -> tuple[list[tuple[Method, Locator]], dict[str, str]]:
    """Open and warm up each method's locator. strict: a method that cannot start is an error, else skipped."""
    opened: list[tuple[Method, Locator]] = []
    skipped: dict[str, str] = {}
    for m in methods:
        try:
            loc = open_locator(m.settings())
            loc.warm_up()
        except (GangueError, ValueError, OSError, RuntimeError) as exc:
            if strict:
                raise GangueError(f"bench method {m.name!r} cannot run: {exc}") from exc
            log.warning("bench method %s skipped: %s", m.name, exc)
            skipped[m.name] = str(exc)
            continue
        opened.append((m, loc))
    return opened, skipped


def share_key(method: Method, loc: Locator) -> str:
    """Methods with equal keys differ only in the robust estimator (RANSAC vs PROSAC): they see the same
    prepared target and match set, so the benchmark matches once and fits once per method. A backend that
    overrides ``locate_prepared`` gets a group of its own."""
    if type(loc).locate_prepared is not Locator.locate_prepared:
        return f"own:{method.name}"
    overrides = {k: dict(v) if isinstance(v, Mapping) else v for k, v in method.overrides.items()}
    geometry = overrides.pop("geometry", {})
    rest = {k: v for k, v in geometry.items() if k != "method"} if isinstance(geometry, dict) else geometry
    if rest:
        overrides["geometry"] = rest
    return json.dumps([method.backend, overrides], sort_keys=True, default=str)


@dataclass(frozen=True)
class Located:
    """One method's result on one pair and what each stage cost (wall and process CPU, ms)."""

    result: LocateResult
    prepare_ms: float
    prepare_cpu_ms: float
    locate_cpu_ms: float


def _cpu_ms(t0: float) -> float:
    return (time.process_time() - t0) * 1e3


def _locate_group(group: Sequence[tuple[Method, Locator]], pair: Pair) -> list[Located]:
    """Prepare and match with the group's first locator, then fit with each; as in the service, the
    matching time of each method is the shared match stage plus its own fit. The CPU time is the process's
    (ONNX Runtime's worker threads included) around each call, which all run in this thread."""
    lead = group[0][1]
    c0 = time.process_time()
    prepared = lead.prepare(pair.recognition, pair.recognition_outline, scale_hint=pair.scale_hint)
    prepare_cpu = _cpu_ms(c0)
    c0 = time.process_time()
    stage = lead.match_stage(prepared, pair.sorting, pair.search_box, pair.scale_hint)
    match_cpu = _cpu_ms(c0)
    out = []
    for _, loc in group:
        c0 = time.process_time()
        result = stage if isinstance(stage, LocateResult) else loc.fit_stage(prepared, pair.sorting, stage)
        if not result.found:  # as locate_prepared: not in the box, the rest of the image
            result = loc.search_elsewhere(prepared, pair.sorting, pair.search_box, pair.scale_hint, result)
        out.append(Located(result, prepared.prepare_ms, prepare_cpu, match_cpu + _cpu_ms(c0)))
    return out


def run_bench(
    methods: Sequence[Method],
    datasets: Sequence[str],
    pairs_per_level: int,
    seed: int = 0,
    *,
    strict: bool = False,
    progress: bool = True,
    on_pair: PairHook | None = None,
    resume: BenchRun | None = None,
    checkpoint: Checkpoint | None = None,
    checkpoint_every: int = 25,
    share_matching: bool = True,
) -> BenchRun:
    """Every (dataset, index, level) pair once, every method on it.

    resume: a partial run of the same methods and pairs (a checkpoint); its pairs are not run again.
    checkpoint: called with the run so far every checkpoint_every pairs (a long run survives being killed).
    share_matching: methods that differ only in the robust estimator share one match stage (see share_key).
    """
    if pairs_per_level < 1:
        raise GangueError(f"pairs per level must be >= 1, got {pairs_per_level}")
    t_start = time.perf_counter()
    ds_list = [get_dataset(d) for d in datasets]
    opened, skipped = open_methods(methods, strict)
    run = BenchRun([m for m, _ in opened], [d.name for d in ds_list], pairs_per_level, seed, skipped=skipped)
    done: set[tuple[str, str, int]] = set()
    base_elapsed = 0.0
    if resume is not None:
        same = (
            [m.name for m in resume.methods] == [m.name for m in run.methods]
            and resume.datasets == run.datasets
            and (resume.pairs_per_level, resume.seed) == (pairs_per_level, seed)
        )
        if not same:
            raise GangueError("cannot resume: the saved run has other methods, datasets, pairs per level or seed")
        run.records = list(resume.records)
        run.errors, run.generation_s = resume.errors, resume.generation_s
        run.load_samples = list(resume.load_samples)
        base_elapsed = resume.elapsed_s
        done = {(r.dataset, r.level, r.index) for r in resume.records}
    grouped: dict[str, list[tuple[Method, Locator]]] = {}
    for method, loc in opened:
        key = share_key(method, loc) if share_matching else f"own:{method.name}"
        grouped.setdefault(key, []).append((method, loc))
    groups = list(grouped.values())
    total = sum(len(d.levels) for d in ds_list) * pairs_per_level
    bar = tqdm(total=total, initial=len(done), unit="pair", desc="bench", disable=not progress, dynamic_ncols=True)
    turn = len(done)
    since_checkpoint = 0
    try:
        for ds in ds_list:
            for index in range(pairs_per_level):
                for level in ds.level_names:
                    if (ds.name, level, index) in done:
                        continue
                    bar.set_postfix_str(f"{ds.name} {level} #{index}", refresh=False)
                    t0 = time.perf_counter()
                    pair = make_pair(ds.name, level, index, seed)
                    run.generation_s += time.perf_counter() - t0
                    order = groups[turn % len(groups) :] + groups[: turn % len(groups)] if groups else []
                    turn += 1
                    for group in order:
                        try:
                            located = _locate_group(group, pair)
                        except Exception as exc:  # a backend bug on one pair must not end a long run
                            log.exception("%s failed on %s", "/".join(m.name for m, _ in group), pair.key)
                            run.errors += len(group)
                            miss = LocateResult(False, f"error: {type(exc).__name__}", None, None, None, 0, 0, (0, 0))
                            located = [Located(miss, 0.0, math.nan, math.nan)] * len(group)
                        for (method, _), done_pair in zip(group, located, strict=True):
                            result = done_pair.result
                            metrics, scored = score_pair(
                                result,
                                pair.homography,
                                pair.recognition_outline,
                                pair.truth,
                                pair.geometry,
                                absent=pair.target_absent,
                            )
                            run.records.append(
                                PairRecord(
                                    method.name,
                                    ds.name,
                                    level,
                                    index,
                                    metrics,
                                    scored,
                                    done_pair.prepare_ms,
                                    done_pair.prepare_cpu_ms,
                                    done_pair.locate_cpu_ms,
                                )
                            )
                            if on_pair is not None:
                                on_pair(pair, method, result, metrics)
                    bar.update(1)
                    run.load_samples.append(os.getloadavg()[0])
                    since_checkpoint += 1
                    if checkpoint is not None and since_checkpoint >= checkpoint_every:
                        run.elapsed_s = base_elapsed + time.perf_counter() - t_start
                        checkpoint(run)
                        since_checkpoint = 0
    finally:
        bar.close()
        run.elapsed_s = base_elapsed + time.perf_counter() - t_start
    # Records in method order, then dataset, level and index: the report reads them that way.
    rank = {m.name: i for i, m in enumerate(run.methods)}
    run.records.sort(key=lambda r: rank[r.method])
    return run
