"""Exit statuses of ``gangue``, and how a refused configuration is reported.

- 0: done; 1: the command ran and its result is a failure (a demo that lost targets, a failed soak, a model
  file ``gangue models list`` finds altered);
- 2: a usage error (argparse) or an error while the command ran;
- 3: ``gangue match`` found no target;
- 78 (EX_CONFIG, sysexits.h): a configuration the command cannot run with. The unit's
  ``RestartPreventExitStatus=78`` keeps systemd from restarting a service that would only fail again.
"""

from __future__ import annotations

import sys

from appliance.base.errors import ConfigError

EX_CONFIG = 78


def report_config_error(exc: ConfigError) -> int:
    """Print ``exc`` (each of its errors on its own line) to stderr; the exit status for it."""
    print(f"gangue: configuration error: {exc}", file=sys.stderr)
    return EX_CONFIG
