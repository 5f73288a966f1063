"""Service metrics in the Prometheus text format, and the local HTTP endpoint that serves them.

A few dozen lines of our own rather than ``prometheus_client``: three metric types are needed
(counter, gauge, histogram, each with labels), the text format is small and stable
(https://prometheus.io/docs/instrumenting/exposition_formats/), and the appliance keeps one
dependency less. The endpoint is the standard library's ``HTTPServer`` with a fixed pool of
worker threads, bound to 127.0.0.1 unless configured otherwise (any other address is logged as a
warning: the endpoint has no authentication):

- ``GET /metrics``: Prometheus text format 0.0.4;
- ``GET /health``: a JSON document (200 when healthy, 503 when degraded or hung);
- anything else: 404.

One request per connection (HTTP/1.0). A connection has ``REQUEST_TIMEOUT_S`` in all, from accept to
the last byte of the answer: every socket read and write times out, and the accept loop shuts down a
connection past that deadline (a client trickling a byte at a time holds a worker no longer). At most
``HTTP_WORKERS`` connections are served at once; one more is answered 503 at once and closed from the
accept loop, so a flood of connections never creates a thread.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
import math
import queue
import socket
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from http.server import BaseHTTPRequestHandler, HTTPServer
from typing import Any

log = logging.getLogger("appliance.service.metrics")

LabelValues = tuple[str, ...]
# Seconds: from a few milliseconds (one request) to tens of seconds (a target held by a PLC outage).
LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
INLIER_BUCKETS = (4, 8, 12, 16, 24, 32, 48, 64, 96, 128, 256, 512)
# A scrape or a health probe is a few kilobytes on a local link: 5 s is ample for a real client.
REQUEST_TIMEOUT_S = 5.0
# Prometheus, a health probe and an operator's curl at once, with room to spare.
HTTP_WORKERS = 4
_BUSY = (  # the answer to a connection beyond HTTP_WORKERS, sent from the accept loop
    b"HTTP/1.0 503 Service Unavailable\r\nContent-Type: text/plain\r\nContent-Length: 5\r\nRetry-After: 1\r\n\r\nbusy\n"
)


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _fmt(value: float) -> str:
    if math.isinf(value):
        return "+Inf" if value > 0 else "-Inf"
    if math.isnan(value):
        return "NaN"
    if float(value).is_integer() and abs(value) < 1e15:
        return str(int(value))
    return repr(float(value))


def _labels(names: Sequence[str], values: Sequence[str], extra: str = "") -> str:
    parts = [f'{n}="{_escape(v)}"' for n, v in zip(names, values, strict=True)]
    if extra:
        parts.append(extra)
    return "{" + ",".join(parts) + "}" if parts else ""


class _Metric:
    kind = "untyped"

    def __init__(self, name: str, doc: str, labels: Sequence[str] = ()) -> None:
        self.name = name
        self.doc = doc
        self.label_names = tuple(labels)
        self._lock = threading.Lock()

    def header(self) -> list[str]:
        return [f"# HELP {self.name} {self.doc}", f"# TYPE {self.name} {self.kind}"]

    def render(self) -> list[str]:
        raise NotImplementedError


class CounterMetric(_Metric):
    kind = "counter"

    def __init__(self, name: str, doc: str, labels: Sequence[str] = (), initial: Iterable[LabelValues] = ()) -> None:
        super().__init__(name, doc, labels)
        self._values: dict[LabelValues, float] = {tuple(v): 0.0 for v in initial}

    def inc(self, *labels: str, amount: float = 1.0) -> None:
        with self._lock:
            self._values[labels] = self._values.get(labels, 0.0) + amount

    def value(self, *labels: str) -> float:
        with self._lock:
            return self._values.get(labels, 0.0)

    def render(self) -> list[str]:
        with self._lock:
            items = sorted(self._values.items())
        return self.header() + [f"{self.name}{_labels(self.label_names, k)} {_fmt(v)}" for k, v in items]


class GaugeMetric(_Metric):
    """A gauge read from ``fn`` at every scrape: {label values: value}, or a single number."""

    kind = "gauge"

    def __init__(
        self, name: str, doc: str, fn: Callable[[], float | dict[LabelValues, float]], labels: Sequence[str] = ()
    ) -> None:
        super().__init__(name, doc, labels)
        self._fn = fn

    def render(self) -> list[str]:
        try:
            got = self._fn()
        except Exception:  # a scrape must never fail because one reading did
            log.debug("gauge %s: reading failed", self.name, exc_info=True)
            return []
        items = sorted(got.items()) if isinstance(got, dict) else [((), float(got))]
        return self.header() + [f"{self.name}{_labels(self.label_names, k)} {_fmt(v)}" for k, v in items]


class HistogramMetric(_Metric):
    kind = "histogram"

    def __init__(
        self,
        name: str,
        doc: str,
        buckets: Sequence[float],
        labels: Sequence[str] = (),
        initial: Iterable[LabelValues] = (),
    ) -> None:
        super().__init__(name, doc, labels)
        self.buckets = tuple(sorted(buckets))
        self._series: dict[LabelValues, list[float]] = {}  # bucket counts..., count, sum
        for v in initial:
            self._series[tuple(v)] = [0.0] * (len(self.buckets) + 2)

    def observe(self, value: float, *labels: str) -> None:
        with self._lock:
            s = self._series.setdefault(labels, [0.0] * (len(self.buckets) + 2))
            for i, b in enumerate(self.buckets):
                if value <= b:
                    s[i] += 1
            s[-2] += 1
            s[-1] += value

    def means(self) -> dict[LabelValues, tuple[float, float]]:
        """(count, mean) per label values."""
        with self._lock:
            return {k: (v[-2], v[-1] / v[-2] if v[-2] else 0.0) for k, v in self._series.items()}

    def count(self, *labels: str) -> float:
        with self._lock:
            s = self._series.get(labels)
            return s[-2] if s else 0.0

    def render(self) -> list[str]:
        with self._lock:
            items = sorted((k, list(v)) for k, v in self._series.items())
        out = self.header()
        for k, s in items:
            for b, c in zip(self.buckets, s, strict=False):
                le = 'le="' + _fmt(b) + '"'
                out.append(f"{self.name}_bucket{_labels(self.label_names, k, le)} {_fmt(c)}")
            inf = 'le="+Inf"'
            out.append(f"{self.name}_bucket{_labels(self.label_names, k, inf)} {_fmt(s[-2])}")
            out.append(f"{self.name}_count{_labels(self.label_names, k)} {_fmt(s[-2])}")
            out.append(f"{self.name}_sum{_labels(self.label_names, k)} {_fmt(s[-1])}")
        return out


class MetricsRegistry:
    def __init__(self) -> None:
        self._metrics: list[_Metric] = []

    def add(self, metric: _Metric) -> Any:
        self._metrics.append(metric)
        return metric

    def render(self) -> str:
        lines: list[str] = []
        for m in self._metrics:
            lines.extend(m.render())
        return "\n".join(lines) + "\n"


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a numeric address as bound, or ``localhost``) is a loopback address."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class _PoolServer(HTTPServer):
    """``HTTPServer`` whose connections are served by ``workers`` threads started with it, each
    connection within ``timeout_s`` from accept; beyond ``workers`` at once, answered 503 and closed."""

    request_queue_size = 64  # the listen backlog: a burst of connects is refused by us, not stalled by the kernel

    def __init__(
        self, address: tuple[str, int], handler: type[BaseHTTPRequestHandler], workers: int, timeout_s: float
    ) -> None:
        super().__init__(address, handler)
        self.workers = workers
        self.timeout_s = timeout_s
        self.refused = 0  # connections answered 503 because every worker was busy
        self.timed_out = 0  # connections shut down at their deadline
        self._lock = threading.Lock()
        self._deadlines: dict[socket.socket, float] = {}  # connections accepted and not yet closed
        self._jobs: queue.SimpleQueue[tuple[socket.socket, Any] | None] = queue.SimpleQueue()
        self._threads = [
            threading.Thread(target=self._work, name=f"gangue-http-{i}", daemon=True) for i in range(workers)
        ]

    def serve_forever(self, poll_interval: float = 0.5) -> None:
        for t in self._threads:
            t.start()
        super().serve_forever(poll_interval)

    @property
    def threads(self) -> list[threading.Thread]:
        return list(self._threads)

    def process_request(self, request: Any, client_address: Any) -> None:
        """In the accept loop: hand the connection to a worker, or answer 503 when all are busy."""
        with self._lock:
            busy = len(self._deadlines) >= self.workers
            if not busy:
                self._deadlines[request] = time.monotonic() + self.timeout_s
        if busy:
            self.refused += 1
            log.debug("http %s refused: %d connections being served", client_address[0], self.workers)
            with contextlib.suppress(OSError):
                request.setblocking(False)  # never wait on a client that does not read
                request.send(_BUSY)
            self.shutdown_request(request)
            return
        self._jobs.put((request, client_address))

    def _work(self) -> None:
        while (job := self._jobs.get()) is not None:
            request, client_address = job
            try:
                self.finish_request(request, client_address)
            except Exception:
                self.handle_error(request, client_address)
            finally:
                with self._lock:
                    self._deadlines.pop(request, None)
                self.shutdown_request(request)

    def service_actions(self) -> None:
        """Between accepts (at least every poll interval): shut down connections past their deadline; the
        worker's blocked read or write then fails and it moves on."""
        now = time.monotonic()
        with self._lock:
            late = [s for s, deadline in self._deadlines.items() if now >= deadline]
            for s in late:
                del self._deadlines[s]
        for s in late:
            self.timed_out += 1
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)

    def handle_error(self, request: Any, client_address: Any) -> None:
        log.debug("http %s: connection failed", client_address[0], exc_info=True)

    def server_close(self) -> None:
        super().server_close()
        with self._lock:
            open_now = list(self._deadlines)
        for s in open_now:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
        started = [t for t in self._threads if t.ident is not None]
        for _ in started:
            self._jobs.put(None)
        for t in started:
            t.join(timeout=self.timeout_s)


class HealthServer:
    """``/metrics`` and ``/health`` over HTTP: an accept thread and ``workers`` handler threads, each
    connection within ``timeout_s``. ``health()`` returns (healthy, document)."""

    def __init__(
        self,
        host: str,
        port: int,
        metrics: Callable[[], str],
        health: Callable[[], tuple[bool, dict[str, Any]]],
        *,
        workers: int = HTTP_WORKERS,
        timeout_s: float = REQUEST_TIMEOUT_S,
    ) -> None:
        metrics_fn, health_fn = metrics, health

        class Handler(BaseHTTPRequestHandler):
            server_version = "gangue"
            timeout = timeout_s  # every read and write of the connection (set again by StreamRequestHandler)

            def do_GET(self) -> None:
                path = self.path.split("?", 1)[0]
                try:
                    if path == "/metrics":
                        body, ctype, code = metrics_fn().encode(), "text/plain; version=0.0.4; charset=utf-8", 200
                    elif path in ("/health", "/healthz"):
                        ok, doc = health_fn()
                        body = (json.dumps(doc, indent=1, sort_keys=True, default=str) + "\n").encode()
                        ctype, code = "application/json", 200 if ok else 503
                    else:
                        body, ctype, code = b"not found: try /metrics or /health\n", "text/plain", 404
                except Exception as exc:  # never take the service down from here
                    log.exception("health endpoint %s failed", path)
                    body, ctype, code = f"internal error: {exc}\n".encode(), "text/plain", 500
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, format: str, *args: Any) -> None:
                log.debug("http %s " + format, self.client_address[0], *args)

        self._server = _PoolServer((host, port), Handler, workers, timeout_s)
        addr = self._server.server_address
        self.host, self.port = str(addr[0]), int(addr[1])
        if not is_loopback(self.host):
            log.warning(
                "health and metrics endpoint on %s:%d, beyond loopback: it has no authentication", self.host, self.port
            )
        self._thread = threading.Thread(target=self._server.serve_forever, name="gangue-http", daemon=True)

    @property
    def refused(self) -> int:
        """Connections answered 503 because every worker was busy."""
        return self._server.refused

    @property
    def timed_out(self) -> int:
        """Connections shut down at their deadline."""
        return self._server.timed_out

    @property
    def threads(self) -> list[threading.Thread]:
        """The accept thread and the workers: every thread the endpoint runs."""
        return [self._thread, *self._server.threads]

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=5)
