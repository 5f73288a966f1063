"""``gangue run`` under systemd: readiness, the watchdog, STATUS lines, the health endpoint, graceful stop.

- ``start``: the HTTP endpoint (health, metrics, the live view: ``appliance/service/web.py``) comes up
  first (it answers "starting"), then the service
  (calibration, models and devices are loaded and the locator warmed up in ``Service.start``). Once
  the PLC link is connected and the encoder delivers samples, or after ``service.ready_timeout_s``,
  ``READY=1`` goes out with a ``STATUS=`` line that names what is degraded (PLC link down, encoder, ...).
- The watchdog thread sends ``WATCHDOG=1`` every half ``WATCHDOG_USEC``, but only while every
  pipeline thread makes progress (``Service.stalled``): a hung locate or control thread stops the
  pings and systemd restarts the service (``WatchdogSec=``, ``Restart=on-failure``). The STATUS line
  is refreshed with the counters and what is degraded.
- ``stop`` (SIGTERM): ``STOPPING=1``, then ``Service.stop``: no new claims, the targets in flight are
  finished and the PLC outbox flushed for up to ``service.drain_timeout_s``; what is left stays in
  the journal and the spool's ``claimed/`` and the next start resumes it.
"""

from __future__ import annotations

import logging
import threading
import time

from appliance.service.live_view import LiveView
from appliance.service.pipeline import Service
from appliance.service.sdnotify import Notifier
from appliance.service.web import WebServer

log = logging.getLogger("appliance.service.supervisor")

STATUS_PERIOD_S = 1.0  # STATUS refresh when systemd asks for no watchdog


class Supervisor:
    def __init__(self, service: Service, notifier: Notifier | None = None) -> None:
        self.service = service
        self.notifier = notifier or Notifier()
        self.http: WebServer | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._withheld = False
        self.pings = 0

    def start(self) -> None:
        cfg = self.service.config.service
        if cfg.http.enabled:
            live = None
            if cfg.live_view.enabled:
                live = LiveView(cfg.live_view, self.service.config.state_dir)
                live.attach(self.service)
            self.http = WebServer(cfg.http, self.service.metrics.render, self.service.health, live)
            self.http.start()
            url = self.http.url
            log.info(
                "health and metrics on %s/health and %s/metrics%s", url, url, f", live view {url}/" if live else ""
            )
        self.notifier.status("starting: loading calibration and models")
        self.service.start()
        deadline = time.monotonic() + cfg.ready_timeout_s
        while time.monotonic() < deadline and not self.service.links_up():
            time.sleep(0.05)
        degraded = self.service.degraded()
        status = self.status_line()
        if degraded:
            log.warning("ready, degraded: %s", "; ".join(degraded))
        else:
            log.info("ready: %s", status)
        self.notifier.ready(status)
        self._thread = threading.Thread(target=self._watchdog_loop, name="gangue-watchdog", daemon=True)
        self._thread.start()

    def status_line(self) -> str:
        svc = self.service
        stalled, degraded = svc.stalled(), svc.degraded()
        c = svc.counters
        counts = f"{c['located']} located, {c['acked']} acked, {c['not_found']} not found, {c['dropped']} dropped"
        where = f"; {self.http.url}" if self.http is not None else ""
        if stalled:
            return f"hung: no progress in {', '.join(stalled)}; {counts}{where}"
        if degraded:
            return f"degraded: {'; '.join(degraded)}; {counts}{where}"
        return f"running: {counts}{where}"

    def _watchdog_loop(self) -> None:
        period = self.notifier.watchdog_s / 2 if self.notifier.watchdog_s else STATUS_PERIOD_S
        last_status = ""
        while not self._stop.wait(period):
            stalled = self.service.stalled()
            if stalled:
                if not self._withheld:
                    log.error(
                        "pipeline hung: no progress in %s for over %g s (busy: %s); withholding watchdog pings",
                        ", ".join(stalled),
                        self.service.config.service.watchdog_stall_s,
                        self.service.health()[1].get("busy"),
                    )
                self._withheld = True
            else:
                if self._withheld:
                    log.warning("pipeline makes progress again; watchdog pings resume")
                self._withheld = False
                if self.notifier.watchdog_s:
                    self.notifier.watchdog()
                    self.pings += 1
            status = self.status_line()
            if status != last_status:
                self.notifier.status(status)
                last_status = status

    def stop(self) -> None:
        cfg = self.service.config.service
        self.notifier.stopping(f"stopping: draining targets in flight (up to {cfg.drain_timeout_s:g} s)")
        self.service.stop(drain_timeout_s=cfg.drain_timeout_s)
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self.http is not None:
            self.http.stop()
        self.notifier.close()
