"""Real crashes: the service process SIGKILLed at random moments of delivery and restarted, judged by what
the simulated robot saw (``tests/service_crash.py``; the full 50-kill run is a command there)."""

from __future__ import annotations

from pathlib import Path

import pytest
from service_crash import run_crashes, verdict

from appliance.service.pipeline import failure_kind
from drivers.plc.register_map import DecodedTarget
from simulator.robot import Offer, Receipt


def _payload(count: int) -> DecodedTarget:
    return DecodedTarget(1.0, 2.0, 3.0, 40.0, 30.0, 1, count)


def test_verdict_counts_a_resend_and_finds_duplicates_and_losses() -> None:
    a, b, c = _payload(100), _payload(200), _payload(300)
    offers = [
        Offer(1, 0, a, 0.0, True),
        Offer(1, 0, a, 1.0, False),  # the same seq again after a PLC power cycle: re-acknowledged
        Offer(2, 1, b, 2.0, True),
    ]
    receipts = [Receipt(1, 0, a, 0.0), Receipt(2, 1, b, 2.0)]
    ok = verdict(offers, receipts, {1: "t1", 2: "t2"}, owed={"t1", "t2"}, dropped=set())
    assert (ok["lost"], ok["duplicated"], ok["resends"], ok["taken_by_robot"]) == (0, 0, 1, 2)

    # t1 taken again under a new seq (slot 2 had no memory of it): a duplicate, by id and by payload.
    twice = verdict(
        [*offers, Offer(3, 2, a, 3.0, True)],
        [*receipts, Receipt(3, 2, a, 3.0)],
        {1: "t1", 2: "t2", 3: "t1"},
        owed={"t1", "t2"},
        dropped=set(),
    )
    assert twice["same_id_two_seqs"] == {"t1": [1, 3]} and twice["taken_twice"] == ["t1"]
    assert twice["two_seqs_one_payload"] == [[1, 3]] and twice["duplicated"] == 2

    # A seq no run of the service named, and a target owed that the robot never took.
    odd = verdict([*offers, Offer(9, 3, c, 4.0, True)], [*receipts, Receipt(9, 3, c, 4.0)], {1: "t1", 2: "t2"},
                  owed={"t1", "t2", "t3"}, dropped=set())  # fmt: skip
    assert odd["unknown_seqs"] == [9] and odd["duplicated"] == 1
    assert odd["lost_ids"] == ["t3"] and odd["lost"] == 1
    dropped = verdict(offers, receipts, {1: "t1", 2: "t2"}, owed={"t1", "t2", "t3"}, dropped={"t3"})
    assert dropped["lost"] == 0  # dropped with its alarm (too old, outbox full) is not silent loss


@pytest.mark.slow
def test_sigkill_during_delivery_loses_and_duplicates_nothing(tmp_path: Path) -> None:
    summary = run_crashes(tmp_path, targets=60, kills=15, seed=3)
    assert summary["pass"], summary
    assert summary["kill_rcs"] == [-9] and summary["runs"] == 16, summary
    assert summary["lost"] == 0 and summary["duplicated"] == 0, summary
    assert summary["taken_by_robot"] == summary["owed"] >= 20, summary  # the camera sees each rock it was up for
    assert summary["resends"] == summary["redelivered"], summary  # every resend the robot saw, it only re-acked
    assert summary["replayed"] >= 1, summary  # kills landed with targets journalled and not yet acknowledged
    assert summary["done"] + summary["failed"] == summary["targets"] == 60, summary
    # What the appliance was down for is refused with a reason: captured late, the rock is not where it
    # was predicted (not found), or it passed (expired), or the restarted appliance could not catch up
    # (overload, stale_encoder); never a camera, input or internal error.
    kinds = {failure_kind(reason) for reason in summary["failed_reasons"]}
    assert kinds <= {"not_found", "expired", "overload", "stale_encoder"}, summary
