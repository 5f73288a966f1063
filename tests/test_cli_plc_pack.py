"""``gangue plc pack --out DIR``: the command writes the pack that ``drivers.plc.pack`` builds, and refuses
a broken register map with EX_CONFIG naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from appliance.cli import main
from appliance.cli.exits import EX_CONFIG
from drivers.plc.pack import NOTE_FILE, PLCOPEN_FILE, ST_FILE, TAGS_FILE, build_pack, load_sources
from drivers.plc.settings import BUILTIN_REGISTER_MAP


def test_cli_writes_the_pack(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["plc", "pack", "--out", str(tmp_path / "pack")]) == 0
    printed = capsys.readouterr().out.split()
    assert printed == [str(tmp_path / "pack" / name) for name in (ST_FILE, PLCOPEN_FILE, TAGS_FILE, NOTE_FILE)]
    for name, text in build_pack(load_sources()).items():
        assert (tmp_path / "pack" / name).read_text(encoding="utf-8") == text


def test_cli_refuses_a_broken_map(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "map.yaml"
    bad.write_text(BUILTIN_REGISTER_MAP.read_text().replace("address: 4\n", "address: 2\n"))
    assert main(["plc", "pack", "--map", str(bad), "--out", str(tmp_path / "pack")]) == EX_CONFIG
    assert "registers.plc_heartbeat.address" in capsys.readouterr().err
    assert not (tmp_path / "pack").exists()
