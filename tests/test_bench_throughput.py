"""``gangue bench --throughput``: CPU per target of both stages, recorded per pair, reported per method."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from lab.bench import throughput
from lab.bench.methods import get_method
from lab.bench.runner import run_bench
from lab.bench.saved import read_run, run_from_json, run_to_json, write_run
from tests.test_bench import gangue

CORES = os.cpu_count() or 1
SLACK_MS = 2.0  # the CPU clock is read just outside the call whose wall time the locator measures inside


def test_each_pair_records_the_cpu_of_both_stages() -> None:
    run = run_bench([get_method("orb-prosac")], ["GD-OT"], 1, progress=False, share_matching=False)
    assert len(run.records) == 4
    for r in run.records:
        assert r.prepare_cpu_ms > 0 and r.locate_cpu_ms > 0
        # Process CPU cannot exceed the elapsed time times the cores that ran it.
        assert r.prepare_cpu_ms <= r.prepare_ms * CORES + SLACK_MS
        assert r.locate_cpu_ms <= r.metrics.time_ms * CORES + SLACK_MS
    (row,) = throughput.rows(run)
    assert row["method"] == "orb-prosac" and row["pairs"] == 4 and row["cores"] == CORES
    for key, _ in throughput.FIELDS:
        assert 0 < row[key]["p50_ms"] <= row[key]["p99_ms"]
    total = row["total_cpu"]["mean_ms"]
    assert math.isclose(total, row["prepare_cpu"]["mean_ms"] + row["locate_cpu"]["mean_ms"], abs_tol=0.02)
    assert row["cpu_bound_targets_per_s"] == round(CORES * 1e3 / total, 1)
    table = throughput.format_table([row])
    assert table.splitlines()[0].startswith("| method | pairs | prep CPU p50 ms | prep CPU p99 ms |")
    assert "| orb-prosac | 4 |" in table


def test_the_cpu_times_survive_a_saved_run(tmp_path: Path) -> None:
    run = run_bench([get_method("orb-prosac")], ["GD-OT"], 1, progress=False)
    write_run(tmp_path / "run.json", run, {"command": "test"}, partial=False)
    back = read_run(tmp_path / "run.json").run
    assert [(r.prepare_cpu_ms, r.locate_cpu_ms) for r in back.records] == [
        (r.prepare_cpu_ms, r.locate_cpu_ms) for r in run.records
    ]
    # A run saved before the CPU was recorded loads with NaN, and its rows say nothing rather than 0.
    doc = run_to_json(run)
    for record in doc["records"]:
        del record["prepare_cpu_ms"], record["locate_cpu_ms"]
    old = run_from_json(doc)
    assert all(math.isnan(r.prepare_cpu_ms) and math.isnan(r.locate_cpu_ms) for r in old.records)
    (row,) = throughput.rows(old)
    assert row["prepare_cpu"]["p50_ms"] is None and row["cpu_bound_targets_per_s"] is None
    assert row["prepare_wall"]["p50_ms"] == throughput.rows(run)[0]["prepare_wall"]["p50_ms"]


def test_bench_throughput_command(tmp_path: Path) -> None:
    out = gangue(
        "bench",
        "--pairs",
        "1",
        "--methods",
        "orb-prosac",
        "akaze-prosac",
        "--datasets",
        "GD-OT",
        "--quiet",
        "--no-stage-speed",
        "--throughput",
        "--json",
        str(tmp_path / "r.json"),
        "--markdown",
        str(tmp_path / "r.md"),
    )
    assert out.returncode == 0, out.stderr
    assert "### CPU per target" in out.stdout and "total CPU p99 ms" in out.stdout
    doc = json.loads((tmp_path / "r.json").read_text())
    rows = doc["throughput"]["methods"]
    assert [r["method"] for r in rows] == ["orb-prosac", "akaze-prosac"]
    for r in rows:
        assert r["pairs"] == 4 and r["prepare_cpu"]["p50_ms"] > 0 and r["locate_cpu"]["p99_ms"] > 0
    assert "### CPU per target" in (tmp_path / "r.md").read_text()
