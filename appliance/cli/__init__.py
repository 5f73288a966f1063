"""``gangue``: the appliance's command line (also ``python -m appliance``).

Each command module adds its subcommand(s) in ``register(subparsers)`` and binds its ``cmd_`` function(s).
Importing this package imports neither the lab, the simulator nor torch: the commands import them when they
run (the ``train`` parser, from the lab, when the parser is built).
"""

from __future__ import annotations

import argparse
import sys
from types import ModuleType

from appliance import __version__
from appliance.base.errors import ConfigError, GangueError
from appliance.cli import bench, calibrate, camera, config, demo, enhance, match, models, plc, run, status, train
from appliance.cli.exits import EXIT_ERROR, EXIT_INTERRUPTED, exit_status_table, report_config_error
from appliance.cli.logs import setup_logging

# In the order `gangue --help` lists them.
COMMANDS: tuple[ModuleType, ...] = (
    run,
    status,
    config,
    plc,
    demo,
    match,
    enhance,
    models,
    train,
    calibrate,
    camera,
    bench,
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="gangue",
        description="Gangue sorter vision appliance",
        epilog=exit_status_table(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"gangue {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command != "run":
        setup_logging("WARNING")
    try:
        rc: int = args.func(args)
        return rc
    except ConfigError as exc:
        return report_config_error(exc)
    except GangueError as exc:
        print(f"gangue: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("gangue: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
