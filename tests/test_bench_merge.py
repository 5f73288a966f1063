"""Saved benchmark runs of the same pairs merge into one table (methods run in parallel processes)."""

from __future__ import annotations

from pathlib import Path

import pytest

from appliance.base.errors import GangueError
from lab.bench import report
from lab.bench.command import load_runs
from lab.bench.methods import get_method
from lab.bench.runner import run_bench
from lab.bench.saved import write_run


def _save(path: Path, methods: list[str], pairs: int = 1) -> None:
    run = run_bench([get_method(m) for m in methods], ["GD-OT"], pairs, seed=0, progress=False)
    meta = {"command": f"gangue bench --methods {' '.join(methods)}"}
    write_run(path, run, meta, partial=False)


def test_merge_keeps_every_record_and_method(tmp_path: Path) -> None:
    _save(tmp_path / "a.json", ["orb-prosac"])
    _save(tmp_path / "b.json", ["orb-ransac"])
    merged, meta = load_runs([tmp_path / "a.json", tmp_path / "b.json"])
    assert [m.name for m in merged.methods] == ["orb-prosac", "orb-ransac"]
    assert len(merged.records) == 2 * 4  # GD-OT has 4 levels, 1 pair each, per method
    assert {r.method for r in merged.records} == {"orb-prosac", "orb-ransac"}
    assert "orb-prosac" in meta["command"] and "orb-ransac" in meta["command"]
    table = report.summary_table(merged)
    assert "orb-prosac" in table and "orb-ransac" in table


def test_merge_refuses_different_pairs_and_duplicate_methods(tmp_path: Path) -> None:
    _save(tmp_path / "a.json", ["orb-prosac"])
    _save(tmp_path / "b.json", ["orb-prosac"])
    _save(tmp_path / "c.json", ["orb-ransac"], pairs=2)
    with pytest.raises(GangueError, match="already in an earlier run"):
        load_runs([tmp_path / "a.json", tmp_path / "b.json"])
    with pytest.raises(GangueError, match="not the same pairs"):
        load_runs([tmp_path / "a.json", tmp_path / "c.json"])
