"""One-line reasons for a text file (YAML, JSON) that cannot be read or parsed, for the errors naming it.

PyYAML's message spans several lines (the problem, a context, a caret under the text); an error of the
appliance is one line naming the file, so the reason here is the problem with its line and column.
"""

from __future__ import annotations

import yaml


def yaml_problem(exc: yaml.YAMLError) -> str:
    """``exc`` on one line: what is wrong and where (line and column, 1-based)."""
    if isinstance(exc, yaml.MarkedYAMLError):
        what = ": ".join(str(p).strip() for p in (exc.context, exc.problem) if p)
        mark = exc.problem_mark or exc.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        return f"{what or type(exc).__name__}{where}"
    return " ".join(str(exc).split()) or type(exc).__name__


def read_problem(exc: OSError | UnicodeDecodeError) -> str:
    """Why a text file could not be read, on one line: the OS's reason, or that it is not UTF-8 text."""
    if isinstance(exc, UnicodeDecodeError):
        return f"not a text file (byte 0x{exc.object[exc.start]:02x} at offset {exc.start} is not UTF-8)"
    return exc.strerror or str(exc)
