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


def _save(paths: list[Path], methods: list[str], pairs: int = 1) -> None:
    """One run of ``methods`` on GD-OT, saved under each of ``paths``."""
    run = run_bench([get_method(m) for m in methods], ["GD-OT"], pairs, seed=0, progress=False)
    meta = {"command": f"gangue bench --methods {' '.join(methods)}"}
    for path in paths:
        write_run(path, run, meta, partial=False)


@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Saved runs the tests merge, run once for the module: prosac.json and prosac-again.json (orb-prosac,
    1 pair per level), ransac.json (orb-ransac, 1 pair), ransac-2.json (orb-ransac, 2 pairs)."""
    d = tmp_path_factory.mktemp("runs")
    _save([d / "prosac.json", d / "prosac-again.json"], ["orb-prosac"])
    _save([d / "ransac.json"], ["orb-ransac"])
    _save([d / "ransac-2.json"], ["orb-ransac"], pairs=2)
    return d


def test_merge_keeps_every_record_and_method(saved: Path) -> None:
    merged, meta = load_runs([saved / "prosac.json", saved / "ransac.json"])
    assert [m.name for m in merged.methods] == ["orb-prosac", "orb-ransac"]
    assert len(merged.records) == 2 * 4  # GD-OT has 4 levels, 1 pair each, per method
    assert {r.method for r in merged.records} == {"orb-prosac", "orb-ransac"}
    assert "orb-prosac" in meta["command"] and "orb-ransac" in meta["command"]
    table = report.summary_table(merged)
    assert "orb-prosac" in table and "orb-ransac" in table


def test_merge_refuses_different_pairs_and_duplicate_methods(saved: Path) -> None:
    with pytest.raises(GangueError, match="already in an earlier run"):
        load_runs([saved / "prosac.json", saved / "prosac-again.json"])
    with pytest.raises(GangueError, match="not the same pairs"):
        load_runs([saved / "prosac.json", saved / "ransac-2.json"])
