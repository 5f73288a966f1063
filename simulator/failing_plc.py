"""The ``failing`` PLC link backend: the Modbus link of ``plc.modbus`` whose own thread dies.

For tests and drills only: ``register()`` adds it to the PLC backends as ``failing``
(``plc.backend: failing``), or a test hands a ``FailingPlcLink`` to the service. The link thread comes
round its loop once and then raises, as a bug in a link would. The service counts a dead link thread as a stall
(``Service.stalled`` names ``plc-link``): ``/health`` says hung, the ``stalled`` fault bit is set and
the systemd watchdog pings stop, so systemd restarts the service.
"""

from __future__ import annotations

from drivers.plc import registry
from drivers.plc.modbus import ModbusPlcLink


class LinkThreadFailure(RuntimeError):
    """The failure the ``failing`` backend's thread dies of."""


class FailingPlcLink(ModbusPlcLink):
    backend_name = "failing"

    def _run(self) -> None:
        self._expire()  # one beat: the thread started and ran
        self._log.error("PLC link thread fails on purpose (plc.backend failing)")
        raise LinkThreadFailure("injected failure of the PLC link thread (plc.backend failing)")


def register() -> None:
    """Make ``plc.backend: failing`` selectable (the simulator is imported only where this is called)."""
    registry.register(FailingPlcLink.backend_name, FailingPlcLink)
