"""The command line as an operator uses it: real processes, real files, exit codes and messages."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from appliance.base.paths import REPO_ROOT
from appliance.cli.exits import EX_CONFIG
from calibration.model import SortingCalibration, save_calibration
from drivers.plc.register_map import load_register_map, markdown_table
from simulator.plc import SimulatedPlc
from simulator.recognition import RECOGNITION_MM_PER_PX, RECOGNITION_SIZE
from simulator.scene import BeltTexture, CameraModel, Lighting, Pose2D, RockFactory, SceneRenderer, recognition_view


def gangue(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "appliance", *args], capture_output=True, text=True, timeout=120, cwd=cwd
    )


def test_help_lists_subcommands() -> None:
    out = gangue("--help")
    assert out.returncode == 0
    for sub in ("run", "demo", "match"):
        assert sub in out.stdout


def test_demo_command_prints_its_summary_and_exits_0_when_nothing_is_lost(tmp_path: Path) -> None:
    out = gangue("demo", "--targets", "2", "--locator", "classical", "--quiet", "--state-dir", str(tmp_path))
    assert out.returncode == 0, out.stderr[-2000:]
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert (summary["targets"], summary["acked"], summary["lost"], summary["duplicated"]) == (2, 2, 0, 0)


# A refused configuration is told to the PLC its plc section names for up to service.ready_timeout_s: short here.
QUICK_REFUSAL = "service: {ready_timeout_s: 0.2}\n"


def test_run_refuses_bad_config_naming_the_key(tmp_path: Path) -> None:
    example = (REPO_ROOT / "config" / "appliance.example.yaml").read_text()
    bad = tmp_path / "appliance.yaml"
    bad.write_text(
        example.replace("    port: 502\n", "    port: abc\n", 1).replace(
            "ready_timeout_s: 10.0", "ready_timeout_s: 0.2"
        )
    )
    out = gangue("run", "--config", str(bad))
    assert out.returncode == EX_CONFIG
    assert str(bad) in out.stderr
    assert "encoder.modbus.port" in out.stderr
    assert "expected an integer" in out.stderr
    assert "Traceback" not in out.stderr


def test_run_refuses_unknown_key(tmp_path: Path) -> None:
    bad = tmp_path / "appliance.yaml"
    bad.write_text(
        "spool: {directory: /tmp/x}\ncalibration: {file: c.yaml}\ntracking: {trigger_lin_mm: 3}\n" + QUICK_REFUSAL
    )
    out = gangue("run", "--config", str(bad))
    assert out.returncode == EX_CONFIG
    assert "tracking.trigger_lin_mm" in out.stderr and "unknown key (did you mean 'trigger_line_mm'?" in out.stderr


def test_run_refuses_missing_calibration(tmp_path: Path) -> None:
    cfg = tmp_path / "appliance.yaml"
    cfg.write_text(
        f"spool: {{directory: {tmp_path / 'spool'}}}\ncalibration: {{file: {tmp_path / 'nope.yaml'}}}\n" + QUICK_REFUSAL
    )
    out = gangue("run", "--config", str(cfg))
    assert out.returncode == EX_CONFIG
    assert "nope.yaml" in out.stderr and "cannot read calibration" in out.stderr
    assert "Traceback" not in out.stderr


def test_run_lists_every_error_of_the_file_and_exits_78(tmp_path: Path) -> None:
    cfg = tmp_path / "appliance.yaml"
    cfg.write_text(
        "spool: {directory: /tmp/x, poll_interval_s: .nan}\ncalibration: {file: c.yaml}\n"
        "plc: {max_target_age_s: .nan}\nlocator: {backend: imsp}\n" + QUICK_REFUSAL
    )
    out = gangue("run", "--config", str(cfg))
    assert out.returncode == EX_CONFIG, out.stderr
    lines = out.stderr.splitlines()
    assert lines[0] == f"gangue: configuration error: {cfg}: 3 configuration errors:"
    assert lines[1:4] == [
        "  spool.poll_interval_s: nan is not a finite number",
        "  plc.max_target_age_s: nan is not a finite number",
        "  locator.backend: unknown locator backend 'imsp' (did you mean 'imssp'? valid names: classical, delayed, "
        "imssp, superpoint+superglue)",
    ]


def calibrated_config(tmp_path: Path, extra: str = "") -> Path:
    """A configuration ``gangue run`` can start with, apart from what ``extra`` (YAML lines) adds."""
    save_calibration(SortingCalibration((1440, 1080), np.eye(3), 10.0, 800.0), tmp_path / "calibration.yaml")
    cfg = tmp_path / "appliance.yaml"
    cfg.write_text(f"spool: {{directory: {tmp_path / 'spool'}}}\ncalibration: {{file: calibration.yaml}}\n" + extra)
    return cfg


def test_config_check_says_ok_or_lists_every_error(tmp_path: Path) -> None:
    good = calibrated_config(tmp_path, "locator: {backend: classical}\n")
    out = gangue("config", "check", str(good))
    assert (out.returncode, out.stdout) == (0, f"{good}: ok\n"), out.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text(good.read_text() + "plc: {backend: modbs, modbus: {prot: 502, heartbeat_period_s: .inf}}\n")
    out = gangue("config", "check", str(bad))
    assert out.returncode == EX_CONFIG
    assert out.stdout.splitlines() == [
        f"{bad}: plc.modbus.prot: unknown key (did you mean 'port'? valid keys here: ack_poll_s, device_id, "
        "encoder_timeout_s, heartbeat_period_s, host, plc_timeout_s, port, reconnect_delay_max_s, reconnect_delay_s, "
        "register_map, retries, role, timeout_s, word_order)",
        f"{bad}: plc.modbus.heartbeat_period_s: inf is not a finite number",
        f"{bad}: plc.backend: unknown PLC backend 'modbs' (did you mean 'modbus'? valid names: can, modbus)",
    ]


def test_config_check_reports_a_settings_class_own_check_at_its_key(tmp_path: Path) -> None:
    msrcr = "imssp: {msrcr: {weights: [0.5, 0.5]}}"  # two weights for the three default sigmas
    cfg = calibrated_config(tmp_path, f"locator: {{backend: classical, {msrcr}}}\nplc: {{max_target_age_s: .nan}}\n")
    out = gangue("config", "check", str(cfg))
    assert out.returncode == EX_CONFIG, out.stderr
    assert out.stdout.splitlines() == [
        f"{cfg}: locator.imssp.msrcr: need one weight per sigma, got (15.0, 80.0, 250.0) / (0.5, 0.5)",
        f"{cfg}: plc.max_target_age_s: nan is not a finite number",
    ]
    assert "Traceback" not in out.stderr


def test_config_check_reads_the_files_the_configuration_names(tmp_path: Path) -> None:
    cfg = calibrated_config(tmp_path, f"plc: {{modbus: {{register_map: {tmp_path / 'no-map.yaml'}}}}}\n")
    (tmp_path / "calibration.yaml").write_text("version: 1\n")
    out = gangue("config", "check", str(cfg))
    assert out.returncode == EX_CONFIG
    lines = out.stdout.splitlines()
    assert len(lines) == 2, lines
    assert lines[0].startswith(f"{cfg}: calibration.file: {tmp_path / 'calibration.yaml'}: ")
    assert lines[1].startswith(f"{cfg}: plc.modbus.register_map: {tmp_path / 'no-map.yaml'}: cannot read register map")
    unreadable = gangue("config", "check", str(tmp_path / "none.yaml"))
    assert (unreadable.returncode, unreadable.stdout) == (
        EX_CONFIG,
        f"{tmp_path / 'none.yaml'}: cannot read: No such file or directory\n",
    )


def test_commands_that_load_a_configuration_exit_78_on_its_errors(tmp_path: Path) -> None:
    bad = tmp_path / "appliance.yaml"
    bad.write_text("camera: {backend: files, grab_timeout_s: .nan}\nlocator: {classical: {ratio: .nan}}\n")
    for args in (("camera", "grab", "--config", str(bad), "--out", str(tmp_path / "f.png")),
                 ("match", "a.png", "b.png", "--config", str(bad))):  # fmt: skip
        out = gangue(*args)
        assert out.returncode == EX_CONFIG, (args, out.stderr)
        assert out.stderr.startswith(f"gangue: configuration error: {bad}: ") and "Traceback" not in out.stderr


@pytest.mark.parametrize("kind", ["refused at load", "refused at start"])
def test_a_refused_configuration_sets_the_config_fault_bit_on_the_plc(tmp_path: Path, kind: str) -> None:
    plc = SimulatedPlc()
    plc.start()
    try:
        plc_section = f"plc: {{modbus: {{host: 127.0.0.1, port: {plc.port}}}}}\nservice: {{ready_timeout_s: 20}}\n"
        if kind == "refused at load":
            cfg = calibrated_config(tmp_path, plc_section + "tracking: {max_target_age_s: .nan}\n")
        else:  # loads, but the calibration it names is not a calibration
            cfg = calibrated_config(tmp_path, plc_section)
            (tmp_path / "calibration.yaml").write_text("version: 1\n")
        out = gangue("run", "--config", str(cfg))
        assert out.returncode == EX_CONFIG, out.stderr
        assert "configuration error signalled to the PLC (appliance_faults.config)" in out.stderr
        faults = {b.name: 1 << b.bit for b in plc.map.register("appliance_faults").bits}
        status = {b.name: 1 << b.bit for b in plc.map.register("appliance_status").bits}
        assert plc.read_register("appliance_faults") == faults["config"]
        assert plc.read_register("appliance_status") == status["fault"]  # not running, not ready
        assert plc.appliance_heartbeat >= 1
        assert plc.receipts == []  # nothing delivered, no mailbox slot written
    finally:
        plc.stop()


def test_match_finds_a_rendered_target(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    factory = RockFactory(5)
    renderer = SceneRenderer(BeltTexture(5))
    rock = factory.make("gangue", 1, size_mm=150)
    clutter = [(factory.make("coal", 2, size_mm=110), Pose2D(140, 40, 20))]
    rec_pose = Pose2D(0, 0, 10)
    rec_cam = CameraModel.looking_down(RECOGNITION_SIZE, (0, 0), RECOGNITION_MM_PER_PX)
    rec, polygon = recognition_view(renderer, rec_cam, rock, rec_pose, clutter, 0.0, Lighting(), rng)
    sort_cam = CameraModel.looking_down((1440, 1080), (0, 0), 0.5, tilt_deg=(3.0, 2.0))
    sort_pose = Pose2D(35, -20, 45)
    sort = renderer.render(sort_cam, [(rock, sort_pose), *clutter], 0.0, Lighting(gain=0.85, gamma=1.2), rng)
    cv2.imwrite(str(tmp_path / "rec.png"), rec)
    cv2.imwrite(str(tmp_path / "sort.png"), sort)
    doc = {
        "class": "gangue",
        "encoder_count": 0,
        "belt_position_mm": [0, 0],
        "target": {"polygon": polygon.tolist()},
    }
    (tmp_path / "rec.json").write_text(json.dumps(doc))
    out = gangue(
        "match", str(tmp_path / "rec.png"), str(tmp_path / "sort.png"), "--target", str(tmp_path / "rec.json"), "--json"
    )
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["found"] is True
    truth_px = sort_cam.world_to_image(sort_pose.transform(rock.outline_mm)).mean(axis=0)
    got = np.mean(np.array(result["polygon"]), axis=0)
    assert np.hypot(*(got - truth_px)) < 3.0
    assert result["inliers"] >= 20


def test_match_reports_not_found_on_unrelated_images(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    a = cv2.GaussianBlur(rng.integers(0, 255, (360, 455, 3), dtype=np.uint8), (0, 0), 1.5)
    b = np.full((1080, 1440, 3), 40, np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), a)
    cv2.imwrite(str(tmp_path / "b.png"), b)
    out = gangue("match", str(tmp_path / "a.png"), str(tmp_path / "b.png"))
    assert out.returncode == 3
    assert out.stdout.startswith("not found:")


def test_integrator_doc_register_table_is_generated_from_the_map() -> None:
    doc = (REPO_ROOT / "docs" / "integrator.md").read_text(encoding="utf-8")
    assert markdown_table(load_register_map()) in doc, "run `make doc-tables`"


def test_log_lines_are_one_event_each_and_pymodbus_frame_dumps_are_cut(capsys: pytest.CaptureFixture[str]) -> None:
    """pymodbus appends its last frames, one hex line each, to every error it logs; the service's log
    keeps the error on one line (journald makes each stdout line an entry)."""
    import logging

    from pymodbus.logging import Log

    from appliance.cli.logs import setup_logging

    setup_logging("INFO")
    Log.transport_dump(Log.SEND_DATA, b"\x14\x02\x00\x00", b"")
    Log.transport_dump(Log.RECV_DATA, b"\x14\x03\x00\x00", b"")
    Log.error("Cancel send, because not connected!")
    logging.getLogger("appliance.test").warning("first\nsecond")
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2, lines
    assert lines[0].endswith("ERROR pymodbus.logging: Cancel send, because not connected!")
    assert lines[1].endswith("WARNING appliance.test: first | second")
