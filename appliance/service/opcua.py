"""The service's OPC UA server for SCADA: status, faults, counters, last targets, configuration identity.

``ServiceOpcUa.on_event`` is a listener of the service (``Service.add_listener``): on the pipeline's threads
it keeps a located target's pose and, at the target's last event, hands one small record to the server
(a deque append, ``drivers/opcua/server.py``); the server's own thread takes the status, the faults and the
counters from ``Service.health`` every ``opcua.update_period_s``. docs/integrator.md, "OPC UA", has the nodes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import threading
import time
from importlib import metadata
from typing import TYPE_CHECKING, Any

from appliance.config import ApplianceConfig
from appliance.service.pipeline import EVENT_KINDS, REFUSALS, TargetEvent
from appliance.service.status_words import FAULT_BITS
from drivers.opcua.server import Layout, OpcUaServer, Snapshot, TargetRecord
from drivers.plc import GraspTarget
from drivers.plc.register_map import load_register_map

if TYPE_CHECKING:
    from appliance.service.pipeline import Service

TERMINAL = ("acked", "dropped", "not_found", "failed")  # a target's last event: its result
DROP_REASONS = ("outbox_full", "too_old")  # the PLC link's reasons for dropping a located target
MAX_POSES = 10000  # located targets waiting for their result, far above what the belt holds
EVENT_DOCS = {
    "claimed": "Recognition targets taken from the spool",
    "failed": "Targets moved to failed/ other than not found: refused on purpose (Refused) or bad input",
    "triggered": "Targets the sorting camera was triggered for",
    "located": "Targets located in the sorting image",
    "not_found": "Targets the locator did not find",
    "written": "Grasp targets written to the PLC (data-valid set)",
    "acked": "Grasp targets the PLC acknowledged",
    "dropped": "Located targets the PLC link dropped (DroppedBy says why)",
}


def camel(name: str) -> str:
    """``not_found`` -> ``NotFound``: the node name of a counter, a fault bit or a reason."""
    return "".join(part.capitalize() for part in name.split("_"))


def config_hash(config: ApplianceConfig) -> str:
    """The first 16 hex digits of the SHA-256 of the loaded configuration (every key, passwords left out):
    two appliances with the same hash run the same configuration."""

    def scrub(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: scrub(v) for k, v in value.items() if "password" not in k or k.endswith("_file")}
        if isinstance(value, list | tuple):
            return [scrub(v) for v in value]
        return value

    text = json.dumps(scrub(dataclasses.asdict(config)), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def software_version() -> str:
    try:
        return metadata.version("gangue-appliance")
    except metadata.PackageNotFoundError:
        return "unknown"


def layout(service: Service) -> Layout:
    """The fixed tree of ``service``: its fault bits, its counters, its configuration's identity."""
    config = service.config
    faults = [(camel(b), f"Fault bit {b} of the latched fault word (config/modbus_map.yaml)") for b in FAULT_BITS]
    counters = [(camel(k), EVENT_DOCS.get(k, k)) for k in EVENT_KINDS]
    counters += [(f"Refused/{camel(r)}", f"Targets refused with reason {r}") for r in REFUSALS]
    counters += [(f"DroppedBy/{camel(r)}", f"Located targets the PLC link dropped: {r}") for r in DROP_REASONS]
    identity: list[tuple[str, str | int, str]] = [
        ("Hash", config_hash(config), "SHA-256 (16 hex digits) of the loaded configuration, passwords left out"),
        ("MapVersion", load_register_map(config.plc.modbus.register_map).version, "The register map's version"),
        ("Locator", service.locator.backend_name, "The locator backend (locator.backend)"),
        ("Software", software_version(), "The appliance software's version"),
    ]
    return Layout(faults, counters, identity)


def counter_values(counters: dict[str, int]) -> dict[str, int]:
    """The service's counters (``Service.counters``) under their node paths."""
    out = {camel(k): int(counters.get(k, 0)) for k in EVENT_KINDS}
    out.update({f"Refused/{camel(r)}": int(counters.get(f"refused_{r}", 0)) for r in REFUSALS})
    out.update({f"DroppedBy/{camel(r)}": int(counters.get(f"dropped_{r}", 0)) for r in DROP_REASONS})
    return out


def wall_time(host_time: float) -> float:
    """Epoch seconds of a monotonic ``host_time`` of this process."""
    return time.time() - (time.monotonic() - host_time)


class ServiceOpcUa:
    """The OPC UA server of one service: a listener of its events, started and stopped with it."""

    def __init__(self, service: Service) -> None:
        self._service = service
        self.server = OpcUaServer(service.config.opcua, layout(service), self.snapshot)
        self._poses: dict[str, GraspTarget] = {}  # located, no result yet (insertion order: oldest first)
        self._lock = threading.Lock()

    def on_event(self, event: TargetEvent) -> None:
        """Listener (pipeline threads): keeps the pose at ``located``, hands the record over at the result."""
        if event.kind == "located":
            grasp = event.data.get("grasp")
            if isinstance(grasp, GraspTarget):
                with self._lock:
                    self._poses[event.target_id] = grasp
                    if len(self._poses) > MAX_POSES:
                        self._poses.pop(next(iter(self._poses)))
            return
        if event.kind not in TERMINAL:
            return
        with self._lock:
            grasp = self._poses.pop(event.target_id, None)
        reason = "" if event.kind == "acked" else str(event.data.get("reason", ""))
        pose: dict[str, float] = {}
        if grasp is not None:
            pose = {k: getattr(grasp, k) for k in ("x_mm", "y_mm", "angle_deg", "length_mm", "width_mm")}
        self.server.push(TargetRecord(event.target_id, event.kind, wall_time(event.host_time), reason, **pose))

    def snapshot(self) -> Snapshot:
        """The service's state now (the server's thread calls it every update)."""
        svc = self._service
        _, doc = svc.health()
        return Snapshot(
            state=str(doc["status"]) if doc["ready"] else "starting",
            reasons=tuple(doc["degraded"]) + tuple(f"thread {t} hung" for t in doc["stalled_threads"]),
            ready=bool(doc["ready"]),
            belt=str(doc["belt"]["state"]),
            belt_speed_mm_s=float(doc["belt"]["speed_mm_s"]),
            uptime_s=float(doc["uptime_s"]),
            faults=frozenset(camel(b) for b in doc["fault_bits"]),
            fault_word=svc.status().faults,
            counters=counter_values(doc["counters"]),
        )

    def start(self) -> None:
        self.server.start()

    def stop(self) -> None:
        self.server.stop()
        with self._lock:
            self._poses.clear()
