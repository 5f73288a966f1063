"""``gangue run``: the sorter service under systemd, until SIGTERM or SIGINT."""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from pathlib import Path
from types import FrameType

from appliance.base.memory import tune_malloc
from appliance.cli.logs import setup_logging

log = logging.getLogger("appliance.cli")


def cmd_run(args: argparse.Namespace) -> int:
    from appliance.config import load_config
    from appliance.locator import registry as locator_registry
    from appliance.service.pipeline import Service
    from appliance.service.supervisor import Supervisor

    # Soaks and the watchdog test select this by name; the simulator is imported only if a config does.
    locator_registry.register("delayed", "simulator.delayed_locator:DelayedLocator")
    config = load_config(args.config)
    setup_logging(config.log_level)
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
    supervisor = Supervisor(Service(config))  # READY=1, WATCHDOG=1, STATUS=, STOPPING=1 (sd_notify)
    supervisor.start()
    while not stop.wait(1.0):  # a timed wait: signal handlers run in the main thread between waits
        pass
    supervisor.stop()
    return 0


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    run = subparsers.add_parser("run", help="run the sorter service")
    run.add_argument("--config", required=True, type=Path, help="appliance YAML configuration")
    run.set_defaults(func=cmd_run)
