"""The read-only OPC UA server (asyncua): the appliance's status, faults, counters, last targets and identity.

The server runs in a thread of its own with its own asyncio loop. Nothing of it runs on the caller's threads
but ``push`` (a deque append) and ``start``/``stop``: every ``update_period_s`` the loop takes a ``Snapshot``
(the ``snapshot`` callable, called on the loop's thread) and the targets pushed since, and writes the values
that changed. The tree under ``Objects/Gangue`` (namespace ``NAMESPACE_URI``) is fixed at start:

- ``Status``: ``State`` (ok, degraded, hung), ``Reasons``, ``Ready``, ``Belt``, ``BeltSpeed``, ``Uptime``;
- ``Faults``: one Boolean per fault bit of the status word (``TargetsDropped``...), ``Active``, ``Word``;
- ``Counters``: one UInt64 per counter (``Located``, ``NotFound``, ``Acked``..., ``Refused/Overload``...);
- ``LastTargets``: ``Received`` and ``Target00`` (newest) .. ``TargetNN``, each ``Id``, ``Result``, ``Reason``,
  ``X``, ``Y``, ``Angle``, ``Length``, ``Width``, ``Time``;
- ``Config``: ``Hash``, ``MapVersion``, ``Locator``, ``Software``.

Every variable is read-only (no write access level) and every session gets the user role, which may neither
write nor add or delete nodes. docs/integrator.md, "OPC UA", documents the nodes.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import hmac
import logging
import socket
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any

from appliance.base.errors import ConfigError, GangueError
from drivers.opcua.settings import OpcUaSettings, parse_endpoint

if TYPE_CHECKING:
    from asyncua import Server
    from asyncua.crypto.permission_rules import User

log = logging.getLogger("drivers.opcua")

NAMESPACE_URI = "urn:gangue:appliance"  # the namespace of every node under Objects/Gangue
APPLICATION_URI = "urn:gangue:appliance:opcua"  # the server's application URI (its certificate names it)
# At stop the final values are written, then the server serves one more publishing cycle of a subscriber at
# 100 ms before it closes, so a subscription sees the run's last counts.
STOP_LINGER_S = 0.25
START_WAIT_S = 60.0  # the standard address space loads in 1-2 s on an idle sorter, several on a loaded one
STOP_TIMEOUT_S = 30.0  # a stop during the start waits for the standard address space (seconds on a busy CPU)
TARGET_FIELDS = (
    ("Id", "String", "The target's id (the recognition system's)"),
    ("Result", "String", "acked (delivered), dropped (by the PLC link), not_found, failed (refused or bad input)"),
    ("Reason", "String", "Why it was not delivered (empty when acked)"),
    ("X", "Double", "Grasp point x on the belt, mm (0 when not located)"),
    ("Y", "Double", "Grasp point y on the belt, mm (0 when not located)"),
    ("Angle", "Double", "Grasp angle, degrees (0 when not located)"),
    ("Length", "Double", "Target length along its axis, mm (0 when not located)"),
    ("Width", "Double", "Target width across its axis, mm (0 when not located)"),
    ("Time", "DateTime", "When the result came (UTC)"),
)


class OpcUaError(GangueError):
    """The OPC UA server could not start (address in use, certificate unreadable, ...)."""


@dataclass(frozen=True)
class TargetRecord:
    """One target's result, as ``LastTargets`` shows it."""

    target_id: str
    result: str
    time: float  # epoch seconds
    reason: str = ""
    x_mm: float = 0.0
    y_mm: float = 0.0
    angle_deg: float = 0.0
    length_mm: float = 0.0
    width_mm: float = 0.0

    def values(self) -> tuple[Any, ...]:
        """In ``TARGET_FIELDS`` order."""
        at = datetime.fromtimestamp(self.time, UTC)
        pose = (self.x_mm, self.y_mm, self.angle_deg, self.length_mm, self.width_mm)
        return (self.target_id, self.result, self.reason, *(float(v) for v in pose), at)


_EMPTY_TARGET = ("", "", "", 0.0, 0.0, 0.0, 0.0, 0.0, datetime.fromtimestamp(0, UTC))


@dataclass(frozen=True)
class Snapshot:
    """The service's state at one moment (what ``Status``, ``Faults`` and ``Counters`` show)."""

    state: str
    reasons: tuple[str, ...] = ()
    ready: bool = False
    belt: str = "no_data"
    belt_speed_mm_s: float = 0.0
    uptime_s: float = 0.0
    faults: frozenset[str] = frozenset()
    fault_word: int = 0
    counters: Mapping[str, int] = field(default_factory=dict)  # counter path ("Located", "Refused/Overload") -> n


@dataclass(frozen=True)
class Layout:
    """What the tree holds, fixed at start: the fault bits by name, the counters' paths, the identity."""

    faults: Sequence[tuple[str, str]]  # (node name, description)
    counters: Sequence[tuple[str, str]]  # (path: "Located" or "Refused/Overload", description)
    config: Sequence[tuple[str, str | int, str]]  # (node name, value, description)


class _OneUser:
    """asyncua user manager: the configured user (or anyone, without one), always with the user role."""

    def __init__(self, user: str, password: str) -> None:
        self._user, self._password = user, password

    def get_user(
        self, iserver: Any, username: str | None = None, password: str | None = None, certificate: Any = None
    ) -> User | None:
        from asyncua.crypto.permission_rules import User, UserRole

        if self._user:
            same_user = hmac.compare_digest((username or "").encode(), self._user.encode())
            same_password = hmac.compare_digest((password or "").encode(), self._password.encode())
            if not (same_user and same_password):
                log.warning("OPC UA login refused for user %r", username)
                return None
        return User(role=UserRole.User)


def _password(settings: OpcUaSettings) -> str:
    if settings.password_file is None:
        return ""
    try:
        lines = settings.password_file.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(str(settings.password_file), "opcua.password_file", f"not readable: {exc}") from None
    if not lines or not lines[0]:
        raise ConfigError(str(settings.password_file), "opcua.password_file", "the first line (the password) is empty")
    return lines[0]


class OpcUaServer:
    """The OPC UA server in its own thread: ``start`` returns once it listens, ``stop`` once it has closed."""

    def __init__(self, settings: OpcUaSettings, layout: Layout, snapshot: Callable[[], Snapshot]) -> None:
        self.settings = settings
        self.layout = layout
        self._snapshot = snapshot
        self._endpoint = parse_endpoint(settings.endpoint)
        self._pending: collections.deque[TargetRecord] = collections.deque(maxlen=settings.last_targets)
        self._lock = threading.Lock()  # _pending and received, taken for a deque append or its drain
        self._targets: list[TargetRecord] = []  # newest first, on the loop's thread only
        self.received = 0  # targets pushed since start
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._stopping = threading.Event()
        self.listening = threading.Event()  # set while the server accepts clients
        self.error = ""  # why the server is not serving, once it failed
        self._nodes: dict[str, tuple[Any, Any]] = {}  # key -> (node id, variant type)
        self._written: dict[str, Any] = {}  # key -> the value last written
        self.updates = 0  # refreshes done
        self.update_errors = 0  # refreshes that raised (logged)

    @property
    def url(self) -> str:
        return self.settings.endpoint

    def push(self, record: TargetRecord) -> None:
        """A target's result (any thread; never blocks). Beyond ``last_targets`` between two updates the oldest
        pending record goes: the tree shows only that many anyway."""
        with self._lock:
            self._pending.append(record)
            self.received += 1

    def start(self) -> None:
        """Start the server's thread and wait until it listens: the standard address space loads before the
        caller's threads run (seconds of Python on a busy CPU, which would otherwise compete with them).
        OpcUaError when it cannot listen (the port taken, ...); ConfigError for an unreadable password,
        certificate or key file."""
        password = _password(self.settings)
        s = self.settings
        for key, path in (
            ("opcua.certificate_file", s.certificate_file),
            ("opcua.private_key_file", s.private_key_file),
        ):
            if path is not None and not path.is_file():
                raise ConfigError(str(path), key, "no such file")
        try:  # a port taken fails here at once, not after the address space has loaded
            socket.create_server((self._endpoint.host, self._endpoint.port)).close()
        except OSError as exc:
            raise OpcUaError(f"OPC UA server: cannot listen on {self.url}: {exc.strerror or exc}") from None
        self.listening.clear()
        self._stopping.clear()
        self.error = ""
        th = self._thread = threading.Thread(target=self._run, args=(password,), name="gangue-opcua", daemon=True)
        th.start()
        deadline = time.monotonic() + START_WAIT_S
        while not self.listening.wait(0.05):
            if not th.is_alive():
                self._thread = None
                raise OpcUaError(f"OPC UA server: {self.error}")
            if time.monotonic() > deadline:
                log.warning("OPC UA server on %s: not listening after %.0f s, going on", self.url, START_WAIT_S)
                return

    def stop(self) -> None:
        """Write the final values, serve them one publishing cycle more, close (no-op when not running)."""
        th, loop, wake = self._thread, self._loop, self._wake
        if th is None:
            return
        self._stopping.set()
        if loop is not None and wake is not None and not loop.is_closed():
            loop.call_soon_threadsafe(wake.set)
        th.join(timeout=STOP_TIMEOUT_S)
        if th.is_alive():
            log.warning("OPC UA server thread did not stop within %.0f s", STOP_TIMEOUT_S)
        self._thread = None

    def stats(self) -> dict[str, Any]:
        """The health document's ``opcua`` section."""
        running = self._thread is not None and self._thread.is_alive()
        return {
            "endpoint": self.url,
            "running": running,
            "listening": self.listening.is_set(),
            "error": self.error,
            "security": "Basic256Sha256" if self.settings.secure else "none",
            "targets_received": self.received,
            "updates": self.updates,
            "update_errors": self.update_errors,
        }

    # -- the loop's thread -------------------------------------------------------------------
    def _run(self, password: str) -> None:
        try:
            asyncio.run(self._serve(password))
        except Exception as exc:  # logged and in stats(): the OPC UA server never takes the service down
            self.error = str(exc) or type(exc).__name__
            if self.listening.is_set():
                log.error("OPC UA server on %s stopped: %s", self.url, self.error)
        finally:
            self.listening.clear()

    async def _serve(self, password: str) -> None:
        from asyncua import Server, ua

        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        server = Server(user_manager=_OneUser(self.settings.user, password))  # type: ignore[arg-type]
        await server.init()
        server.set_server_name("Gangue sorting appliance")
        await server.set_application_uri(APPLICATION_URI)
        server.set_endpoint(self.url)
        s = self.settings
        if s.secure:
            assert s.certificate_file is not None and s.private_key_file is not None
            try:
                await server.load_certificate(str(s.certificate_file))
                await server.load_private_key(str(s.private_key_file))
            except Exception as exc:
                raise ConfigError(str(s.certificate_file), "opcua.certificate_file", f"not loadable: {exc}") from None
            server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt])
        else:
            server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        server.set_identity_tokens([ua.UserNameIdentityToken if s.user else ua.AnonymousIdentityToken])
        await self._build(server)
        await self._refresh(server)
        if self._stopping.is_set():  # stopped while the address space loaded
            return
        try:
            await server.start()
        except OSError as exc:
            raise OpcUaError(f"cannot listen on {self.url}: {exc.strerror or exc}") from None
        self.listening.set()
        log.info("OPC UA server on %s (%s)", self.url, "Basic256Sha256" if s.secure else "no security")
        try:
            while not self._stopping.is_set():
                with contextlib.suppress(TimeoutError):  # the period is up: refresh
                    await asyncio.wait_for(self._wake.wait(), s.update_period_s)
                await self._refresh(server)
            await asyncio.sleep(STOP_LINGER_S)
        finally:
            await server.stop()

    async def _build(self, server: Server) -> None:
        from asyncua import ua

        idx = await server.register_namespace(NAMESPACE_URI)
        root = await server.nodes.objects.add_object(idx, "Gangue")
        folders: dict[str, Any] = {}

        async def folder(path: str) -> Any:
            if path not in folders:
                parent, _, name = path.rpartition("/")
                folders[path] = await (await folder(parent) if parent else root).add_object(idx, name)
            return folders[path]

        async def variable(key: str, value: Any, vtype: str, doc: str) -> None:
            parent, _, name = key.rpartition("/")
            variant = ua.Variant(value, getattr(ua.VariantType, vtype))
            node = await (await folder(parent)).add_variable(idx, name, variant)
            await node.write_attribute(
                ua.AttributeIds.Description,
                ua.DataValue(ua.Variant(ua.LocalizedText(doc), ua.VariantType.LocalizedText)),
            )
            self._nodes[key] = (node.nodeid, variant.VariantType)
            self._written[key] = value

        for key, value, vtype, doc in (
            ("Status/State", "starting", "String", "ok, degraded (Reasons says why), hung, starting"),
            ("Status/Reasons", [], "String", "What works less than it should, in words; empty when State is ok"),
            ("Status/Ready", False, "Boolean", "Models loaded and the devices opened"),
            ("Status/Belt", "no_data", "String", "The belt as the encoder shows it: running, stopped, stale, no_data"),
            ("Status/BeltSpeed", 0.0, "Double", "Belt speed, mm/s"),
            ("Status/Uptime", 0.0, "Double", "Seconds since the service started"),
            ("Faults/Active", [], "String", "The names of the fault bits set"),
            ("Faults/Word", 0, "UInt32", "The latched fault word the PLC reads (config/modbus_map.yaml)"),
            ("LastTargets/Received", 0, "UInt64", "Targets with a result since start (Target00 is the newest)"),
        ):
            await variable(key, value, vtype, doc)
        for name, doc in self.layout.faults:
            await variable(f"Faults/{name}", False, "Boolean", doc)
        for path, doc in self.layout.counters:
            await variable(f"Counters/{path}", 0, "UInt64", doc)
        for k in range(self.settings.last_targets):
            for (name, vtype, doc), empty in zip(TARGET_FIELDS, _EMPTY_TARGET, strict=True):
                await variable(f"LastTargets/Target{k:02d}/{name}", empty, vtype, doc)
        for name, ident, doc in self.layout.config:
            await variable(f"Config/{name}", ident, "Int32" if isinstance(ident, int) else "String", doc)

    async def _refresh(self, server: Server) -> None:
        try:
            await self._write_all(server)
            self.updates += 1
        except Exception:  # a bad snapshot must never stop the server; it says so in the health document
            self.update_errors += 1
            log.exception("OPC UA update failed")

    async def _write_all(self, server: Server) -> None:
        snap = self._snapshot()
        values: dict[str, Any] = {
            "Status/State": snap.state,
            "Status/Reasons": list(snap.reasons),
            "Status/Ready": snap.ready,
            "Status/Belt": snap.belt,
            "Status/BeltSpeed": round(float(snap.belt_speed_mm_s), 2),
            "Status/Uptime": round(float(snap.uptime_s), 1),
            "Faults/Active": sorted(snap.faults),
            "Faults/Word": int(snap.fault_word),
        }
        for name, _ in self.layout.faults:
            values[f"Faults/{name}"] = name in snap.faults
        for path, _ in self.layout.counters:
            values[f"Counters/{path}"] = int(snap.counters.get(path, 0))
        with self._lock:
            new = list(self._pending)
            self._pending.clear()
            received = self.received
        if new:
            self._targets = (new[::-1] + self._targets)[: self.settings.last_targets]
            for k, record in enumerate(self._targets):
                for (name, _, _), value in zip(TARGET_FIELDS, record.values(), strict=True):
                    values[f"LastTargets/Target{k:02d}/{name}"] = value
        values["LastTargets/Received"] = received
        await self._write(server, values)

    async def _write(self, server: Server, values: Mapping[str, Any]) -> None:
        from asyncua import ua

        for key, value in values.items():
            if self._written.get(key) == value:
                continue
            nodeid, vtype = self._nodes[key]
            await server.write_attribute_value(nodeid, ua.DataValue(ua.Variant(value, vtype)))
            self._written[key] = value
