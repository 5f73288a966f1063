"""``gangue run``: the sorter service under systemd, until SIGTERM or SIGINT."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from pathlib import Path
from types import FrameType

from appliance.base.errors import BackendUnavailableError, CalibrationError, ConfigError, LocatorError
from appliance.base.memory import tune_malloc
from appliance.cli.exits import EXIT_OK, report_config_error
from appliance.cli.logs import setup_logging

log = logging.getLogger("appliance.cli")


def register_test_backends() -> None:
    """Soaks and the watchdog test select the delayed locator by name; the simulator is imported only if a
    configuration does (``gangue run`` and ``gangue config check`` accept the same names)."""
    from appliance.config import DELAYED_BACKEND
    from appliance.locator import registry as locator_registry

    locator_registry.register(DELAYED_BACKEND, "simulator.delayed_locator:DelayedLocator")


# What refuses a configuration once it has loaded: the calibration, the models, a backend's missing package.
START_CONFIG_ERRORS = (ConfigError, CalibrationError, LocatorError, BackendUnavailableError)


def cmd_run(args: argparse.Namespace) -> int:
    from appliance.config import load_config
    from appliance.service.pipeline import Service
    from appliance.service.supervisor import Supervisor

    register_test_backends()
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        return refuse(args.config, exc)
    setup_logging(config.log_level, config.log_target, config.log_journal_socket)
    tune_malloc()  # frames from mmap, two arenas: RSS does not creep over months (appliance/base/memory.py)
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        if stop.is_set():
            log.warning("signal %s: already stopping", signal.Signals(signum).name)
            return
        name = signal.Signals(signum).name
        log.info("signal %s: stopping (graceful: no new claims, drain, flush the PLC outbox)", name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        service = Service(config)  # everything that can refuse to start does so here
    except START_CONFIG_ERRORS as exc:
        error = exc if isinstance(exc, ConfigError) else ConfigError(str(args.config), "", f"cannot start: {exc}")
        for signum in (signal.SIGTERM, signal.SIGINT):  # nothing to drain: a stop ends the fault signal at once
            signal.signal(signum, signal.SIG_DFL)
        return refuse(args.config, error)
    supervisor = Supervisor(service)  # READY=1, WATCHDOG=1, STATUS=, STOPPING=1 (sd_notify)
    supervisor.start()
    while not stop.wait(1.0):  # a timed wait: signal handlers run in the main thread between waits
        pass
    supervisor.stop()
    return EXIT_OK


def refuse(path: Path, error: ConfigError) -> int:
    """A configuration ``gangue run`` cannot start with: the errors on stderr and in systemd's STATUS, the
    ``config`` fault bit to the PLC where the file's ``plc`` section opens a link; exit 78 (EX_CONFIG)."""
    from appliance.config import read_config_file
    from appliance.service.config_fault import publish_config_fault, usable_plc_settings
    from appliance.service.sdnotify import Notifier

    rc = report_config_error(error)
    notifier = Notifier()
    first = error.errors[0]
    more = f" (and {len(error.errors) - 1} more)" if len(error.errors) > 1 else ""
    notifier.status(f"configuration error: {str(first).splitlines()[0]}{more}")
    notifier.close()
    try:
        data = read_config_file(path)
    except ConfigError:
        data = None
    link = usable_plc_settings(data, file=str(path), base_dir=path.parent)
    if link is not None:
        setup_logging("INFO")
        publish_config_fault(*link)
    return rc


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    run = subparsers.add_parser("run", help="run the sorter service")
    run.add_argument("--config", required=True, type=Path, help="appliance YAML configuration")
    run.set_defaults(func=cmd_run)
