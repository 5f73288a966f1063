"""A new user's mistakes: each gives one line naming what is wrong and where, no traceback, and an exit status
of the table in appliance/cli/exits.py (which ``gangue --help`` and README.md show)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from appliance.base.paths import REPO_ROOT
from appliance.cli import main
from appliance.cli.exits import EX_CONFIG, EXIT_ERROR, EXIT_STATUSES, exit_status_markdown


def one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str], status: int) -> str:
    """Run ``gangue argv``; its status must be ``status`` and its stderr one line, which is returned."""
    usage = False
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse: its usage, then the one line of the error
        rc, usage = int(exc.code or 0), True
    err = capsys.readouterr().err
    assert rc == status, (argv, err)
    assert "Traceback" not in err
    lines = err.splitlines()
    if usage:
        assert lines[0].startswith("usage: gangue ") and lines[-1].startswith("gangue "), lines
        lines = lines[-1:]
    assert len(lines) == 1, (argv, lines)
    return lines[0]


@pytest.fixture
def images(tmp_path: Path) -> Path:
    cv2.imwrite(str(tmp_path / "a.png"), np.full((64, 64, 3), 90, np.uint8))
    (tmp_path / "broken.json").write_text("{\n")
    (tmp_path / "list.json").write_text("[1, 2]\n")
    (tmp_path / "broken.yaml").write_text("version: 1\nbelt: {homography: [[1, 0\n")
    return tmp_path


def test_match_with_a_wrong_target_file(images: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = str(images / "a.png")
    cases = {
        "missing.json": f"gangue: error: --target {images / 'missing.json'}: cannot read: No such file or directory",
        "broken.json": f"gangue: error: --target {images / 'broken.json'}: not valid JSON: Expecting property name "
        "enclosed in double quotes: line 2 column 1 (char 2)",
        "list.json": f"gangue: error: --target {images / 'list.json'}: expected a JSON object (a recognition target), "
        "got list",
        "a.png": f"gangue: error: --target {a}: cannot read: not a text file (byte 0x89 at offset 0 is not UTF-8)",
    }
    for name, expected in cases.items():
        assert one_line_error(capsys, ["match", a, a, "--target", str(images / name)], EXIT_ERROR) == expected


def test_match_with_a_missing_or_wrong_image(images: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a, missing, text = images / "a.png", images / "missing.png", images / "list.json"
    line = one_line_error(capsys, ["match", str(missing), str(a)], EXIT_ERROR)
    assert line == f"gangue: error: {missing}: no such image file"
    line = one_line_error(capsys, ["match", str(a), str(text)], EXIT_ERROR)
    assert line == f"gangue: error: {text}: cannot read image (not an image file OpenCV can decode?)"


def test_enhance_to_a_file_name_without_an_image_format(images: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = images / "enhanced.txt"
    line = one_line_error(capsys, ["enhance", str(images / "a.png"), "--out", str(out)], EXIT_ERROR)
    assert line == f"gangue: error: {out}: cannot write image: no image format for '.txt' (use .png)"


def test_calibration_files_that_are_not_yaml(images: Path, capsys: pytest.CaptureFixture[str]) -> None:
    broken, png = images / "broken.yaml", images / "a.png"
    line = one_line_error(capsys, ["calibrate", "check", "--calibration", str(broken)], EXIT_ERROR)
    assert line == (
        f"gangue: error: {broken}: not valid YAML: while parsing a flow sequence: expected ',' or ']', but got "
        "'<stream end>' at line 3, column 1"
    )
    line = one_line_error(capsys, ["calibrate", "check", "--calibration", str(png)], EXIT_ERROR)
    assert (
        line == f"gangue: error: {png}: cannot read calibration: not a text file (byte 0x89 at offset 0 is not UTF-8)"
    )


def test_a_register_map_that_is_not_yaml(images: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = images / "appliance.yaml"
    cfg.write_text(f"plc: {{modbus: {{register_map: {images / 'broken.yaml'}}}}}\n")
    line = one_line_error(capsys, ["plc", "probe", "--config", str(cfg)], EX_CONFIG)
    assert line.startswith(f"gangue: configuration error: {cfg}: plc.modbus.register_map: {images / 'broken.yaml'}: ")
    assert line.endswith("not valid YAML: while parsing a flow sequence: expected ',' or ']', but got '<stream end>' "
                         "at line 3, column 1")  # fmt: skip


def test_demo_arguments_it_cannot_run_with(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    cases = [
        (["--targets", "0"], "gangue demo: error: argument --targets: expected a whole number above 0, got '0'"),
        (["--fault-interval", "-1"], "gangue demo: error: argument --fault-interval: expected a number above 0, "
                                     "got '-1'"),
        (["--rate", "nan"], "gangue demo: error: argument --rate: expected a number above 0, got 'nan'"),
        (["--set", "locator.backend=["], "gangue: error: --set 'locator.backend=[': the value is not valid YAML: "
                                         "while parsing a flow node: expected the node content, but found "
                                         "'<stream end>' at line 1, column 2"),
        (["--state-dir", str(blocker / "state")], f"gangue: error: --state-dir {blocker / 'state'}: cannot create: "
                                                  "Not a directory"),
    ]  # fmt: skip
    for extra, expected in cases:
        assert one_line_error(capsys, ["demo", "--quiet", *extra], EXIT_ERROR) == expected


def test_help_and_readme_show_every_exit_status() -> None:
    out = subprocess.run([sys.executable, "-m", "appliance", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    epilog = out.stdout[out.stdout.index("exit statuses:") :]
    for code, meaning in EXIT_STATUSES:
        assert f"  {code:>3}  {meaning.split()[0]}" in epilog
    readme = (REPO_ROOT / "README.md").read_text(encoding="utf-8")
    assert exit_status_markdown() in readme, "README.md's exit status table: write exit_status_markdown() there"
