"""A short soak (``gangue demo --soak``): the endless simulated belt under every fault, nothing lost.

The 10-minute soak of docs/operations.md is the same function with ``duration_s=600``; here it runs for
32 s at 6 targets per second (the shared CI CPU), so throughput and memory are reported, not asserted.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from simulator.demo import FAULTS
from simulator.soak import parse_duration, run_soak

pytestmark = pytest.mark.slow


def test_parse_duration() -> None:
    assert parse_duration("600") == 600 and parse_duration("10m") == 600
    assert parse_duration("90s") == 90 and parse_duration("1h") == 3600
    with pytest.raises(Exception, match="duration"):
        parse_duration("ten minutes")


def test_short_soak_under_every_fault_loses_nothing(tmp_path: Path) -> None:
    summary = run_soak(
        32.0,
        rate=6.0,
        seed=2,
        state_dir=tmp_path,
        quiet=True,
        locator="classical",
        faults="all",
        fault_interval_s=0.8,
        warmup_s=5.0,
        settings={"locator": {"classical": {"max_features": 1000}}},
    )
    assert summary["lost"] == 0, summary
    assert summary["duplicated"] == 0 and summary["acked_twice"] == 0, summary
    assert set(summary["faults_injected"]) == set(FAULTS), summary["faults_injected"]
    assert summary["appliance_restarts"] >= 1
    assert summary["corrupt_injected"] >= 4 and summary["corrupt_moved_aside"] == summary["corrupt_injected"]
    # Counted as refused input, and not among the recognised targets (so never "lost").
    assert summary["failed_reasons"].get("bad_input", 0) == summary["corrupt_injected"]
    assert summary["failed"] == summary["failed_reasons"].get("camera", 0) + summary["failed_reasons"].get(
        "expired", 0
    ), summary
    assert summary["camera_frames_dropped"] >= 1 and summary["failed_reasons"].get("camera", 0) >= 1
    # A loaded CPU triggers late (targets not found), but what is located is never lost.
    assert summary["targets"] >= 80 and summary["located"] >= 0.3 * summary["targets"], summary
    assert summary["acked"] == summary["received_by_plc"] == summary["located"] - summary["dropped"]
    assert summary["locator"] == "delayed(classical)"  # slow-match: the delayed backend around classical
    assert summary["p99_latency_ms"] is not None and summary["rss_mb_end"] > 0
    assert (tmp_path / "spool" / "failed").is_dir()
