"""A configuration the service cannot start with, told to the PLC with the ``config`` fault bit.

``gangue run`` refuses a configuration (exit 78, EX_CONFIG; the unit's ``RestartPreventExitStatus=78``
keeps systemd from restarting it). Before it exits, where the file's ``plc`` section is valid on its
own, it opens that link (without the delivery journal: nothing is delivered) and writes the
status word ``fault`` (``running`` and ``ready`` 0) and the fault word ``config`` with the heartbeat,
until the PLC has been heard or ``hold_s`` has passed. The PLC then sees the heartbeat stop with
``appliance_faults.config`` set: over Modbus the words stay in its registers, over CAN the last
heartbeat frames carried them.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from appliance.base.errors import ConfigError, GangueError
from appliance.base.settings import collect
from appliance.config import ServiceSettings
from appliance.service.status_words import StatusBits
from drivers.plc import open_plc_link, registry
from drivers.plc.register_map import load_register_map
from drivers.plc.settings import PlcSettings

log = logging.getLogger("appliance.service.config_fault")


def usable_plc_settings(data: Any, *, file: str, base_dir: Path | None) -> tuple[PlcSettings, float] | None:
    """The ``plc`` section of a refused configuration when it is valid by itself (its backend known), with
    how long to hold the fault (``service.ready_timeout_s`` when valid, else its default); None otherwise."""
    if not isinstance(data, dict):
        return None
    errors: list[ConfigError] = []
    plc = collect(PlcSettings, data.get("plc"), file=file, key="plc", base_dir=base_dir, errors=errors)
    if errors or plc is None or plc.backend not in registry.names():
        return None
    service = collect(ServiceSettings, data.get("service"), file=file, key="service", base_dir=base_dir, errors=errors)
    hold_s = service.ready_timeout_s if service is not None and not errors else ServiceSettings().ready_timeout_s
    return plc, hold_s


def publish_config_fault(plc: PlcSettings, hold_s: float) -> bool:
    """Open the link of ``plc`` and send the ``config`` fault until the PLC is heard (then one heartbeat
    more) or ``hold_s`` has passed. True when the PLC was heard while the fault was being sent."""
    try:
        bits = StatusBits(load_register_map(plc.modbus.register_map))
        link = open_plc_link(plc, journal_path=None)
    except GangueError as exc:
        log.warning("configuration error not signalled to the PLC: its link cannot be opened: %s", exc)
        return False
    words = bits.words(("fault",), ("config",))
    link.set_status(words.status, words.faults)
    link.start()
    heartbeat_s = plc.can.heartbeat_period_s if plc.backend == "can" else plc.modbus.heartbeat_period_s
    deadline = time.monotonic() + hold_s
    heard = False
    try:
        while time.monotonic() < deadline:
            if link.plc_command is not None:  # Modbus: read after the words were written; CAN: the PLC talks
                heard = True
                time.sleep(2 * heartbeat_s)  # and a heartbeat more, so the PLC reads the fault at least once
                break
            time.sleep(0.02)
    finally:
        link.shutdown()
    if heard:
        log.warning("configuration error signalled to the PLC (appliance_faults.config)")
    else:
        log.warning("configuration error not signalled to the PLC: no answer within %.1f s", hold_s)
    return heard
