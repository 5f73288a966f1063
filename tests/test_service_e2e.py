"""The whole path, for real: spool -> tracker -> camera -> locator -> belt -> Modbus TCP -> PLC.

The simulated PLC is a real pymodbus server on 127.0.0.1; the appliance side is the same Service
that ``gangue run`` starts. Ground truth comes from the simulator.
"""

from __future__ import annotations

import json
import threading
import time
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest

from simulator.demo import run_demo
from simulator.recognition import write_atomic

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, object], Path, list[str]]:
    """One demo run of 10 targets with malformed recognition input injected while it runs."""
    state = tmp_path_factory.mktemp("demo")
    spool = state / "spool"
    bad_ids: list[str] = []

    def inject() -> None:
        deadline = time.monotonic() + 20
        while not (spool / "claimed").exists() and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(2.0)  # in the middle of the run, between real targets
        img = np.full((360, 455, 3), 90, np.uint8)
        ok, png = cv2.imencode(".png", img)
        assert ok
        cases = {
            "bad-json": (png.tobytes(), b"{not json"),
            "bad-class": (png.tobytes(), json.dumps(_doc("bad-class", cls="granite")).encode()),
            "bad-count": (png.tobytes(), json.dumps(_doc("bad-count", count=-5)).encode()),
            "bad-image": (b"\x89PNG but not really", json.dumps(_doc("bad-image")).encode()),
            "no-image": (None, json.dumps(_doc("no-image")).encode()),
        }
        for tid, (image, doc) in cases.items():
            # As the spool protocol asks: under a dot name, then renamed, so that a file that exists is
            # complete (written in place, the service could claim a JSON still empty: "malformed JSON").
            if image is not None:
                write_atomic(spool / f"{tid}.png", image)
            write_atomic(spool / f"{tid}.json", doc)
            bad_ids.append(tid)

    th = threading.Thread(target=inject, daemon=True)
    th.start()
    summary = run_demo(targets=10, seed=3, state_dir=state, quiet=True)
    th.join(timeout=5)
    return summary, state, bad_ids


def _doc(tid: str, cls: str = "gangue", count: int = 1000) -> dict[str, object]:
    return {
        "id": tid,
        "class": cls,
        "encoder_count": count,
        "belt_position_mm": {"x": 0.0, "y": 0.0},
        "target": {"box": [100, 100, 300, 260]},
    }


def test_every_located_target_acked_exactly_once(demo_run: tuple[dict[str, object], Path, list[str]]) -> None:
    summary, _, _ = demo_run
    assert summary["targets"] == 10
    assert summary["lost"] == 0
    assert summary["duplicated"] == 0
    assert summary["located"] >= 9
    assert summary["acked"] == summary["located"] == summary["received_by_plc"]


def test_grasp_accuracy_against_ground_truth(demo_run: tuple[dict[str, object], Path, list[str]]) -> None:
    summary, _, _ = demo_run
    assert summary["median_error_mm"] is not None
    assert float(summary["median_error_mm"]) <= 5.0  # type: ignore[arg-type]
    assert float(summary["median_angle_error_deg"]) <= 2.0  # type: ignore[arg-type]


def test_run_crossed_the_encoder_wrap(demo_run: tuple[dict[str, object], Path, list[str]]) -> None:
    """The simulated counter starts 6 s before 2**32: grasps on both sides of the wrap were accurate."""
    summary, _, _ = demo_run
    counts = summary["written_encoder_counts"]
    assert isinstance(counts, list)
    assert any(c > 2**32 - 2**24 for c in counts), counts
    assert any(c < 2**24 for c in counts), counts
    assert float(summary["p95_error_mm"]) <= 5.0  # type: ignore[arg-type]


def test_malformed_input_failed_with_reason_and_service_carried_on(
    demo_run: tuple[dict[str, object], Path, list[str]],
) -> None:
    summary, state, bad_ids = demo_run
    assert len(bad_ids) == 5
    failed = state / "spool" / "failed"
    reasons = {tid: (failed / f"{tid}.reason").read_text() for tid in bad_ids}
    assert "malformed JSON" in reasons["bad-json"]
    assert "granite" in reasons["bad-class"]
    assert "encoder_count" in reasons["bad-count"]
    assert "unreadable image" in reasons["bad-image"]
    assert "missing image" in reasons["no-image"]
    # Nothing deleted: the JSON of each bad pair is kept next to its reason.
    assert all((failed / f"{tid}.json").exists() for tid in bad_ids)
    # Targets recognised after the bad files still went all the way to the PLC.
    done = sorted(p.stem for p in (state / "spool" / "done").glob("*.json"))
    assert len(done) == summary["located"]
    assert Counter(p.suffix for p in (state / "spool").iterdir() if p.is_file()) == Counter()
