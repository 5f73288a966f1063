"""``gangue plc pack --out DIR``: the PLC integrator pack, generated from the register map and the DBC.

Writes ``gangue_mailbox.st`` (IEC 61131-3 Structured Text: the grasp-target TYPE and ``FB_GangueMailbox``,
the PLC side of the mailbox handshake), ``gangue_tags.csv`` (every Modbus register and CAN signal) and
``README.md`` (the integrator's note) into DIR, and prints each path. The same inputs give the same bytes.
Exit 78 (EX_CONFIG) when the map or the DBC is wrong.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from appliance.cli.exits import EXIT_OK
from drivers.plc.settings import BUILTIN_DBC, BUILTIN_REGISTER_MAP


def cmd_plc_pack(args: argparse.Namespace) -> int:
    from drivers.plc.pack import load_sources, write_pack

    sources = load_sources(args.map, args.dbc, args.word_order)
    for path in write_pack(sources, args.out):
        print(path)
    return EXIT_OK


def register_pack(plc_commands: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``pack`` to the ``gangue plc`` command group."""
    pack = plc_commands.add_parser(
        "pack",
        help="write the PLC integrator pack (Structured Text FB, tag list, note) generated from the register "
        "map and the DBC",
    )
    pack.add_argument("--out", required=True, type=Path, metavar="DIR", help="directory to write (created)")
    pack.add_argument(
        "--map", type=Path, default=BUILTIN_REGISTER_MAP, help="register map YAML (default: the shipped map)"
    )
    pack.add_argument("--dbc", type=Path, default=BUILTIN_DBC, help="CAN DBC file (default: the shipped DBC)")
    pack.add_argument(
        "--word-order",
        choices=("ABCD", "CDAB"),
        default="ABCD",
        help="order of the two words of 32-bit values, as plc.modbus.word_order (default ABCD)",
    )
    pack.set_defaults(func=cmd_plc_pack)
