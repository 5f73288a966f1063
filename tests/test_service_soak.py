"""A short soak (``gangue demo --soak``): the endless simulated belt under every fault, nothing lost.

The 10-minute soak of docs/operations.md is the same function with ``duration_s=600``; here it runs for
32 s at 6 targets per second under every fault with the classical locator (throughput and memory reported,
not asserted), and for 40 s at 4 a second with the default locator, where the soak must pass.
"""

from __future__ import annotations

import os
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
    refused = summary["refused"]
    # Counted as refused input, and not among the recognised targets (so never "lost").
    assert refused.get("bad_input", 0) == summary["corrupt_injected"]
    not_found = {k: n for k, n in refused.items() if k.startswith("not_found:")}
    assert sum(not_found.values()) == summary["not_found"], summary
    assert summary["failed"] == sum(refused.values()) - summary["corrupt_injected"] - summary["not_found"], summary
    assert summary["camera_frames_dropped"] >= 1 and refused.get("camera", 0) >= 1
    # Every refused target lies in the spool's failed/ with its reason, and nothing else does.
    assert sum(refused.values()) == len(list((tmp_path / "spool" / "failed").glob("*.reason"))), refused
    # A loaded CPU triggers late (targets not found), but what is located is never lost.
    assert summary["targets"] >= 80 and summary["located"] >= 0.3 * summary["targets"], summary
    assert summary["acked"] == summary["received_by_plc"] == summary["located"] - summary["dropped"]
    assert summary["locator"] == "delayed(classical)"  # slow-match: the delayed backend around classical
    assert summary["p99_latency_ms"] is not None and summary["rss_mb_end"] > 0
    assert summary["median_error_mm"] <= summary["p95_error_mm"] <= summary["max_error_mm"], summary
    # The appliance's own CPU, measured: above nothing, below what two cores give over the run per target.
    limit = (summary["duration_s"] + 60.0) * (os.cpu_count() or 1) / summary["targets"]
    assert 0.005 < summary["cpu_s_per_target"] < limit, summary
    assert summary["cpu_s_appliance"] == pytest.approx(summary["cpu_s_per_target"] * summary["targets"], abs=0.05)
    assert summary["cpu_s_per_located"] >= summary["cpu_s_per_target"]  # located >= 0.3 x targets, above
    # The rest of the process (the simulated PLC serving every poll, the recognition system's thread) and
    # the camera processes (every frame and photograph rendered there) are apart from it.
    assert summary["cpu_s_simulator"] > 0 and summary["cpu_s_cameras"] > 0, summary
    assert (tmp_path / "spool" / "failed").is_dir()


@pytest.mark.serial  # a feed rate to keep up with: not beside another test
def test_soak_with_the_default_locator_passes(tmp_path: Path) -> None:
    # The default (learned) locator at a feed two cores keep up with beside the simulator and the suite's
    # other work: everything delivered, nothing lost, no grasp off, memory flat.
    summary = run_soak(40.0, rate=4.0, seed=3, state_dir=tmp_path, quiet=True, warmup_s=8.0)
    assert summary["locator"] == "imssp", summary
    assert summary["min_rate"] == pytest.approx(3.8)
    assert summary["pass"], summary
    assert summary["max_error_mm"] is not None and summary["max_error_mm"] <= 5.0, summary
    assert summary["rss_growth_pct"] <= 5.0, summary
