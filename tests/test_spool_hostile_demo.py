"""Hostile files dropped into a running ``gangue demo --state-dir D``'s spool, against a clean run of the same
seed: each hostile pair refused with a reason in failed/ that names what is wrong, nothing left in claimed/
or the inbox, the demo's own targets located as without them, and peak RSS at most 1.5 times the clean
run's. The figures: ``python tools/spool_hostile_demo.py``.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from hostile_demo import DemoRun, hostile_waves, left_over, release, run_demo_process, stray_outcomes, wrong_refusals
from spool_hostile_cases import CASES, LIVE_CASES

pytestmark = pytest.mark.slow

TARGETS = 10
SEED = 3
MAX_RSS_RATIO = 1.5
# While ~280 refusals are handled on a loaded 2-core machine, one target may miss its encoder window
# (refused as stale_encoder, never lost or delivered twice): one.
LOCATED_SLACK = 1


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[DemoRun, DemoRun]]:
    clean = run_demo_process(tmp_path_factory.mktemp("clean"), TARGETS, SEED)
    hostile = run_demo_process(tmp_path_factory.mktemp("hostile"), TARGETS, SEED, waves=hostile_waves())
    for run in (clean, hostile):
        assert run.returncode == 0 and run.summary, (run.returncode, run.summary, run.stderr_tail)
    print(f"\nclean: {clean.summary['located']} located, {clean.max_rss_mb:.0f} MB peak RSS, {clean.wall_s:.1f} s")
    print(
        f"hostile: {hostile.summary['located']} located, {hostile.max_rss_mb:.0f} MB peak RSS, {hostile.wall_s:.1f} s"
    )
    yield clean, hostile
    release(hostile)


def test_every_hostile_pair_is_refused_with_a_reason_naming_what_is_wrong(runs: tuple[DemoRun, DemoRun]) -> None:
    _, hostile = runs
    assert len(hostile.dropped) == len(CASES) + len(LIVE_CASES) + 200
    assert wrong_refusals(hostile) == {}
    assert stray_outcomes(hostile, TARGETS) == []
    # The demo's own targets are none of them refused as bad input.
    assert "bad_input" not in hostile.summary["refused"], hostile.summary["refused"]


def test_nothing_is_left_in_the_inbox_or_in_claimed(runs: tuple[DemoRun, DemoRun]) -> None:
    _, hostile = runs
    assert left_over(hostile) == []


def test_the_demos_own_targets_are_located_as_in_a_clean_run(runs: tuple[DemoRun, DemoRun]) -> None:
    clean, hostile = runs
    s0, s1 = clean.summary, hostile.summary
    assert s0["located"] >= TARGETS - LOCATED_SLACK, s0
    assert abs(s1["located"] - s0["located"]) <= LOCATED_SLACK, (s0, s1)
    assert (s1["lost"], s1["duplicated"]) == (0, 0), s1
    assert s1["acked"] == s1["located"] == s1["received_by_plc"], s1


def test_peak_rss_is_at_most_half_again_a_clean_runs(runs: tuple[DemoRun, DemoRun]) -> None:
    clean, hostile = runs
    assert clean.max_rss_mb > 50, clean.max_rss_mb  # the figure was read
    assert hostile.max_rss_mb <= MAX_RSS_RATIO * clean.max_rss_mb, (hostile.max_rss_mb, clean.max_rss_mb)


def test_the_hostile_files_went_in_while_the_demo_ran(runs: tuple[DemoRun, DemoRun]) -> None:
    _, hostile = runs
    assert hostile.running_after_drop
