"""The whole path, for real: spool -> tracker -> camera -> locator -> belt -> Modbus TCP -> PLC.

The simulated PLC is a real pymodbus server on 127.0.0.1; the appliance side is the same Service
that ``gangue run`` starts. Ground truth comes from the simulator.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest

from simulator.camera_hardware import RECOGNITION_SIZE, CameraSession, camera_renderer, recognition_shot, sorting_frame
from simulator.demo import SimulatedSorter, run_demo
from simulator.recognition import SimRecognitionSystem, write_atomic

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
    errors = summary["errors_mm"]
    assert isinstance(errors, list) and len(errors) == summary["received_by_plc"]
    assert summary["max_error_mm"] == pytest.approx(max(errors), abs=0.01)
    assert float(summary["max_error_mm"]) <= 5.0  # type: ignore[arg-type]


def test_cpu_per_target_is_the_appliances(demo_run: tuple[dict[str, object], Path, list[str]]) -> None:
    """Measured apart from the simulator's threads and the camera processes, which render every image."""
    summary, _, _ = demo_run
    per_target, appliance = float(summary["cpu_s_per_target"]), float(summary["cpu_s_appliance"])  # type: ignore[arg-type]
    assert appliance == pytest.approx(per_target * 10, abs=0.01)
    # Above nothing; below two cores for the whole run.
    assert 0.005 < per_target < float(summary["elapsed_s"]) * (os.cpu_count() or 1) / 10, summary  # type: ignore[arg-type]
    assert float(summary["cpu_s_simulator"]) > 0 and float(summary["cpu_s_cameras"]) > 0, summary  # type: ignore[arg-type]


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
    # The demo's targets refused by reason: with the bad pairs, every file with a reason in failed/.
    refused = summary["refused"]
    assert isinstance(refused, dict)
    assert sum(refused.values()) + len(bad_ids) == len(list(failed.glob("*.reason"))), refused
    assert sum(n for k, n in refused.items() if k.startswith("not_found:")) == summary["not_found"]
    # Targets recognised after the bad files still went all the way to the PLC.
    done = sorted(p.stem for p in (state / "spool" / "done").glob("*.json"))
    assert len(done) == summary["located"]
    assert Counter(p.suffix for p in (state / "spool").iterdir() if p.is_file()) == Counter()


def test_camera_process_renders_the_world_at_the_instant_asked() -> None:
    """The sorting camera's own process gives, pixel for pixel, the frame an in-process render gives for the
    same belt travel, rocks and session (what keeps the demo's grasp errors true; the recognition camera's
    photographs: the next test)."""
    sorter = SimulatedSorter.build(4, t0=time.monotonic())
    try:
        world = sorter.world
        for i in range(3):
            world.add_group(-i * 330.0, f"t{i}")
        key = sorter.sorting_hw.open_session(9)
        renderer, session = camera_renderer(4), CameraSession(9, sorter.sorting_camera.image_size)
        for travel in (120.0, 455.5):
            visible = world.visible(sorter.sorting_camera, travel)
            assert visible
            placed = [(world.recipe(rock), (p.x_mm, p.y_mm, p.theta_deg)) for rock, p in visible]
            frame = sorter.sorting_hw.frame(key, travel, placed, timeout_s=60.0)
            assert np.array_equal(frame, sorting_frame(renderer, sorter.sorting_camera, visible, travel, session))
        cpu = sorter.camera_cpu_s()
        assert cpu is not None and cpu > 0
    finally:
        sorter.stop_cameras()


def test_the_recognition_camera_writes_each_photograph_when_its_rock_reaches_the_line(tmp_path: Path) -> None:
    """The recognition system's files come from its camera's process: each written once the belt has carried
    its rock onto the recognition line, with the encoder count of that instant, and byte for byte the
    photograph an in-process render of that instant gives."""
    sorter = SimulatedSorter.build(4, t0=time.monotonic() + 60.0)
    try:
        sorter.wait_ready()
        world = sorter.world
        line = -world.recognition_offset_mm
        targets = [world.add_group(line - 100.0 - i * 330.0, f"t{i}") for i in range(2)]
        sorter.announce(world.rocks)
        sorter.belt.t0 = time.monotonic() + 0.2
        spool = tmp_path / "spool"
        spool.mkdir()
        recognition = SimRecognitionSystem(world, sorter.recognition_hw, spool, targets, seed=5)
        recognition.start()
        deadline = time.monotonic() + 30.0
        while len(recognition.recognised) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        first_at = recognition.first_at
        recognition.stop()
        recognition.stop()  # safe twice
        assert recognition.recognised == ["t0", "t1"]
        assert first_at is not None and sorter.belt.position_mm(first_at) >= line - targets[0].pre.x_mm
        renderer, session = camera_renderer(4), CameraSession(5 + 7, RECOGNITION_SIZE)
        for target in targets:
            travel = line - target.pre.x_mm
            doc = json.loads((spool / f"{target.target_id}.json").read_text())
            assert doc["id"] == target.target_id and doc["encoder_count"] == sorter.belt.count_at_travel(travel)
            pose = world.world_pose(target, travel)
            near = world.neighbours(target, travel)
            png, fields = recognition_shot(renderer, target.rock, pose, near, travel, -line, 3.0, session)
            assert (spool / f"{target.target_id}.png").read_bytes() == png
            assert {k: doc[k] for k in fields} == json.loads(json.dumps(fields))
    finally:
        sorter.stop_cameras()
