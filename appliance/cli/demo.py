"""``gangue demo``: the service against the built-in simulated sorter, with faults or as a soak."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from appliance.base.errors import GangueError
from appliance.base.memory import tune_malloc
from appliance.cli.args import positive_float, positive_int
from appliance.cli.exits import EXIT_FAILED, EXIT_OK


def check_set_values(items: list[str] | None) -> None:
    """Each ``--set KEY=VALUE``'s value parses as YAML, or a GangueError names the item and the problem."""
    import yaml

    from appliance.base.textfile import yaml_problem

    for item in items or ():
        try:
            yaml.safe_load(item.partition("=")[2])
        except yaml.YAMLError as exc:
            raise GangueError(f"--set {item!r}: the value is not valid YAML: {yaml_problem(exc)}") from None


def check_state_dir(path: Path | None) -> None:
    """``--state-dir`` exists or can be made, and is a directory the demo can write."""
    if path is None:
        return
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise GangueError(f"--state-dir {path}: cannot create: {exc.strerror or exc}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise GangueError(f"--state-dir {path}: not writable")


def mqtt_settings(url: str | None) -> dict[str, Any]:
    """``--mqtt URL`` as overrides of the demo's configuration: telemetry to that broker as appliance ``demo``
    (``--set telemetry.mqtt.KEY=...`` goes over them); a URL that is not a broker's is refused naming it."""
    if url is None:
        return {}
    from drivers.telemetry.settings import parse_broker_url

    try:
        parse_broker_url(url)
    except ValueError as exc:
        raise GangueError(f"--mqtt {url!r}: {exc}") from None
    return {"telemetry": {"mqtt": {"url": url, "appliance": "demo"}}}


def opcua_settings(url: str | None) -> dict[str, Any]:
    """``--opcua URL`` as an override of the demo's configuration (``--set opcua.KEY=...`` goes over it); a URL
    that is not an OPC UA endpoint is refused naming it."""
    if url is None:
        return {}
    from drivers.opcua.settings import parse_endpoint

    try:
        parse_endpoint(url)
    except ValueError as exc:
        raise GangueError(f"--opcua {url!r}: {exc}") from None
    return {"opcua": {"endpoint": url}}


def plc_role_settings(role: str | None) -> dict[str, Any]:
    """``--plc-role ROLE`` as an override of the demo's configuration (``plc.modbus.role``)."""
    return {} if role is None else {"plc": {"modbus": {"role": role}}}


def cmd_demo(args: argparse.Namespace) -> int:
    from appliance.config import deep_merge
    from simulator.demo import parse_settings

    check_set_values(args.set)
    check_state_dir(args.state_dir)
    tune_malloc()  # as gangue run does (appliance/base/memory.py)
    common: dict[str, Any] = dict(
        seed=args.seed,
        state_dir=args.state_dir,
        quiet=args.quiet,
        log_level=args.log_level,
        locator=args.locator,
        faults=args.faults,
        fault_interval_s=args.fault_interval,
        settings=deep_merge(
            {**mqtt_settings(args.mqtt), **opcua_settings(args.opcua), **plc_role_settings(args.plc_role)},
            parse_settings(args.set),
        ),
    )
    if args.soak is not None:
        from simulator.soak import parse_duration, run_soak

        soak = run_soak(parse_duration(args.soak), rate=args.rate, **common)
        print(json.dumps(soak, sort_keys=False))
        return EXIT_OK if soak["pass"] else EXIT_FAILED
    from simulator.demo import run_demo

    summary = run_demo(targets=args.targets, **common)
    for key in ("written_encoder_counts", "errors_mm"):  # kept for tests; too long for the last line
        summary.pop(key, None)
    print(json.dumps(summary, sort_keys=False))
    return EXIT_OK if summary["lost"] == 0 and summary["duplicated"] == 0 else EXIT_FAILED


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    demo = subparsers.add_parser("demo", help="run the service against the built-in simulated sorter")
    demo.add_argument("--targets", type=positive_int, default=50, help="number of recognised targets (default 50)")
    demo.add_argument("--seed", type=int, default=1, help="scene seed (default 1)")
    demo.add_argument("--state-dir", type=Path, default=None, help="keep spool and calibration here")
    demo.add_argument("--quiet", action="store_true", help="no progress bar")
    demo.add_argument("--locator", default=None, help="matching backend (default: the embedded configuration's)")
    demo.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    # Fault injection (simulated PLC, camera, recognition and matcher faults)
    demo.add_argument(
        "--faults",
        default=None,
        metavar="LIST",
        help="inject faults during the run, comma-separated: plc-restart, plc-drop, plc-refuse, slow-ack, "
        "no-ack-burst, appliance-restart, camera-drop, corrupt-recognition, slow-match, or all",
    )
    demo.add_argument(
        "--fault-interval",
        type=positive_float,
        default=4.0,
        metavar="S",
        help="seconds between injected faults (default 4)",
    )
    # Soak: an endless belt instead of a fixed number of targets
    demo.add_argument(
        "--soak",
        default=None,
        metavar="DURATION",
        help="endless belt for DURATION (600, 90s, 10m, 1h) instead of --targets; reports lost, duplicated, "
        "throughput, p99 latency and RSS growth (exit 1 unless all pass)",
    )
    demo.add_argument(
        "--rate", type=positive_float, default=11.0, help="soak: recognised targets per second (belt speed; default 11)"
    )
    demo.add_argument(
        "--mqtt",
        default=None,
        metavar="URL",
        help="publish the telemetry (an event per target, a status) to this MQTT broker as appliance 'demo', "
        "e.g. mqtt://127.0.0.1:1883 (topics gangue/demo/...; docs/integrator.md)",
    )
    demo.add_argument(
        "--opcua",
        default=None,
        metavar="URL",
        help="serve the appliance's status, counters and last targets read-only over OPC UA at this endpoint, "
        "e.g. opc.tcp://127.0.0.1:4840 (nodes under Objects/Gangue; docs/integrator.md)",
    )
    demo.add_argument(
        "--plc-role",
        choices=["client", "server"],
        default=None,
        help="client (default): the simulated PLC hosts the Modbus mailbox; server: the appliance hosts it "
        "(plc.modbus.role: server) and the simulated robot is its Modbus client",
    )
    demo.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a key of the embedded demo configuration (dotted, value as YAML), e.g. "
        "locator.classical.max_features=1000; repeatable",
    )
    demo.set_defaults(func=cmd_demo)
