"""``gangue config check FILE``: everything ``gangue run`` refuses a configuration for, found without starting.

The file itself (every error at once: types, bounds, finite numbers, unknown keys, backend and model names),
then the files it names that are read at start: the sorting calibration, the register map and, for a CAN
link or encoder, the DBC. Prints ``FILE: ok`` (exit 0) or one line per error (exit 78, EX_CONFIG).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from appliance.base.errors import CalibrationError, ConfigError
from appliance.cli.exits import EX_CONFIG, EXIT_OK


def check_config(path: Path) -> list[str]:
    """Every error ``gangue run`` would refuse ``path`` for (models are checked by name, not by checksum)."""
    from appliance.cli.run import register_test_backends
    from appliance.config import load_config
    from calibration.model import load_calibration
    from drivers.plc.dbc import load_dbc
    from drivers.plc.register_map import load_register_map

    register_test_backends()
    try:
        config = load_config(path)
    except ConfigError as exc:
        return [str(e) for e in exc.errors]
    problems: list[str] = []
    try:
        load_calibration(config.calibration.file)
    except CalibrationError as exc:
        problems.append(f"{path}: calibration.file: {exc}")
    maps = {"plc.modbus.register_map": config.plc.modbus.register_map}
    if config.encoder.backend == "modbus":
        maps["encoder.modbus.register_map"] = config.encoder.modbus.register_map
    for key, file in maps.items():
        try:
            load_register_map(file)
        except ConfigError as exc:
            problems.append(f"{path}: {key}: {exc}")
    dbcs = {"plc.can.dbc": config.plc.can.dbc} if config.plc.backend == "can" else {}
    if config.encoder.backend == "can":
        dbcs["encoder.can.dbc"] = config.encoder.can.dbc
    for key, file in dbcs.items():
        try:
            load_dbc(file, config.plc.modbus.register_map)
        except ConfigError as exc:
            problems.append(f"{path}: {key}: {exc}")
    return problems


def cmd_config_check(args: argparse.Namespace) -> int:
    problems = check_config(args.file)
    if not problems:
        print(f"{args.file}: ok")
        return EXIT_OK
    for line in problems:
        print(line)
    return EX_CONFIG


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    config = subparsers.add_parser("config", help="check an appliance configuration")
    sub = config.add_subparsers(dest="config_command", required=True)
    check = sub.add_parser(
        "check",
        help="validate FILE as gangue run would (every error at once, with the files it names); exit 0 or 78",
    )
    check.add_argument("file", type=Path, metavar="FILE", help="appliance YAML configuration")
    check.set_defaults(func=cmd_config_check)
