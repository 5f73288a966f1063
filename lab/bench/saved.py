"""Saved benchmark runs (``gangue bench --save-run / --load-run / --resume``): the per-pair records as JSON.

A saved run is one JSON document, gzip-compressed when the file name ends in ``.gz`` (about 1 KB per pair
and method then): a format name and version, whether the run is partial (a checkpoint that ``--resume``
continues), the run's metadata and the run itself (methods with their settings overrides, datasets, pairs
per level, seed, every pair's metrics and scored putative matches, numpy arrays as lists). Floats that JSON
cannot hold (NaN, infinities) are written as the strings ``"NaN"``, ``"Infinity"`` and ``"-Infinity"``.
A run is written only to the path the user names; nothing has a default place inside the tree.
"""

from __future__ import annotations

import gzip
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from appliance.base.errors import GangueError
from lab.bench.methods import Method
from lab.bench.metrics import PairMetrics, ScoredMatches
from lab.bench.runner import BenchRun, PairRecord

FORMAT = "gangue-bench-run"
VERSION = 1
_PICKLE_PROTOCOL_2_PLUS = b"\x80"  # the first byte of every pickle since protocol 2


@dataclass
class SavedRun:
    run: BenchRun
    meta: dict[str, Any]
    partial: bool = False


def write_run(path: Path, run: BenchRun, meta: Mapping[str, Any], partial: bool) -> None:
    """Write atomically: a kill mid-write leaves the previous file (the last checkpoint) intact."""
    doc = {"format": FORMAT, "version": VERSION, "partial": partial, "meta": dict(meta), "run": run_to_json(run)}
    data = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(gzip.compress(data, 6) if path.suffix == ".gz" else data)
    tmp.replace(path)


def read_run(path: Path) -> SavedRun:
    """A run written by ``write_run``; anything else is refused with the reason."""
    path = Path(path)
    try:
        data = path.read_bytes()
        if path.suffix == ".gz":
            data = gzip.decompress(data)
    except (OSError, EOFError) as exc:
        raise GangueError(f"{path}: cannot read a saved bench run: {exc}") from exc
    if data.startswith(_PICKLE_PROTOCOL_2_PLUS):
        raise GangueError(
            f"{path}: a pickled bench run; saved runs are JSON now and pickles are not loaded "
            "(run the benchmark again with --save-run)"
        )
    try:
        doc = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise GangueError(f"{path}: not a saved bench run (JSON): {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise GangueError(f"{path}: not a saved bench run (no format {FORMAT!r})")
    if doc.get("version") != VERSION:
        raise GangueError(f"{path}: saved bench run format version {doc.get('version')!r}; this reads {VERSION}")
    try:
        return SavedRun(run_from_json(doc["run"]), dict(doc["meta"]), bool(doc.get("partial", False)))
    except (KeyError, TypeError, ValueError) as exc:
        raise GangueError(f"{path}: a damaged saved bench run: {type(exc).__name__}: {exc}") from exc


def _num(x: float | None) -> float | str | None:
    if x is None or math.isfinite(x):
        return x
    return "NaN" if math.isnan(x) else ("Infinity" if x > 0 else "-Infinity")


def _unnum(v: float | str | None) -> float | None:
    return None if v is None else float(v)  # float("NaN"), float("Infinity") parse


def _method_to_json(m: Method) -> dict[str, Any]:
    return {"name": m.name, "backend": m.backend, "description": m.description, "overrides": dict(m.overrides)}


def _metrics_to_json(m: PairMetrics) -> dict[str, Any]:
    return {
        "found": m.found,
        "reason": m.reason,
        "matches": m.matches,
        "final": m.final,
        "tp": m.tp,
        "tp_on_target": m.tp_on_target,
        "tp_putative": m.tp_putative,
        "n_p": m.n_p,
        "centre_error_mm": _num(m.centre_error_mm),
        "angle_error_deg": _num(m.angle_error_deg),
        "time_ms": _num(m.time_ms),
        "absent": m.absent,
    }


def _metrics_from_json(d: Mapping[str, Any]) -> PairMetrics:
    time_ms = _unnum(d["time_ms"])
    return PairMetrics(
        found=bool(d["found"]),
        reason=d["reason"],
        matches=int(d["matches"]),
        final=int(d["final"]),
        tp=int(d["tp"]),
        tp_on_target=int(d["tp_on_target"]),
        tp_putative=int(d["tp_putative"]),
        n_p=None if d["n_p"] is None else int(d["n_p"]),
        centre_error_mm=_unnum(d["centre_error_mm"]),
        angle_error_deg=_unnum(d["angle_error_deg"]),
        time_ms=math.nan if time_ms is None else time_ms,
        absent=bool(d.get("absent", False)),  # a record may leave it out: the target was there
    )


def _record_to_json(r: PairRecord) -> dict[str, Any]:
    s = r.scored
    return {
        "method": r.method,
        "dataset": r.dataset,
        "level": r.level,
        "index": r.index,
        "prepare_ms": _num(r.prepare_ms),
        "prepare_cpu_ms": _num(r.prepare_cpu_ms),
        "locate_cpu_ms": _num(r.locate_cpu_ms),
        "metrics": _metrics_to_json(r.metrics),
        # float32 scores as the float64 values they equal: the round trip is exact.
        "scores": [_num(v) for v in np.asarray(s.scores, dtype=np.float32).tolist()],
        "correct": np.asarray(s.correct, dtype=np.uint8).tolist(),
        "correct_on_target": np.asarray(s.correct_on_target, dtype=np.uint8).tolist(),
        "n_p": s.n_p,
    }


def _record_from_json(d: Mapping[str, Any]) -> PairRecord:
    scored = ScoredMatches(
        np.asarray([_unnum(v) for v in d["scores"]], dtype=np.float32).reshape(-1),
        np.asarray(d["correct"], dtype=bool).reshape(-1),
        np.asarray(d["correct_on_target"], dtype=bool).reshape(-1),
        int(d["n_p"]),
    )
    prepare_ms = _unnum(d["prepare_ms"])
    cpu = [_unnum(d.get(k)) for k in ("prepare_cpu_ms", "locate_cpu_ms")]  # absent in runs saved without them
    return PairRecord(
        str(d["method"]),
        str(d["dataset"]),
        str(d["level"]),
        int(d["index"]),
        _metrics_from_json(d["metrics"]),
        scored,
        math.nan if prepare_ms is None else prepare_ms,
        *(math.nan if v is None else v for v in cpu),
    )


def run_to_json(run: BenchRun) -> dict[str, Any]:
    return {
        "methods": [_method_to_json(m) for m in run.methods],
        "datasets": list(run.datasets),
        "pairs_per_level": run.pairs_per_level,
        "seed": run.seed,
        "records": [_record_to_json(r) for r in run.records],
        "skipped": dict(run.skipped),
        "errors": run.errors,
        "elapsed_s": run.elapsed_s,
        "generation_s": run.generation_s,
        "load_samples": list(run.load_samples),
    }


def run_from_json(d: Mapping[str, Any]) -> BenchRun:
    methods = [Method(m["name"], m["backend"], m["description"], dict(m["overrides"])) for m in d["methods"]]
    return BenchRun(
        methods,
        [str(x) for x in d["datasets"]],
        int(d["pairs_per_level"]),
        int(d["seed"]),
        records=[_record_from_json(r) for r in d["records"]],
        skipped={str(k): str(v) for k, v in d["skipped"].items()},
        errors=int(d["errors"]),
        elapsed_s=float(d["elapsed_s"]),
        generation_s=float(d["generation_s"]),
        load_samples=[float(x) for x in d["load_samples"]],
    )
