"""``gangue train``: SuperPoint + SuperGlue by the papers' self-supervised recipe (needs the export extra).

The parser and the command live in lab/models/training/command.py, imported when the parser is built.
"""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from lab.models.training.command import add_train_parser

    add_train_parser(subparsers)
