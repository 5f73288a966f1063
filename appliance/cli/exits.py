"""Exit statuses of ``gangue``: one table, shown by ``gangue --help`` and in README.md's command section.

Every command returns one of these. The statuses above 63 are those of sysexits.h, which systemd and shell
scripts know: the unit's ``RestartPreventExitStatus=78`` keeps systemd from restarting a service whose
configuration would only fail again.
"""

from __future__ import annotations

import sys
import textwrap

from appliance.base.errors import ConfigError

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_ERROR = 2
EXIT_NOT_FOUND = 3
EX_UNAVAILABLE = 69
EX_CONFIG = 78
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports a command stopped with Ctrl-C

# (status, meaning), in the order ``gangue --help`` and README.md list them.
EXIT_STATUSES: tuple[tuple[int, str], ...] = (
    (
        EXIT_OK,
        "done; gangue status: the service is ok; gangue plc probe: the PLC answers, holds the map's protocol "
        "version and its heartbeat moves",
    ),
    (
        EXIT_FAILED,
        "the command ran and its result is a failure: a demo that lost or duplicated targets, a failed soak, a "
        "model file that gangue models list finds altered, a service that gangue status finds degraded or hung, "
        "a PLC whose heartbeat does not move, that holds another protocol version or refuses a read of the map's "
        "registers",
    ),
    (EXIT_ERROR, "a usage error or a refused input: a wrong argument, a missing or unreadable file, a device error"),
    (EXIT_NOT_FOUND, "gangue match found no target"),
    (
        EX_UNAVAILABLE,
        "EX_UNAVAILABLE: nothing answers: no service at gangue status's address, no PLC at gangue plc probe's",
    ),
    (EX_CONFIG, "EX_CONFIG: a configuration the command cannot run with (every error on a line of its own)"),
    (EXIT_INTERRUPTED, "interrupted (Ctrl-C)"),
)


def exit_status_table() -> str:
    """The table as ``gangue --help`` prints it (its epilog)."""
    lines = ["exit statuses:"]
    for code, meaning in EXIT_STATUSES:
        lines.append(textwrap.fill(meaning, 100, initial_indent=f"  {code:>3}  ", subsequent_indent=" " * 7))
    return "\n".join(lines)


def exit_status_markdown() -> str:
    """The table as README.md's command section holds it (a test checks it is current)."""
    lines = ["| exit status | meaning |", "|---|---|"]
    lines += [f"| {code} | {meaning} |" for code, meaning in EXIT_STATUSES]
    return "\n".join(lines) + "\n"


def report_config_error(exc: ConfigError) -> int:
    """Print ``exc`` (each of its errors on its own line) to stderr; the exit status for it."""
    print(f"gangue: configuration error: {exc}", file=sys.stderr)
    return EX_CONFIG
