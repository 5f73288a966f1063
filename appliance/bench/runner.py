"""Runs every method on the same pairs, the way the service calls the locator, and keeps per-pair metrics.

Each pair is generated once and handed to every method. Per method and pair, as in the service: the target is
prepared (``Locator.prepare``: what needs only the recognition image, done when the target arrives), then
located in the sorting image within the tracker's search box with the calibrations' scale hint
(``locate_prepared``). The matching time is the result's ``timings_ms["total"]``: the sorting-time path.
The order of the methods rotates from pair to pair so that none always runs first on a fresh pair.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from tqdm import tqdm

from appliance.bench.methods import Method
from appliance.bench.metrics import PairMetrics, ScoredMatches, score_pair
from appliance.errors import GangueError
from appliance.locator import LocateResult, Locator, open_locator
from simulator.datasets import Pair, get_dataset, make_pair

log = logging.getLogger("appliance.bench")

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


def _locate(loc: Locator, pair: Pair) -> tuple[LocateResult, float]:
    prepared = loc.prepare(pair.recognition, pair.recognition_outline)
    result = loc.locate_prepared(prepared, pair.sorting, pair.search_box, pair.scale_hint)
    return result, prepared.prepare_ms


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
) -> BenchRun:
    """Every (dataset, index, level) pair once, every method on it.

    resume: a partial run of the same methods and pairs (a checkpoint); its pairs are not run again.
    checkpoint: called with the run so far every checkpoint_every pairs (a long run survives being killed).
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
        run.load_samples = list(getattr(resume, "load_samples", []))
        base_elapsed = resume.elapsed_s
        done = {(r.dataset, r.level, r.index) for r in resume.records}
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
                    order = opened[turn % len(opened) :] + opened[: turn % len(opened)] if opened else []
                    turn += 1
                    for method, loc in order:
                        try:
                            result, prepare_ms = _locate(loc, pair)
                        except Exception as exc:  # a backend bug on one pair must not end a long run
                            log.exception("%s failed on %s", method.name, pair.key)
                            run.errors += 1
                            result = LocateResult(False, f"error: {type(exc).__name__}", None, None, None, 0, 0, (0, 0))
                            prepare_ms = 0.0
                        metrics, scored = score_pair(
                            result, pair.homography, pair.recognition_outline, pair.truth, pair.geometry
                        )
                        run.records.append(PairRecord(method.name, ds.name, level, index, metrics, scored, prepare_ms))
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
