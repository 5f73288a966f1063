"""Load shedding and a position you can trust, through the real service against the simulated sorter.

The CPU is made "short" honestly: the ``delayed`` locator backend spends a fixed time on every target
before the classical matcher runs, so the locator falls behind the belt as it would on a busy machine.
Whatever the shortage, a grasp the PLC receives is where the rock is (within 5 mm of the simulator's
ground truth at the encoder count written with it); what cannot be done in time is refused with a
reason, in ``failed/`` beside its pair, and never lost or delivered twice.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from appliance.service.pipeline import failure_kind
from simulator.demo import run_demo

MAX_ERROR_MM = 5.0


def _delayed(delay_s: float) -> dict[str, Any]:
    return {"backend": "delayed", "delayed": {"inner": "classical", "delay_s": delay_s}}


def _reasons(state_dir: Path) -> dict[str, str]:
    """failed/<id>.reason -> its first line, by target id."""
    failed = state_dir / "spool" / "failed"
    return {p.stem: p.read_text(encoding="utf-8").splitlines()[0] for p in sorted(failed.glob("*.reason"))}


def _check_delivery(summary: dict[str, Any]) -> None:
    assert summary["lost"] == 0, summary
    assert summary["duplicated"] == 0, summary
    assert summary["acked"] == summary["located"] == summary["received_by_plc"], summary
    if summary["received_by_plc"]:
        assert summary["max_error_mm"] <= MAX_ERROR_MM, summary


def test_refusal_reasons_are_their_own_metric_kind() -> None:
    assert failure_kind("overload") == "overload"
    assert failure_kind("overload: 4 captures already wait for the locator") == "overload"
    assert failure_kind("stale_encoder") == "stale_encoder"


@pytest.mark.slow
def test_a_locator_slower_than_the_belt_refuses_what_it_cannot_do_in_time(tmp_path: Path) -> None:
    # A target every ~0.8 s, 2 s of matching each: even with the prepare thread locating beside the locate
    # worker the locator cannot keep up. Each target must be handed over within 2.5 s of its image
    # (plc.max_target_age_s: then it reaches the robot).
    settings = {"locator": _delayed(2.0), "plc": {"max_target_age_s": 2.5}}
    # corrupt-recognition, never due in this run: the demo then reports the status bits the PLC saw.
    summary = run_demo(
        targets=12,
        seed=2,
        state_dir=tmp_path,
        quiet=True,
        settings=settings,
        faults="corrupt-recognition",
        fault_interval_s=1000.0,
    )
    _check_delivery(summary)
    reasons = _reasons(tmp_path)
    overload = [tid for tid, r in reasons.items() if r.startswith("overload: ")]
    assert len(overload) >= 3, reasons
    assert summary["located"] >= 3, summary
    assert summary["located"] + len(reasons) == 12, (summary, reasons)  # every target accounted for
    assert "overload" in summary["status_bits_seen"], summary
    # Whatever was written was written in time: the link never had to drop a target for its age.
    assert summary["dropped"] == 0, summary


@pytest.mark.slow
def test_a_frame_located_long_after_its_exposure_keeps_the_count_of_its_exposure(tmp_path: Path) -> None:
    # 5 s per target on two locating threads, a deep queue and a robot far away: the last targets are located
    # more than the encoder history (10 s) after their exposure. Their count was fixed when the frame arrived.
    settings = {
        "locator": _delayed(5.0),
        "plc": {"max_target_age_s": 60.0},
        "service": {"max_queued_captures": 50},
    }
    summary = run_demo(targets=9, seed=3, state_dir=tmp_path, quiet=True, settings=settings, timeout_s=150.0)
    _check_delivery(summary)
    assert summary["located"] >= 7, summary
    assert summary["p99_latency_ms"] > 12_500, summary  # the last ones really waited past the history
    assert not any(r.startswith("overload") for r in _reasons(tmp_path).values())


@pytest.mark.slow
def test_encoder_samples_too_sparse_around_the_exposure_refuse_the_target(tmp_path: Path) -> None:
    # 4 samples a second: 0.25 s between the samples around every exposure, more than
    # tracking.max_count_gap_s (0.1 s): no count is trusted, no grasp is written.
    settings = {"locator": {"backend": "classical"}, "encoder": {"poll_hz": 4.0}}
    summary = run_demo(targets=3, seed=5, state_dir=tmp_path, quiet=True, settings=settings)
    assert summary["received_by_plc"] == 0, summary
    reasons = _reasons(tmp_path)
    assert len(reasons) == 3 and all(r.startswith("stale_encoder: ") for r in reasons.values()), reasons


@pytest.mark.slow
def test_encoder_samples_whose_timestamps_are_uncertain_in_belt_travel_refuse_the_target(tmp_path: Path) -> None:
    # Every Modbus poll takes some time, so with no travel allowed for a sample's timestamp uncertainty on a
    # running belt no frame count is trusted and no grasp is written.
    settings = {"locator": {"backend": "classical"}, "encoder": {"max_sample_uncertainty_mm": 0.0}}
    summary = run_demo(targets=2, seed=5, state_dir=tmp_path, quiet=True, settings=settings)
    assert summary["received_by_plc"] == 0, summary
    reasons = _reasons(tmp_path)
    assert len(reasons) == 2, reasons
    assert all(r.startswith("stale_encoder: ") and "certain to 0 mm" in r for r in reasons.values()), reasons
